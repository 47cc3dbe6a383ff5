"""When the grasp service's next frame needs a detection at all (no Zenoh).

:class:`SceneGate` compares cheap statistics of each object's cloud (:class:`ObjectStats`:
its points in the object's search regions, their centroid, the depth over its image
region) between a frame and the one last detected: TC-GPD
(:class:`~pickassist.perception.grasp.GraspDetector`, ~140 ms of CPU a frame) runs only
when an object moved, something reached in over it, the task or the hand it minds
changed, or the last detection is old.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from pickassist.geometry import CELL
from pickassist.perception.frames import Frame
from pickassist.perception.grasp import OBJECTS, search_regions

__all__ = ["ObjectStats", "SceneGate"]


@dataclass(frozen=True)
class ObjectStats:
    """Cheap statistics of one object's cloud in a frame, compared between frames by :class:`SceneGate`.

    Attributes
    ----------
    points : int
        Points of the object's part colours (soft parts included) in its search regions
        (:func:`search_regions`).
    centroid : ndarray (3,)
        Their mean (m); NaN without points.
    roi : (int, int, int, int) or None
        Their image bounding box grown by :attr:`SceneGate.roi_margin_px` (u0, v0, u1, v1).
    roi_depth : float
        Mean depth (m) of all pixels with a reading in the reference's ``roi`` (anything
        reaching in over the object - a hand, the arm - changes it).
    """

    points: int
    centroid: np.ndarray
    roi: tuple | None
    roi_depth: float


def _roi_depth(depth: np.ndarray, roi: tuple | None) -> float:
    if roi is None:
        return float("nan")
    u0, v0, u1, v1 = roi
    d = depth[v0:v1, u0:u1]
    d = d[d > 0]
    return float(d.mean()) if d.size else float("nan")


@dataclass
class SceneGate:
    """Decides, on frame stamps, whether a frame needs a new grasp detection.

    A detection costs 130-190 ms of CPU; these statistics 2.6 ms (p50 over a recorded
    run's frames: the objects' paint masks, their pixels back-projected and kept in the
    search regions, one depth mean per object).  A frame is detected on when

    * it is the first (``first``), or the decided task changed (``task``: the
      constraint changes);
    * an object changed since the last detected frame (``moved:<object>``): it appeared
      or vanished, its point count changed by more than ``count_frac`` (at least
      ``count_min`` points), its centroid moved more than ``move_m``, or the mean depth
      over its image region changed by more than ``depth_m``;
    * for a fetch (``OHTR_*``), the tracked hand moved more than ``hand_m`` (``hand``);
    * ``refresh_s`` of frame time passed since the last detection (``refresh``).

    Calibration (a recorded ``OHTH_screwdriver`` cell run, the world's JPEG colour and
    mm depth): over the 12 s before anything moves, every statistic of every object
    stayed exactly the same from frame to frame (the renderer is deterministic); a
    1 cm shift of the screw box moves its centroid by about 1 cm.  The thresholds are
    under a few millimetres of motion and above the 1.5 mm depth noise of the lift
    trials' frames.
    """

    refresh_s: float = 5.0
    count_frac: float = 0.15
    count_min: int = 6
    move_m: float = 0.004
    depth_m: float = 0.006
    hand_m: float = 0.03
    arm_radius_m: float = 0.10
    arm_above_m: float = 0.25
    roi_margin_px: int = 12
    table_z: float = CELL.table_top_z
    objects: tuple = OBJECTS
    _ref: dict | None = field(default=None, repr=False)
    _ref_ns: int | None = field(default=None, repr=False)
    _ref_task: str | None = field(default=None, repr=False)
    _ref_hand: np.ndarray | None = field(default=None, repr=False)

    def stats(self, frame: Frame, hand=None) -> dict[str, ObjectStats]:
        """:class:`ObjectStats` of every object; ``roi_depth`` over the reference's regions where there is one."""
        hsv = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2HSV)
        valid = frame.depth > 0
        w = frame.width
        out = {}
        for spec in self.objects:
            m = np.zeros(valid.shape, bool)
            for part in spec.parts + tuple(spec.soft):
                for lo, hi in part.hue:
                    m |= cv2.inRange(hsv, (lo, part.s[0], part.v[0]), (hi, part.s[1], part.v[1])) > 0
            pts, idx = frame.points(m & valid)
            keep = np.zeros(len(pts), bool)
            for centre, radius, (z0, z1) in search_regions(spec, self.table_z, hand):
                keep |= (np.hypot(pts[:, 0] - centre[0], pts[:, 1] - centre[1]) <= radius) & \
                        (pts[:, 2] >= z0) & (pts[:, 2] <= z1)
            pts, idx = pts[keep], idx[keep]
            roi = None
            if len(idx):
                v, u = np.divmod(idx, w)
                r = self.roi_margin_px
                roi = (max(0, int(u.min()) - r), max(0, int(v.min()) - r),
                       min(w, int(u.max()) + r + 1), min(frame.height, int(v.max()) + r + 1))
            ref = None if self._ref is None else self._ref.get(spec.name)
            at = roi if ref is None or ref.roi is None else ref.roi  # the same pixels as the reference's
            out[spec.name] = ObjectStats(int(len(pts)), pts.mean(axis=0) if len(pts) else np.full(3, np.nan),
                                         roi, _roi_depth(frame.depth, at))
        return out

    def moved(self, a: ObjectStats, b: ObjectStats) -> bool:
        """Whether ``b`` differs from the reference ``a`` by more than the thresholds."""
        if (a.points == 0) != (b.points == 0):
            return True  # appeared or vanished
        if a.points == 0:
            return False
        if abs(a.points - b.points) > max(self.count_min, self.count_frac * a.points):
            return True
        if float(np.linalg.norm(a.centroid - b.centroid)) > self.move_m:
            return True
        da, db = a.roi_depth, b.roi_depth
        return bool(np.isfinite(da) and np.isfinite(db) and abs(da - db) > self.depth_m)

    def __call__(self, frame: Frame, task: str | None = None, hand=None, held=(), tcp=None) -> str | None:
        """The reason to detect on ``frame``, or None; a frame given a reason becomes the new reference.

        ``held``: objects the robot holds (``robot/state`` ``held_object``); they move with
        the arm, which has latched its grasp when its approach started, so their motion
        is no reason (in a recorded handover, 15 of 18 detections were of the screwdriver
        in the gripper).  Likewise an object the robot's TCP (``tcp``, ``robot/state``
        ``ee_pose``) is over - within ``arm_radius_m`` horizontally of its centroid and
        less than ``arm_above_m`` above it - is not compared: the arm approaching it
        is what changes its statistics (the other 6 of those 18).  Once released or
        left, an object is compared with its reference from before again.
        """
        hand = None if hand is None else np.asarray(hand, float)
        if tcp is not None and self._ref is not None:
            tcp = np.asarray(tcp, float)
            held = tuple(held) + tuple(
                n for n, r in self._ref.items() if r.points and
                np.hypot(tcp[0] - r.centroid[0], tcp[1] - r.centroid[1]) < self.arm_radius_m and
                tcp[2] - r.centroid[2] < self.arm_above_m)
        st = self.stats(frame, hand)
        fetch = bool(task) and task.startswith("OHTR")
        reason = None
        if self._ref is None:
            reason = "first"
        elif task != self._ref_task:
            reason = "task"
        else:
            reason = next((f"moved:{n}" for n, s in st.items()
                           if n in self._ref and n not in held and self.moved(self._ref[n], s)), None)
            if reason is None and fetch and ((hand is None) != (self._ref_hand is None) or (
                    hand is not None and float(np.linalg.norm(hand - self._ref_hand)) > self.hand_m)):
                reason = "hand"
            if reason is None and not 0 <= frame.stamp_ns - self._ref_ns < self.refresh_s * 1e9:
                reason = "refresh"
        if reason is not None:
            # the reference keeps the mean depth over its own regions, and a held
            # object's statistics from before it was picked up
            st = {n: (self._ref[n] if n in held and self._ref and n in self._ref else
                      replace(s, roi_depth=_roi_depth(frame.depth, s.roi))) for n, s in st.items()}
            self._ref, self._ref_ns, self._ref_task, self._ref_hand = st, int(frame.stamp_ns), task, hand
        return reason
