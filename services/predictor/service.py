"""``python -m services.predictor``: :class:`~pickassist.predictor_core.PredictorCore` on the bus.

Subscribes ``hands/<side>`` (default ``hands/right``, the tracked hand of DESIGN section 1;
every sample, in order: a FIFO, not a latest-value ring, so a recording fed to the core
reproduces what was published) and ``env/obstacle``;
publishes ``task/intent``, ``predict/human`` and ``plan/robot`` for each hand sample of
a motion under way.  Before it declares itself alive it runs one synthetic motion per
task through throwaway cores (:mod:`pickassist.predictor_warmup`).  A motion that starts
where no task's demonstrations start (the core's start gate) publishes nothing and is
reported once on ``diag/predictor`` (``motion_not_a_task``).  The models come from a file
written by ``pickassist train``.
"""

from __future__ import annotations

import argparse
import gc

from pickassist.bus import keys
from pickassist.bus.runtime import Service, stale_reason
from pickassist.bus.service_main import add_bus_arguments, start
from pickassist.models import load_model
from pickassist.predictor_core import PredictorConfig, PredictorCore
from pickassist.predictor_warmup import warm_up

__all__ = ["PredictorService", "main"]


class PredictorService:
    """Wires the pure core to a :class:`~pickassist.bus.runtime.Service`.

    ``side`` is the hand followed (``hands/<side>``).  One side only: the core segments a
    single hand's motion by its samples' stamps, and another hand's samples in between
    (a second tracker on ``hands/left``) were taken for that hand's, jumping between them.
    """

    def __init__(self, models, config=None, namespace: str | None = None, connect=None,
                 core_config: PredictorConfig = PredictorConfig(), side: str = keys.TRACKED_SIDE):
        self.core = PredictorCore(models, core_config)
        self.service = Service("predictor", config, namespace, connect=connect)
        svc = self.service
        self.pubs = {"task_intent": svc.publisher("task_intent"),
                     "human_prediction": svc.publisher("human_prediction"),
                     "robot_plan": svc.publisher("robot_plan")}
        svc.subscribe("hand_observation", self._on_hand, latest=False, depth=256, side=side)
        svc.subscribe("obstacle", self._on_obstacle)

    def _on_obstacle(self, msg: dict, key: str) -> None:
        before = set(self.core.env_outside)
        self.core.on_obstacle(msg, self._local(key))
        # once when a task's environment goes outside its demonstrations' (not per message)
        for task, distance in self.core.env_outside.items():
            if task not in before:
                names = self.core.models[task].env_names
                mean, std = self.core.env_spread(task)
                env = self.core.environment(task)
                got = ", ".join(f"{n} {v:.3f} m" for n, v in zip(names, env))
                shown = ", ".join(f"{n} {m:.3f} +- {s:.3f} m" for n, m, s in zip(names, mean, std))
                self.service.report("warning", "env_extrapolated",
                                    f"env/obstacle seq {msg['seq']}: {got} lies {distance:.1f} standard deviations "
                                    f"from {task}'s demonstrated environments ({shown}; at most "
                                    f"{self.core.config.env_max_distance:g} taken as shown): its plans extrapolate, "
                                    "flagged env_extrapolated", key=self._local(key), stamp_ns=int(msg["stamp_ns"]))

    def _on_hand(self, msg: dict, key: str) -> None:
        was_moving = self.core.moving
        stale, latest = self.core.stale, self.core.latest_stamp
        # each output goes out as soon as the core has it: the plan first
        for msg_type, out in self.core.outputs(msg, self._local(key)):
            self.pubs[msg_type].publish(out)
        if self.core.stale != stale:
            self.service.discard(key, "stale_input", stale_reason(msg, latest))
        if self.core.moving and not was_moving and not self.core.candidates:
            start = ", ".join(f"{v:.3f}" for v in self.core.motion_start)
            self.service.report("info", "motion_not_a_task",
                                f"a motion started at ({start}) m, where no task's demonstrations start: "
                                "no task recognised for it", key=self._local(key), stamp_ns=int(msg["stamp_ns"]))

    def _local(self, key: str) -> str:
        # Inputs are named without the namespace, as the recording's channels are.
        ns = self.service.namespace
        return key[len(ns) + 1:] if ns and key.startswith(ns + "/") else key

    def run(self) -> int:
        return self.service.run()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.predictor", description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True, help="model file from `pickassist train`")
    add_bus_arguments(ap)
    args = ap.parse_args(argv)
    loaded: dict = {}

    def build():
        loaded.update(load_model(args.model)[0])
        svc = PredictorService(loaded, args.config, args.namespace, args.connect)
        # before it is alive: the first motion's one-time costs on throwaway cores
        done = warm_up(loaded, svc.core.config)
        svc.service.log.info("warm-up: %s plans in %.2f s", done["plans"], done["seconds"])
        # the models are loaded for good: move them out of the collector's way, so a full
        # collection (119 ms under load, measured by bench_cell_latency) does not land
        # between a hand sample and its plan
        gc.collect()
        gc.freeze()
        return svc

    return start("predictor", build, lambda: {"model": args.model, "tasks": sorted(loaded)})
