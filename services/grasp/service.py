"""``python -m services.grasp``: task-constrained grasp pose detection on the bus.

Subscribes ``camera/<camera>/rgbd`` (default ``scene``), ``task/intent`` (the decided
task sets the constraint: a handover keeps the person's part free, a fetch keeps clear
of the hand, as do the grasps of an object the person holds whatever the task),
``hands/right`` (the hand to keep clear of) and ``robot/state`` (the object the robot
holds needs no grasp while it does) and publishes ``grasp/pose``: ranked candidates per
object seen, and whether they keep clear of the hand (``clear_of_hand``), from
:class:`~pickassist.perception.grasp.GraspDetector`.

When it detects (all on frame stamps, DESIGN section 3):

* the detector is built and warmed up (imports, the gripper model from its disk cache,
  a first call of each open3d and scipy routine) before the service subscribes, so the
  first frame is detected on at once and at full speed;
* then at most one frame per ``period_s`` is decoded and given to
  :class:`~pickassist.perception.scene_gate.SceneGate` (a few ms of per-object cloud
  statistics); it is detected on only if an object the robot neither holds nor is over
  moved or appeared, the decided task
  changed, the hand moved during a fetch, or ``refresh_s`` passed - an unchanged scene
  costs the statistics, not a detection (the executor latches the grasp when its
  approach starts: stable results are what it needs);
* while things move, detections are at least ``min_interval_s`` apart; during a fetch
  (a decided task that takes its tool from the hand, FO) only that tool is detected on,
  at most every ``fetch_interval_s``: the executor turns the wrist to the tool's grasp on
  the way to the hand, and a turn left to the end took a cell run's fetch 1.3 s.

Bad frames are reported on ``diag/grasp`` and skipped.
"""

from __future__ import annotations

import argparse

from pickassist.bus import keys
from pickassist.bus.runtime import Service
from pickassist.bus.service_main import add_bus_arguments, start
from pickassist.cli.arg_types import camera_name
from pickassist.errors import UserError
from pickassist.executor_core.tasks import fetched_object
from pickassist.perception.frames import BadFrameReporter, ThrottledFrames
from pickassist.perception.grasp import GraspConfig, GraspDetector
from pickassist.perception.scene_gate import SceneGate

__all__ = ["GraspService", "main"]


class GraspService:
    """:class:`~pickassist.perception.grasp.GraspDetector` on a :class:`~pickassist.bus.runtime.Service`.

    Parameters
    ----------
    config, namespace, connect
        Passed to :class:`~pickassist.bus.runtime.Service`.
    camera : str
    period_s : float
        Frames closer than this (by stamp) to the last one looked at are skipped undecoded.
    seed : int
        Seed of the candidate sampling.
    side : str
        The tracked hand (``hands/<side>``).
    min_interval_s : float
        Least frame time between two detections after the first.
    refresh_s : float
        Most frame time between two detections of an unchanged scene.
    fetch_interval_s : float
        Least frame time between two detections during a fetch (of the fetched tool only).
    """

    def __init__(self, config=None, namespace: str | None = None, connect=None, camera: str = "scene",
                 period_s: float = 0.2, seed: int = 0, side: str = keys.TRACKED_SIDE, min_interval_s: float = 0.5,
                 refresh_s: float = 5.0, fetch_interval_s: float = 0.2):
        for name, v, hi in (("--period-s", period_s, 10.0), ("--min-interval-s", min_interval_s, 10.0),
                            ("--refresh-s", refresh_s, 3600.0), ("--fetch-interval-s", fetch_interval_s, 10.0)):
            if not 0.0 <= v <= hi:
                raise UserError(f"{name} {v} outside 0..{hi:g}")
        self.core = GraspDetector(GraspConfig(seed=seed))
        self.core.warm_up()
        self.gate = SceneGate(refresh_s=refresh_s)
        self.min_interval_ns = int(round(min_interval_s * 1e9))
        self.fetch_interval_ns = int(round(fetch_interval_s * 1e9))
        self.task: str | None = None
        self.hand = None
        self.held: tuple[str, ...] = ()
        self.tcp = None
        self.reasons: dict[str, int] = {}
        self._last_ns: int | None = None
        self._inputs: dict[str, dict] = {}
        self.service = svc = Service("grasp", config, namespace, connect=connect)
        self.pub = svc.publisher("grasp_set")
        self.bad = BadFrameReporter(svc.report)
        self.frames = ThrottledFrames(period_s, self.bad)
        svc.subscribe("task_intent", self._on_intent)
        svc.subscribe("hand_observation", self._on_hand, side=side)
        svc.subscribe("robot_state", self._on_robot)
        svc.subscribe("camera_frame", self._on_frame, name=camera)

    def _on_intent(self, msg: dict, key: str) -> None:
        self.task = msg.get("decided")
        self._inputs["intent"] = {"key": key, "seq": int(msg["seq"])}

    def _on_hand(self, msg: dict, key: str) -> None:
        self.hand = msg["position"] if msg.get("detected") else None
        self._inputs["hand"] = {"key": key, "seq": int(msg["seq"])}

    def _on_robot(self, msg: dict, key: str) -> None:
        held = msg.get("held_object")
        self.held = (held,) if held else ()
        pose = msg.get("ee_pose")
        self.tcp = None if not pose else pose["position"]

    def _on_frame(self, msg: dict, key: str) -> None:
        stamp = int(msg.get("stamp_ns", 0))
        fetched = fetched_object(self.task)
        interval = self.min_interval_ns if fetched is None else self.fetch_interval_ns
        if self._last_ns is not None and 0 <= stamp - self._last_ns < interval:
            return  # too soon after the last detection: not even decoded
        frame = self.frames(msg, key)
        if frame is None:
            return
        task, hand = self.task, self.hand
        reason = self.gate(frame, task, hand, self.held, self.tcp)
        if reason is None:
            return
        self.reasons[reason.split(":")[0]] = self.reasons.get(reason.split(":")[0], 0) + 1
        self._last_ns = frame.stamp_ns
        result = self.core.detect_objects(frame, task=task, hand=hand,
                                          names=None if fetched is None else (fetched,))
        inputs = [{"key": key, "seq": frame.seq}] + list(self._inputs.values())
        self.pub.publish(self.core.message(result, frame, inputs, task=task))

    def run(self) -> int:
        return self.service.run()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.grasp", description=__doc__.splitlines()[0])
    ap.add_argument("--camera", type=camera_name, default="scene",
                    help="camera name (camera/<name>/rgbd), default scene")
    ap.add_argument("--period-s", type=float, default=0.2, help="look at most at one frame per period (s)")
    ap.add_argument("--min-interval-s", type=float, default=0.5,
                    help="least frame time between detections while the scene changes (s)")
    ap.add_argument("--refresh-s", type=float, default=5.0,
                    help="detect again after this much frame time even if nothing changed (s)")
    ap.add_argument("--fetch-interval-s", type=float, default=0.2,
                    help="least frame time between detections of the fetched tool during a fetch (s)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the candidate sampling")
    add_bus_arguments(ap)
    args = ap.parse_args(argv)
    return start("grasp", lambda: GraspService(args.config, args.namespace, args.connect, camera=args.camera,
                                               period_s=args.period_s, seed=args.seed,
                                               min_interval_s=args.min_interval_s, refresh_s=args.refresh_s,
                                               fetch_interval_s=args.fetch_interval_s),
                 {"camera": args.camera})
