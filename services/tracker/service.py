"""``python -m services.tracker``: the hand tracker on the bus.

Subscribes ``camera/<camera>/rgbd`` (default ``hand``), runs
:class:`~pickassist.perception.tracker.HandTracker` on every frame and publishes
``hands/<side>`` (default ``right``): the palm position in the world frame, its
confidence and the image box.  A bad frame (corrupt JPEG or PNG, empty depth, wrong
size, missing intrinsics) is reported on ``diag/tracker`` and skipped; so is a lost
track (once, when the hand disappears), and a partly hidden hand (once per episode: the
motion gate rejected the measurement, or the glove's visible area fell under
``visible_lo`` of its recent area; the sample is published with its lowered confidence,
see :mod:`pickassist.perception.tracker`).
"""

from __future__ import annotations

import argparse

from pickassist.bus import keys
from pickassist.bus.runtime import Service
from pickassist.bus.service_main import add_bus_arguments, start
from pickassist.cli.arg_types import camera_name
from pickassist.errors import UserError
from pickassist.perception.frames import BadFrameReporter, FrameError, decode_frame
from pickassist.perception.tracker import HandTracker, TrackerConfig

__all__ = ["TrackerService", "main"]


class TrackerService:
    """:class:`~pickassist.perception.tracker.HandTracker` on a :class:`~pickassist.bus.runtime.Service`.

    Parameters
    ----------
    config, namespace, connect
        Passed to :class:`~pickassist.bus.runtime.Service`.
    camera : str
        Camera whose frames are tracked.
    side : {"right", "left"}
    expect_size : (width, height), optional
        Frames of any other size are rejected (``wrong_size``).
    """

    def __init__(self, config=None, namespace: str | None = None, connect=None, camera: str = "hand",
                 side: str = keys.TRACKED_SIDE, expect_size: tuple[int, int] | None = None,
                 core_config: TrackerConfig | None = None):
        if side not in ("left", "right"):
            raise UserError(f"--side must be left or right, got {side!r}")
        self.core = HandTracker(core_config or TrackerConfig(), side=side)
        self.expect_size = expect_size
        self.service = svc = Service("tracker", config, namespace, connect=connect)
        self.pub = svc.publisher("hand_observation", side=side)
        self.bad = BadFrameReporter(svc.report)
        self._was_detected = False
        self._was_hidden = False
        svc.subscribe("camera_frame", self._on_frame, name=camera)

    def _on_frame(self, msg: dict, key: str) -> None:
        try:
            frame = decode_frame(msg, self.expect_size)
        except FrameError as exc:
            self.bad(exc, key, int(msg.get("stamp_ns", 0)))
            return
        est = self.core.step(frame)
        if self._was_detected and not est.detected:
            self.service.report("warning", "lost_track", "the hand is no longer seen", key=key,
                                stamp_ns=frame.stamp_ns)
        self._was_detected = est.detected
        hidden = est.detected and (est.gated or est.visible < self.core.config.visible_lo)
        if hidden and not self._was_hidden:
            what = (f"a jump of {float(((est.measured - est.position) ** 2).sum()) ** 0.5 * 100:.1f} cm "
                    "no hand can make was not followed") if est.gated else \
                f"only {est.visible * 100:.0f} % of the glove's recent area is visible"
            self.service.report("warning", "hand_occluded", f"the hand is partly hidden: {what}; "
                                f"confidence {est.confidence:.2f}", key=key, stamp_ns=frame.stamp_ns)
        self._was_hidden = hidden
        self.pub.publish(self.core.message(est, frame, key))

    def run(self) -> int:
        return self.service.run()


def _size(text: str | None):
    if not text:
        return None
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UserError(f"--expect-size must look like 320x240, got {text!r}") from None
    if not (1 <= w <= 8192 and 1 <= h <= 8192):  # (0x0 was taken, and refused every frame)
        raise UserError(f"--expect-size {text!r}: width and height must lie in 1..8192 pixels")
    return w, h


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.tracker", description=__doc__.splitlines()[0])
    ap.add_argument("--camera", type=camera_name, default="hand",
                    help="camera name (camera/<name>/rgbd), default hand")
    ap.add_argument("--side", default=keys.TRACKED_SIDE, help="hand side published (hands/<side>), default right")
    ap.add_argument("--expect-size", default=None, help="reject frames of any other size, e.g. 320x240")
    add_bus_arguments(ap)
    args = ap.parse_args(argv)
    return start("tracker", lambda: TrackerService(args.config, args.namespace, args.connect,
                                                   camera=args.camera, side=args.side,
                                                   expect_size=_size(args.expect_size)),
                 {"camera": args.camera, "side": args.side})
