"""Warm-up of the predictor before it serves: one synthetic motion per task.

The first motion a fresh predictor process forecasts pays one-time costs (first calls
into numpy / SciPy / LAPACK, the basis caches, allocator growth): replaying a recorded
hand-over through a fresh core in a new process, the first plan took 6.1 ms against
2.8 ms the second time; in the live cell, under the load of a starting pick-up, that
first plan took 15.7 ms of the predictor's time, 16.7 ms from the hand sample to the plan
(``benchmarks/bench_cell_latency.py``).  The service runs :func:`warm_up` before it
declares itself alive, on throwaway cores: the models it serves with only gain cached
values that are pure functions of them, so the outputs are the same to the byte (the
replay regression compares a fresh core with what the warmed service published).
"""

from __future__ import annotations

import time
from typing import Mapping

import numpy as np

from pickassist.bus.examples import example
from pickassist.bus.keys import key_for
from pickassist.models import TaskModel
from pickassist.predictor_core import PredictorConfig, PredictorCore

__all__ = ["warm_up", "synthetic_motion"]

RATE_HZ = 30.0
REST_S = 0.5
UP_TO_PHASE = 0.7
"""The synthetic motion stops here: far enough to decide and plan, not to its end."""


def synthetic_motion(model: TaskModel, rate_hz: float = RATE_HZ, rest_s: float = REST_S,
                     up_to_phase: float = UP_TO_PHASE) -> list[dict]:
    """``hands/right`` messages of a hand that rests at the task's mean start, then follows
    its mean human motion at the demonstrations' mean pace up to ``up_to_phase``."""
    duration_s = float(model.forecaster.reference_t[-1])
    n_rest = int(round(rest_s * rate_hz))
    n_move = max(2, int(round(up_to_phase * duration_s * rate_hz)))
    phases = np.concatenate([np.zeros(n_rest), np.linspace(0.0, up_to_phase, n_move)])
    mean = model.forecaster.model.predict(phases, robot_cov=False).human_mean
    t0 = 1_000_000_000_000_000_000
    out = []
    for i, p in enumerate(mean):
        msg = example("hand_observation")
        msg.update(seq=i, stamp_ns=t0 + int(round(i * 1e9 / rate_hz)), position=[float(v) for v in p[:3]],
                   inputs=[{"key": key_for("camera_frame", name="hand"), "seq": i}])
        out.append(msg)
    return out


def warm_up(models: Mapping[str, TaskModel], config: PredictorConfig = PredictorConfig()) -> dict:
    """Run each task's :func:`synthetic_motion` through a throwaway :class:`PredictorCore`
    on ``models``; returns the plans made per task and the seconds it took."""
    t_start = time.perf_counter()
    plans = {}
    for name, model in sorted(models.items()):
        core = PredictorCore(models, config)
        if model.env_names:
            core.on_obstacle(example("obstacle"), key_for("obstacle"))  # the EIProMP path
        n = 0
        for msg in synthetic_motion(model):
            n += sum(1 for msg_type, _ in core.outputs(msg, key_for("hand_observation", side="right")) if msg_type == "robot_plan")
        plans[name] = n
    return {"plans": plans, "seconds": time.perf_counter() - t_start}
