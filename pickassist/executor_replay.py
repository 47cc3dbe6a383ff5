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

from pickassist.bus.keys import key_for, subscription_key
from pickassist.bus.runtime import as_received
from pickassist.bus.schemas import SCHEMA_VERSION
from pickassist.executor_core.config import DEFAULT_ACCELERATION_SCALE, ExecutorConfig, cell_config
from pickassist.executor_core.core import ExecutorCore
from pickassist.geometry import Box
from pickassist.recording.reader import RecordedMessage, iter_messages

__all__ = ["ExecutorReplay", "replay_executor", "repredicted_inputs"]

INPUT_KEYS = tuple(subscription_key(t) for t in ("task_intent", "robot_plan", "grasp_set", "obstacle",
                                                   "hand_observation"))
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
    for m in iter_messages(recording, keys=(key_for("task_status"),), skip_invalid=True):
        task = m.message.get("task") or ""
        if task.startswith(PREPARE_PREFIX):
            return task[len(PREPARE_PREFIX):]
    return None


PREDICTED = {name: key_for(name) for name in ("task_intent", "robot_plan")}
"""The predictor's outputs the executor takes (message type -> key)."""


def repredicted_inputs(recording: str | Path, predictor) -> list[RecordedMessage]:
    """The recording's executor inputs with ``task/intent`` and ``plan/robot`` made anew.

    ``predictor`` (a fresh :class:`~pickassist.predictor_core.PredictorCore`, any model or
    configuration) is fed the recorded hand samples and boxes in log-time order; each
    output is delivered at its hand sample's log time plus the run's median recorded delay
    from a hand sample to its plan (the predictor's compute and the bus).  With the
    predictor the run had, the outputs are the recorded ones, field for field.
    """
    everything = as_received(iter_messages(recording, keys=INPUT_KEYS, skip_invalid=True))
    hand_log = {(m.key, m.message["seq"]): m.log_time_ns for m in everything if m.msg_type == "hand_observation"}
    made_for = ((m, hand_log.get((m.message["inputs"][0]["key"], m.message["inputs"][0]["seq"])))
                for m in everything if m.msg_type == "robot_plan")  # the hand sample it was made for
    delays = [m.log_time_ns - hand for m, hand in made_for if hand is not None]
    delay = int(np.median(delays)) if delays else 0
    out = [m for m in everything if m.msg_type not in PREDICTED]
    seq = dict.fromkeys(PREDICTED, 0)
    for m in everything:
        if m.msg_type == "obstacle":
            predictor.on_obstacle(m.message, m.key)
        elif m.msg_type == "hand_observation":
            for kind, msg in predictor.on_hand(m.message, m.key):
                if kind in PREDICTED:
                    msg = dict(msg, schema_version=SCHEMA_VERSION, seq=seq[kind])
                    seq[kind] += 1
                    out.append(RecordedMessage(PREDICTED[kind], kind, m.log_time_ns + delay, msg["stamp_ns"],
                                               msg["seq"], b"", msg))
    return out


def replay_executor(recording: str | Path, acceleration_scale: float = DEFAULT_ACCELERATION_SCALE,
                    tick_ms: float = 10.0, tail_s: float = 5.0,
                    config: ExecutorConfig | None = None, predictor=None) -> ExecutorReplay:
    """Run a fresh executor core (the cell's configuration) on a recording's inputs.

    ``acceleration_scale`` is the executor service's ``--acceleration-scale`` (the cell's
    default, 2); the object held before the task is the one the recording shows prepared.
    The core keeps stepping ``tail_s`` after the last input.  With ``predictor`` (a fresh
    predictor core), the intents and plans are that core's for the recorded hands
    (:func:`repredicted_inputs`): what today's predictor and executor would do with the
    run's person (who, recorded, does not react to the robot).
    """
    if config is None:
        config = cell_config(acceleration_scale, _prepare_of(recording))
    core = ExecutorCore(config=config)
    handlers = {"task_intent": core.on_intent, "robot_plan": core.on_plan, "grasp_set": core.on_grasp,
                "obstacle": core.on_obstacle, "hand_observation": core.on_hand}
    given = repredicted_inputs(recording, predictor) if predictor is not None else \
        as_received(iter_messages(recording, keys=INPUT_KEYS, skip_invalid=True))
    inputs = [m for m in given if m.msg_type in handlers]
    truths = [m.message for m in iter_messages(recording, keys=(key_for("sim_truth"),), skip_invalid=True)]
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
