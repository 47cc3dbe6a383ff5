"""``python -m services.obstacle``: the obstacle box measured from the scene camera, on the bus.

Subscribes ``camera/<camera>/rgbd`` (default ``scene``), measures the box with
:class:`~pickassist.perception.obstacle.ObstacleEstimator` on at most one frame per
``period`` seconds of frame time, and publishes ``env/obstacle`` when the measurement
changes and at least once a second (:class:`~pickassist.perception.obstacle.PublishGate`,
on frame stamps).  Bad frames are reported on ``diag/obstacle`` and skipped.

It also subscribes ``robot/state`` (50-100 Hz) into a short history
(:class:`~pickassist.perception.self_filter.RobotStateHistory`, by message stamps): each
frame is measured with the robot's points left out (robot self-filter), at the state the
frame shows (:meth:`~pickassist.perception.self_filter.RobotStateHistory.for_frame`): the
``robot/state`` the frame's ``inputs`` name (a simulated camera names the state it
rendered), and only for a frame that names none (a real camera) the state nearest its
stamp.  A frame whose named state has not arrived (or has left the history) is not
measured, since the arm in it would be taken for an obstacle: it is counted and reported
on ``diag/obstacle`` as ``frame_state_unknown`` (at the 1st, 10th and every 100th).  The
state used is named in the published message's ``inputs``; a frame that names no state,
with no state in the history within 0.5 s of its stamp (none arrived yet), is measured
without the filter and ``inputs`` names the frame alone.
"""

from __future__ import annotations

import argparse

from pickassist.bus.runtime import Service
from pickassist.bus.service_main import add_bus_arguments, start
from pickassist.cli.arg_types import camera_name
from pickassist.errors import UserError
from pickassist.perception.frames import BadFrameReporter, ThrottledFrames
from pickassist.perception.obstacle import ObstacleConfig, ObstacleEstimator, PublishGate
from pickassist.perception.self_filter import RobotSelfFilter, RobotStateHistory

__all__ = ["ObstacleService", "main"]


class ObstacleService:
    """:class:`~pickassist.perception.obstacle.ObstacleEstimator` on a :class:`~pickassist.bus.runtime.Service`.

    Parameters
    ----------
    config, namespace, connect
        Passed to :class:`~pickassist.bus.runtime.Service`.
    camera : str
    period_s : float
        Frames closer than this (by stamp) to the last measured one are skipped (the
        measurement takes ~60-100 ms; the world sends 25 frames/s).
    seed : int
        RANSAC seed.
    self_filter : bool
        Leave the robot's points out, at the ``robot/state`` each frame's ``inputs`` name
        (the nearest to its stamp for a frame naming none); a frame whose named state has
        not arrived is skipped (``frame_state_unknown``).
    """

    def __init__(self, config=None, namespace: str | None = None, connect=None, camera: str = "scene",
                 period_s: float = 0.2, seed: int = 0, self_filter: bool = True):
        if not 0.0 <= period_s <= 10.0:
            raise UserError(f"--period-s {period_s} outside 0..10")
        self.core = ObstacleEstimator(ObstacleConfig(seed=seed))
        self.gate = PublishGate()
        self.service = svc = Service("obstacle", config, namespace, connect=connect)
        self.pub = svc.publisher("obstacle")
        self.bad = BadFrameReporter(svc.report)
        self.frames = ThrottledFrames(period_s, self.bad)
        self.measured = 0
        self.unknown_state = 0  # frames not measured: the robot state they show never came
        self.robots = RobotStateHistory()
        if self_filter:
            # the robot model and its capsules now, not at the first frame with a robot state
            self.core.self_filter = RobotSelfFilter(margin=self.core.config.self_filter_margin)
            # Declared before the camera: the service thread dispatches its subscriptions in
            # order, so the states that came in while a frame was measured are in the history
            # before the next frame is.  A ring of 64 (0.6-1.3 s at 50-100 Hz) never blocks
            # the bus and outlasts a measurement (~50-150 ms).
            svc.subscribe("robot_state", self._on_robot_state, latest=True, depth=64)
        svc.subscribe("camera_frame", self._on_frame, name=camera)

    def _on_robot_state(self, msg: dict, key: str) -> None:
        self.robots.add(msg, key)

    def _on_frame(self, msg: dict, key: str) -> None:
        frame = self.frames(msg, key)
        if frame is None:
            return
        robot = None
        if self.core.self_filter is not None:
            try:
                robot = self.robots.for_frame(msg)
            except KeyError as exc:
                # the state the frame shows has not come (or is gone): measuring it anyway
                # would take the arm for an obstacle
                self.unknown_state += 1
                if self.unknown_state in (1, 10) or self.unknown_state % 100 == 0:
                    self.service.report("info", "frame_state_unknown",
                                        f"{key} seq {msg.get('seq')} shows {exc.args[0]}, not received: "
                                        "frame not measured", key=key, count=self.unknown_state,
                                        stamp_ns=int(msg["stamp_ns"]))
                return
        m = self.core.measure(frame, robot)
        self.measured += 1
        if self.gate.should_publish(m, frame.stamp_ns):
            self.pub.publish(self.core.message(m, frame, key))

    def run(self) -> int:
        return self.service.run()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.obstacle", description=__doc__.splitlines()[0])
    ap.add_argument("--camera", type=camera_name, default="scene",
                    help="camera name (camera/<name>/rgbd), default scene")
    ap.add_argument("--period-s", type=float, default=0.2, help="measure at most one frame per period (s)")
    ap.add_argument("--seed", type=int, default=0, help="RANSAC seed")
    ap.add_argument("--no-self-filter", action="store_true",
                    help="measure the robot's points too (do not subscribe robot/state)")
    add_bus_arguments(ap)
    args = ap.parse_args(argv)
    return start("obstacle", lambda: ObstacleService(args.config, args.namespace, args.connect,
                                                     camera=args.camera, period_s=args.period_s,
                                                     seed=args.seed, self_filter=not args.no_self_filter),
                 {"camera": args.camera})
