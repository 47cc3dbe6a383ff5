"""A recording's executor inputs fed to a fresh executor core, on simulated control ticks.

The executor's core is driven by the clock (its control loop and watchdogs, DESIGN §3), so
unlike the predictor's a replay does not give back its outputs byte for byte: it gives
what the current executor would do with the inputs a cell run had.  Each recorded
``task/intent``, ``plan/robot``, ``grasp/pose``, ``env/obstacle`` and ``hands/*`` message
is handed to the core at its log time (when the recorder, beside the executor, got it),
and the core steps every ``tick_ms`` between them.  The report: the subtasks' states, the
executor's diagnostics, and the TCP's least distance to the true box (``sim/truth``).

That is how a covering run's near miss (the TCP 3.8 mm over the box's corner, after a
sliver measurement of the box was taken) was found and its fix checked: 8.6 mm replayed
before, 41 mm after.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pickassist.executor_core.config import DEFAULT_ACCELERATION_SCALE, ExecutorConfig, cell_config
from pickassist.executor_core.core import ExecutorCore
from pickassist.geometry import Box
from pickassist.recording.reader import iter_messages

__all__ = ["ExecutorReplay", "replay_executor"]

INPUT_KEYS = ("task/intent", "plan/robot", "grasp/pose", "env/obstacle", "hands/*")
PREPARE_PREFIX = "prepare_"


@dataclass
class ExecutorReplay:
    statuses: list[dict] = field(default_factory=list)
    diagnostics: list[dict] = field(default_factory=list)
    min_box_distance: float | None = None
    """The TCP's least distance (m) to the last ``sim/truth`` box, None without one."""
    min_box_distance_at_ns: int | None = None

    def done(self) -> list[str]:
        """``task/subtask`` of every subtask that ended done, in order."""
        return [f"{s['task']}/{s['subtask']}" for s in self.statuses if s["state"] == "done"]


def _prepare_of(recording: str | Path) -> str | None:
    """The object the executor held before the task (a ``prepare_<object>`` status)."""
    for m in iter_messages(recording, keys=("task/status",), skip_invalid=True):
        task = m.message.get("task") or ""
        if task.startswith(PREPARE_PREFIX):
            return task[len(PREPARE_PREFIX):]
    return None


def replay_executor(recording: str | Path, acceleration_scale: float = DEFAULT_ACCELERATION_SCALE,
                    tick_ms: float = 10.0, tail_s: float = 5.0,
                    config: ExecutorConfig | None = None) -> ExecutorReplay:
    """Run a fresh executor core (the cell's configuration) on a recording's inputs.

    ``acceleration_scale`` is the executor service's ``--acceleration-scale`` (the cell's
    default, 2); the object held before the task is the one the recording shows prepared.
    The core keeps stepping ``tail_s`` after the last input.
    """
    if config is None:
        config = cell_config(acceleration_scale, _prepare_of(recording))
    core = ExecutorCore(config=config)
    handlers = {"task_intent": core.on_intent, "robot_plan": core.on_plan, "grasp_set": core.on_grasp,
                "obstacle": core.on_obstacle, "hand_observation": core.on_hand}
    inputs = [m for m in iter_messages(recording, keys=INPUT_KEYS, skip_invalid=True) if m.msg_type in handlers]
    truths = [m.message for m in iter_messages(recording, keys=("sim/truth",), skip_invalid=True)]
    box = None
    if truths and truths[-1].get("obstacle"):
        ob = truths[-1]["obstacle"]
        box = Box(np.asarray(ob["center"], float), np.asarray(ob["size"], float))
    out = ExecutorReplay()
    if not inputs:
        return out
    inputs.sort(key=lambda m: m.log_time_ns)
    tick = int(tick_ms * 1e6)
    t, i, end = inputs[0].log_time_ns, 0, inputs[-1].log_time_ns + int(tail_s * 1e9)
    while t <= end:
        while i < len(inputs) and inputs[i].log_time_ns <= t:
            handlers[inputs[i].msg_type](inputs[i].message, t)
            i += 1
        core.step(t)
        for kind, msg in core.drain():
            (out.statuses if kind == "task_status" else out.diagnostics).append(msg)
        if box is not None:
            d = float(box.distance(core.tcp_position[None])[0])
            if out.min_box_distance is None or d < out.min_box_distance:
                out.min_box_distance, out.min_box_distance_at_ns = d, t
        t += tick
    return out
