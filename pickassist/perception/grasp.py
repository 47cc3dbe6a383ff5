"""Task-constrained grasp pose detection (TC-GPD) for the Robotiq 2F-85 (no Zenoh).

The paper's robot picks tools with task-constrained grasp pose detection (Qian et al.,
sections 3 and 5.3): grasp pose detection in the sense of ten Pas et al. (2017, "Grasp
pose detection in point clouds") - candidates sampled on the object's point cloud and
checked for an antipodal contact pair and a collision-free hand - restricted by the
task to parts of the object, the parts labelled with affordances as in Myers et al.
(2015, "Affordance detection of tool parts from geometric features").  From one
``camera/scene/rgbd`` frame, for each object of :data:`OBJECTS`:

1. **Object cloud.**  Pixels of the object's part colours (HSV ranges of
   :class:`ObjectSpec`; in this cell every part has its own paint, which stands in for
   a learned part detector) whose points lie in one of the object's search regions
   (its places on the table, or around the person's hand when it may be held);
   DBSCAN (open3d ``cluster_dbscan``) keeps the cluster nearest the region's centre.
   Each point carries its part's affordance label (Myers et al.'s ``grasp`` for the
   screwdriver's handle - the part a person holds -, ``screw`` for the shaft,
   ``contain`` for the box of screws, ``grasp`` for the cloth's corner handle).  Soft
   parts (the cloth hanging from its handle) are neither grasped nor obstacles.
2. **Normals**: open3d ``estimate_normals`` (k nearest neighbours), turned towards the
   camera (``orient_normals_towards_camera_location``).
3. **Completion of the unseen side** by symmetry (Bohg et al. 2011, "Mind the gap -
   robotic grasping under incomplete observation"): the cloud is mirrored in a
   vertical plane ``m . p = s`` whose normal ``m`` is horizontal and perpendicular to
   the object's main horizontal axis, turned towards the camera.  The offset ``s`` is
   the one whose mirrored points best respect what the camera saw: a mirrored point
   ``p'`` projecting to a pixel with observed depth ``D`` violates visibility if
   ``Z(p') < D - tol`` (it would have been seen in front of the observed surface) or if
   that pixel shows the bare table and ``Z(p') > D + tol`` (it would lie inside the
   table).  ``s`` is the mean of the offsets whose violation count is within
   ``max(2, 2 %)`` of the fewest (1 mm steps).
   Mirrored normals are ``n' = n - 2 (m . n) m``.
4. **Antipodal candidates** for a top-down grasp (the executor approaches and lifts
   along world z): at seed points drawn with a seeded generator, closing directions
   ``a`` perpendicular to the local main axis (PCA of the neighbourhood's horizontal
   spread; four directions where there is none).  The closing region is the slab swept
   by the pads (pad width 22 mm along ``b = z x a``; 7.5 mm below to 30 mm above the
   TCP along z; from the 2F-85's pad geometry).  The contacts are the extreme points
   of the object's (completed) cloud in the slab along ``a``; the opening is their
   distance ``w`` and the TCP is midway.  Antipodal (Nguyen 1988): both contact
   normals lie inside the friction cone about the closing line,
   ``n1 . a >= cos(atan mu)`` and ``-n2 . a >= cos(atan mu)``.  A part thinner than
   ``thin_width`` (the shaft: 7 mm, under two pixels) has no measurable normals; it is
   taken as a convex rod and the closing direction must be perpendicular to its axis.
5. **Collision check** of the 2F-85 against the whole scene cloud, the completed object
   and the table plane: the gripper is bounding polytopes (k-DOPs) of the airo-models
   URDF's link collision meshes (:class:`~pickassist.perception.gripper_model.GripperModel`) at the opening the executor uses
   (``w + 2 cm``), swept along the approach from ``approach_height`` above.
6. **Task constraint** by part: for a handover (``OHTH_*``) no point of the part the
   person needs (the screwdriver's ``grasp`` part) may lie within ``part_margin`` of the
   pads or fingers - the robot takes the shaft end and leaves the handle to the person;
   for a fetch (``OHTR_*``), and for an object the person holds whatever the task, no
   point of the person's glove and not the tracked hand position may lie within
   ``hand_clearance`` of the gripper.  An object is held when its observed points come
   within ``held_gap`` of the glove's: a tool held out to be fetched is seen in the hand
   before the fetch is decided, and its grasp, kept clear of the hand then, lets the robot
   turn to it from the decision on (``grasp/pose`` says so per object, ``clear_of_hand``).
7. **Score** in [0, 1]: ``0.4 q + 0.2 c + 0.4 k`` with ``q`` the antipodal quality
   ``(min(n1 . a, -n2 . a) - cos theta) / (1 - cos theta)`` (half of that for a rod,
   whose normals are assumed, not measured), ``c = min(1, clearance / 1 cm)`` the
   gripper's clearance from every other point, ``k = exp(-(d / 6 cm)^2)`` with ``d``
   the TCP's horizontal distance
   from the centroid of the object's completed cloud (a stand-in for its centre of
   mass: the nearer, the smaller the torque gravity puts on the grasp).
   Candidates are ranked, near-duplicates (< 1 cm and < 15 deg apart) dropped.

Grasp poses are TCP poses (:mod:`pickassist.robot.model`): x along the closing
direction, z along the approach (down), y = z x x.

Cost.  Steps 4-6 run for all seeds, closing directions and TCP heights of an object at
once (arrays of candidates x points), the gripper check only for the candidates the
cheap tests leave, and only as far as its clearance matters (1 cm, where the score
saturates); the result is the same as checking candidate after candidate (the same
candidates on 60 of 60 object detections of perturbed rendered frames).  Measured back
to back on those frames: 495 ms of CPU a frame before, 138 ms after (p50; p99 684 and
186 ms).  :class:`~pickassist.perception.scene_gate.SceneGate` tells the grasp service when a new frame needs a
detection at all.
"""

from __future__ import annotations

import itertools
import zlib
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from pickassist.geometry import CELL
from pickassist.perception.frames import Frame
from pickassist.perception.gripper_model import GripperModel, gripper_model
from pickassist.perception.tracker import glove_mask

__all__ = ["DetectedObject", "GraspCandidate", "GraspConfig", "GraspDetector", "OBJECTS", "ObjectExtent",
           "ObjectSpec", "PartSpec", "grasp_quaternion", "object_extent", "search_regions"]


def _o3d():
    import open3d as o3d

    return o3d


# ---------------------------------------------------------------------------- catalogue
@dataclass(frozen=True)
class PartSpec:
    """One part of an object: its affordance label and its colour in HSV (OpenCV ranges).

    ``hue`` is a list of (lo, hi) ranges (H in 0..179, so red wraps); ``s`` and ``v`` are
    (lo, hi).
    """

    label: str
    hue: tuple
    s: tuple
    v: tuple


@dataclass(frozen=True)
class ObjectSpec:
    """An object the robot handles: parts, where to look for it, what a person needs of it.

    Attributes
    ----------
    name : str
        ``grasp/pose`` object name (:data:`pickassist.executor_core.tasks.OBJECTS`).
    parts : tuple of PartSpec
    places : tuple of (x, y)
        Table places where it may lie (search regions of ``region_radius``).
    in_hand : bool
        It may be held by the person (also searched around the tracked hand).
    person_part : str or None
        The part label a person needs when it is handed over (kept free by the robot).
    region_radius : float
        Radius (m) of the search regions around the places.
    """

    name: str
    parts: tuple
    places: tuple
    in_hand: bool = False
    person_part: str | None = None
    region_radius: float = 0.16
    soft: tuple = ()
    """Soft parts (PartSpec): not grasped, and not obstacles to the fingers (the cloth itself)."""


HOME_CLOSING = np.array([0.0, -1.0, 0.0])
"""Closing direction of the TCP at the home orientation (:func:`pickassist.robot.arm.down_quat` at yaw 0)."""

_RED = ((0, 4), (172, 179))
OBJECTS: tuple[ObjectSpec, ...] = (
    ObjectSpec("screwdriver",
               (PartSpec("grasp", _RED, (120, 255), (60, 255)),          # red handle
                PartSpec("screw", ((0, 179),), (0, 45), (100, 255))),     # steel shaft
               (CELL.screwdriver_xy, CELL.tool_return_xy), in_hand=True, person_part="grasp"),
    ObjectSpec("screw_box", (PartSpec("contain", ((55, 75),), (100, 255), (50, 255)),),
               (CELL.screw_box_xy,), in_hand=True),
    ObjectSpec("cloth", (PartSpec("grasp", ((6, 14),), (150, 255), (60, 255)),),
               (tuple(np.asarray(CELL.covering_start[:2]) + np.asarray(CELL.covering_robot_offset[:2])),),
               soft=(PartSpec("cloth", ((16, 32),), (140, 255), (60, 255)),)),
)
"""The objects of the cell (:mod:`pickassist.world_core.scene` paints them these colours)."""


def search_regions(spec: ObjectSpec, table_z: float, hand=None) -> list[tuple]:
    """Where ``spec`` is looked for: (centre (3,), horizontal radius, (z_lo, z_hi)) per region.

    Its table places (cylinders of ``region_radius`` from just under the table top to
    25 cm above it) and, for an object a person may hold, 20 cm around the hand.
    """
    regions = [(np.array([x, y, table_z + 0.10]), spec.region_radius, (table_z - 0.01, table_z + 0.25))
               for x, y in spec.places]
    if spec.in_hand and hand is not None:
        h = np.asarray(hand, float)
        regions.append((h, 0.20, (h[2] - 0.20, h[2] + 0.20)))
    return regions


# ----------------------------------------------------------------------------- helpers

_CLEAR_SAT = 0.01
"""Clearance (m) at which the score's clearance term ``c = min(1, clearance / 1 cm)`` saturates."""


def _masked_quantile(values: np.ndarray, mask: np.ndarray, q: float) -> np.ndarray:
    """Row-wise ``q`` quantile of ``values`` where ``mask`` (NumPy's default linear interpolation).

    For the ``k`` selected values of a row sorted ascending, ``x[j] + f (x[j+1] - x[j])``
    with ``j + f = q (k - 1)``, as ``np.quantile``; NaN for a row with nothing selected.
    One sort of the whole (rows x points) array instead of one ``np.quantile`` call per
    row (10 000 calls a frame, 130 us each, in the profile of the per-candidate loop).
    """
    v = np.where(mask, values, np.inf)
    v.sort(axis=1)
    k = mask.sum(axis=1)
    pos = q * np.maximum(k - 1, 0)
    j = np.floor(pos).astype(np.int64)
    j1 = np.minimum(j + 1, np.maximum(k - 1, 0))
    rows = np.arange(len(v))
    lo, hi = v[rows, j], v[rows, j1]
    with np.errstate(invalid="ignore"):  # inf - inf in rows with nothing selected
        out = lo + (pos - j) * np.where(j1 > j, hi - lo, 0.0)
    out[k == 0] = np.nan
    return out


def grasp_quaternion(a: np.ndarray) -> np.ndarray:
    """TCP orientation (x, y, z, w) of a top-down grasp closing along the horizontal unit vector ``a``.

    R = [a, z_g x a, z_g] with the approach z_g = (0, 0, -1).
    """
    from scipy.spatial.transform import Rotation

    x = np.array([a[0], a[1], 0.0])
    x /= np.linalg.norm(x)
    z = np.array([0.0, 0.0, -1.0])
    y = np.cross(z, x)
    return Rotation.from_matrix(np.column_stack([x, y, z])).as_quat()


# --------------------------------------------------------------------------- detection
@dataclass(frozen=True)
class GraspConfig:
    """Parameters of :class:`GraspDetector` (see the module docstring)."""

    seed: int = 0
    n_seeds: int = 28
    neighbourhood: float = 0.03
    normal_knn: int = 12
    mu: float = 0.8
    thin_width: float = 0.012
    contact_band: float = 0.003
    visibility_tol: float = 0.005
    collision_margin: float = 0.005
    approach_height: float = 0.10
    open_extra: float = 0.02
    part_margin: float = 0.01
    hand_clearance: float = 0.04
    hand_radius: float = 0.30
    held_gap: float = 0.05
    dbscan_eps: float = 0.025
    min_points: int = 12
    max_candidates: int = 10
    table_z: float = CELL.table_top_z


@dataclass(frozen=True)
class GraspCandidate:
    """One grasp: TCP pose, opening width, score and the part it holds."""

    position: np.ndarray
    orientation: np.ndarray
    width: float
    score: float
    part: str
    closing: np.ndarray
    antipodal: float
    clearance: float
    """Distance (m) from the gripper to the nearest scene point, capped at 1 cm (where the score saturates)."""


@dataclass
class ObjectCloud:
    """An object's observed and completed points."""

    name: str
    points: np.ndarray          # observed (N, 3)
    labels: np.ndarray          # (N,) part label index
    pixels: np.ndarray          # (N,) flat pixel index
    normals: np.ndarray         # (N, 3)
    full_points: np.ndarray     # observed + mirrored (M, 3)
    full_normals: np.ndarray
    full_labels: np.ndarray
    mirror: tuple | None = None  # (m, s)


@dataclass(frozen=True)
class ObjectExtent:
    """The volume an object was seen to take: a box upright on the table, turned ``yaw``
    about world z (what the executor checks a held object as, ``grasp_set``'s ``extent``)."""

    center: np.ndarray
    size: np.ndarray
    yaw: float

    def message(self) -> dict:
        return {"center": [float(v) for v in self.center], "size": [float(v) for v in self.size],
                "yaw": float(self.yaw)}


ON_TABLE = 0.01
"""An object whose lowest point is within this (m) of the table top stands on it."""


def object_extent(points: np.ndarray, table_z: float | None = None) -> ObjectExtent:
    """The smallest upright box holding ``points`` (N, 3): the least-area rectangle of their
    horizontal projection (OpenCV's rotating calipers, ``cv2.minAreaRect``), over their
    height.  Given the completed cloud (observed + mirrored), it holds the object's unseen
    side too; with ``table_z``, an object standing on the table (its lowest point within
    ``ON_TABLE`` of it) reaches down to it: the camera sees no bottom, and the screw box's
    cloud ended 4 mm above the table (5.6 cm tall for 6)."""
    p = np.asarray(points, float)
    (cx, cy), (w, d), deg = cv2.minAreaRect(p[:, :2].astype(np.float32))
    z0, z1 = float(p[:, 2].min()), float(p[:, 2].max())
    if table_z is not None and z0 - table_z < ON_TABLE:
        z0 = min(z0, float(table_z))
    return ObjectExtent(np.array([cx, cy, (z0 + z1) / 2.0]), np.array([w, d, z1 - z0]), float(np.radians(deg)))


@dataclass
class DetectedObject:
    """One object of :meth:`GraspDetector.detect_objects`: its ranked grasps and its extent."""

    candidates: list
    extent: ObjectExtent
    clear_of_hand: bool = False
    """The candidates keep ``hand_clearance`` from the person's hand (a fetch, or the object held)."""


@dataclass
class GraspDetector:
    """Frame (+ task, + hand) -> ranked grasp candidates per object (see the module docstring)."""

    config: GraspConfig = field(default_factory=GraspConfig)
    objects: tuple = OBJECTS
    gripper: GripperModel | None = None

    def __post_init__(self):
        if self.gripper is None:
            self.gripper = gripper_model(self.config.approach_height)

    def warm_up(self) -> None:
        """Import and run once what the first detection would otherwise pay for.

        open3d's import (0.9 s), scipy.spatial's (0.25 s) and their first calls; the
        grasp service calls this before it subscribes, so its first frame is detected on
        at the detector's own speed (in a cell run, the first ``grasp/pose`` came 3.7 s
        after the first frame, most of it this and contention at start-up).
        """
        from scipy.spatial import cKDTree

        o3d = _o3d()
        rng = np.random.default_rng(0)
        pts = rng.uniform(-0.02, 0.02, (64, 3))
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        pc.cluster_dbscan(eps=self.config.dbscan_eps, min_points=4, print_progress=False)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=self.config.normal_knn))
        cKDTree(pts[:, :2]).query_ball_point(pts[0, :2], 0.01)
        grasp_quaternion(HOME_CLOSING)
        self.gripper.clearance(pts, 0.05, _CLEAR_SAT)

    # ------------------------------------------------------------- segmentation
    def _part_masks(self, hsv: np.ndarray, spec: ObjectSpec) -> list[np.ndarray]:
        out = []
        for part in spec.parts:
            m = np.zeros(hsv.shape[:2], bool)
            for lo, hi in part.hue:
                m |= cv2.inRange(hsv, (lo, part.s[0], part.v[0]), (hi, part.s[1], part.v[1])) > 0
            out.append(m)
        return out

    def segment(self, frame: Frame, spec: ObjectSpec, hand: np.ndarray | None = None,
                hsv: np.ndarray | None = None) -> ObjectCloud | None:
        """The object's points (observed), labelled by part; None if it is not seen."""
        o3d = _o3d()
        cfg = self.config
        hsv = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2HSV) if hsv is None else hsv
        masks = self._part_masks(hsv, spec)
        anym = np.zeros_like(masks[0])
        lab = np.full(masks[0].shape, -1, np.int64)
        for k, m in enumerate(masks):
            lab[m & (lab < 0)] = k
            anym |= m
        pts, idx = frame.points(anym)
        if len(pts) < cfg.min_points:
            return None
        labels = lab.reshape(-1)[idx]
        best = None
        for centre, radius, (z0, z1) in search_regions(spec, cfg.table_z, hand):
            sel = (np.linalg.norm(pts[:, :2] - centre[:2], axis=1) <= radius) & (pts[:, 2] >= z0) & (pts[:, 2] <= z1)
            if sel.sum() < cfg.min_points:
                continue
            sp = pts[sel]
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sp))
            lbl = np.asarray(pc.cluster_dbscan(eps=cfg.dbscan_eps, min_points=4, print_progress=False))
            if lbl.size == 0 or lbl.max() < 0:
                continue
            sizes = np.bincount(lbl[lbl >= 0])
            k = int(np.argmax(sizes))
            if sizes[k] < cfg.min_points:
                continue
            if best is None or sizes[k] > best[0]:
                keep = np.flatnonzero(sel)[lbl == k]
                best = (int(sizes[k]), keep)
        if best is None:
            return None
        keep = best[1]
        p, l, px = pts[keep], labels[keep], idx[keep]
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=cfg.normal_knn))
        pc.orient_normals_towards_camera_location(frame.position)
        n = np.asarray(pc.normals).copy()
        return ObjectCloud(spec.name, p, l, px, n, p, n, l)

    # --------------------------------------------------------------- completion
    def complete(self, frame: Frame, obj: ObjectCloud) -> ObjectCloud:
        """Mirror the cloud in the vertical symmetry plane that best respects visibility (Bohg et al. 2011)."""
        cfg = self.config
        p = obj.points
        xy = p[:, :2] - p[:, :2].mean(axis=0)
        evals, evecs = np.linalg.eigh(xy.T @ xy / len(xy))
        to_cam = frame.position[:2] - p[:, :2].mean(axis=0)
        if evals[1] > 2.0 * evals[0]:
            m2 = evecs[:, 0]  # perpendicular to the main horizontal axis
        else:
            m2 = to_cam / np.linalg.norm(to_cam)
        if m2 @ to_cam < 0:
            m2 = -m2
        m = np.array([m2[0], m2[1], 0.0])
        proj = p @ m
        front = float(proj.max())
        depth = frame.depth
        w, h = frame.width, frame.height
        obj_mask = np.zeros(depth.size, bool)
        obj_mask[obj.pixels] = True
        offsets = np.arange(0.0, 0.12, 0.001)
        # every offset's mirrored cloud projected at once (offsets x points), violations
        # counted per offset with bincount (the loop over 120 offsets was 45 ms a frame)
        n_p = len(p)
        q_all = (p[None] - 2.0 * (proj[None, :] - (front - offsets)[:, None])[:, :, None] * m).reshape(-1, 3)
        which = np.repeat(np.arange(len(offsets)), n_p)
        uv, z = frame.project(q_all)
        with np.errstate(invalid="ignore"):
            u = np.round(uv[:, 0])
            v = np.round(uv[:, 1])
            inside = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (z > 0)
        flat = v[inside].astype(np.int64) * w + u[inside].astype(np.int64)
        which = which[inside]
        dd = depth.reshape(-1)[flat]
        zz = z[inside]
        seen = dd > 0
        front_v = seen & (zz < dd - cfg.visibility_tol)
        behind = seen & (zz > dd + cfg.visibility_tol) & ~obj_mask[flat]
        # behind a non-object pixel: a violation only if that pixel is bare table
        viol = front_v.astype(np.int64)
        if behind.any():
            bu, bv = flat[behind] % w, flat[behind] // w
            wp = frame.deproject(bu, bv, dd[behind])
            viol[np.flatnonzero(behind)[wp[:, 2] < cfg.table_z + 0.005]] += 1
        counts = np.bincount(which, weights=viol, minlength=len(offsets)).astype(np.int64)
        # the offsets whose violations are within noise of the fewest (mean of them)
        band = counts <= counts.min() + max(2, int(0.02 * len(p)))
        s = front - float(offsets[band].mean())
        q = p - 2.0 * (proj - s)[:, None] * m
        nq = obj.normals - 2.0 * (obj.normals @ m)[:, None] * m
        obj.full_points = np.vstack([p, q])
        obj.full_normals = np.vstack([obj.normals, nq])
        obj.full_labels = np.concatenate([obj.labels, obj.labels])
        obj.mirror = (m, s)
        return obj

    # ---------------------------------------------------------------- candidates
    def candidates(self, frame: Frame, obj: ObjectCloud, spec: ObjectSpec, scene: np.ndarray,
                   task: str | None = None, hand: np.ndarray | None = None,
                   glove: np.ndarray | None = None, rejected: dict | None = None,
                   clear_of_hand: bool = False) -> list[GraspCandidate]:
        """Ranked, collision-free, task-constrained antipodal grasps of one object, kept
        clear of the hand if ``clear_of_hand`` (a fetch's, or the person holds the object).

        ``rejected``, if given, counts the candidates turned down per reason (``width``,
        ``antipodal``, ``table``, ``collision``, ``part``, ``hand``).

        The cheap tests (steps 4 and 6's part-in-the-pads test, and the table) run for
        every seed, closing direction and TCP height at once as (candidates x points)
        arrays; only the survivors get the gripper collision check, in candidate order,
        the first height that passes giving the seed's grasp.  (Profiled on rendered
        scene frames, cProfile: 830 per-candidate ``evaluate`` calls a frame, 70 % of the
        detector's 400-500 ms, mostly NumPy call overhead on 100-900 point arrays;
        ``np.quantile`` alone 25 %.)
        """
        from scipy.spatial import cKDTree

        why = rejected if rejected is not None else {}
        cfg = self.config
        g = self.gripper
        rng = np.random.default_rng([cfg.seed, zlib.crc32(spec.name.encode())])
        P, N, L = obj.full_points, obj.full_normals, obj.full_labels
        label_names = [pt.label for pt in spec.parts]
        handover = bool(task) and task.startswith("OHTH")
        person = label_names.index(spec.person_part) if (handover and spec.person_part in label_names) else None
        allowed = np.ones(len(P), bool) if person is None else (L != person)
        seeds_idx = np.flatnonzero(allowed[:len(obj.points)])
        if len(seeds_idx) == 0:
            return []
        seeds_idx = rng.choice(seeds_idx, size=min(cfg.n_seeds, len(seeds_idx)), replace=False)
        cos_f = float(np.cos(np.arctan(cfg.mu)))
        pz0, pz1 = g.pad_z  # TCP-frame z of the pads (approach axis, + towards the tip)
        phw = g.pad_half_width
        half_open = g.max_opening / 2 + 0.01
        up = np.array([0.0, 0.0, 1.0])

        def reject(reason: str) -> None:
            why[reason] = why.get(reason, 0) + 1

        # -- closing directions: PCA of each seed's horizontal neighbourhood, all seeds at
        # once (cov = E[x x^T] - mu mu^T over the points within ``neighbourhood``)
        S = obj.points[seeds_idx]
        Pxy = P[:, :2]
        nb = ((Pxy[None, :, :] - S[:, None, :2]) ** 2).sum(axis=2) < cfg.neighbourhood ** 2
        w_nb = nb / np.maximum(nb.sum(axis=1), 1)[:, None]
        mu = w_nb @ Pxy
        cov = (w_nb @ (Pxy[:, :, None] * Pxy[:, None, :]).reshape(-1, 4)).reshape(-1, 2, 2) \
            - mu[:, :, None] * mu[:, None, :]
        ev, evec = np.linalg.eigh(cov)
        seed_of, yaws, axes = [], [], []
        for i in range(len(S)):
            if ev[i, 1] > 3.0 * ev[i, 0]:
                axis = np.array([evec[i, 0, 1], evec[i, 1, 1], 0.0])
                base = np.arctan2(axis[1], axis[0]) + np.pi / 2
                ys = base + np.radians([0.0, -20.0, 20.0])
            else:
                axis = None
                ys = np.radians(np.arange(0.0, 180.0, 45.0))
            seed_of += [i] * len(ys)
            yaws += list(ys)
            axes += [axis] * len(ys)
        yaw = np.array(yaws)
        A = np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)])
        A[A @ HOME_CLOSING < -1e-9] *= -1.0  # the gripper is symmetric: keep the wrist within 90 deg of home
        B = np.cross(up, A)

        def slabs(c):
            # s_a = (p - c) . a, s_b = (p - c) . b for every (candidate, point)
            sa = A @ P.T - np.einsum("ij,ij->i", c, A)[:, None]
            sb = B @ P.T - np.einsum("ij,ij->i", c, B)[:, None]
            return sa, sb, (np.abs(sb) <= phw) & (np.abs(sa) <= half_open)

        c0 = S[np.array(seed_of, int)]
        _, sb, slab = slabs(c0)
        n_slab = slab.sum(axis=1)
        # centre the pads' width on what lies between them (a compact part grasped off
        # its middle slips out sideways); one refinement of the slab
        c1 = c0 + (np.where(slab, sb, 0.0).sum(axis=1) / np.maximum(n_slab, 1))[:, None] * B
        sa, _, slab = slabs(c1)
        ok = (n_slab >= 3) & (slab.sum(axis=1) >= 3)
        Z = P[:, 2]
        zt = np.where(slab, Z[None], -np.inf).max(axis=1)
        zb = np.where(slab, Z[None], np.inf).min(axis=1)
        # TCP heights tried: mid-height of what is in the slab, then near its top; the
        # tips (pz1 below the TCP) stay clear of the table
        lo_z = cfg.table_z + pz1 + cfg.collision_margin
        ev_c, ev_z = [], []
        for k in np.flatnonzero(ok):
            top, hs = float(zt[k]), []
            for z in (0.5 * (top + float(zb[k])), top - 0.012, top - 0.008):
                z = min(max(z, lo_z), top - 0.004)
                if all(abs(z - h) > 0.003 for h in hs):
                    hs.append(z)
            ev_c += [k] * len(hs)
            ev_z += hs
        if not ev_c:
            return []
        ec, ez = np.array(ev_c, int), np.array(ev_z)
        a_e = A[ec]
        s_e = sa[ec]
        # pads cover world z in [z_tcp - pz1, z_tcp - pz0]
        region = slab[ec] & (Z[None] >= (ez - pz1)[:, None]) & (Z[None] <= (ez - pz0)[:, None])
        count = region.sum(axis=1)
        smin = np.where(region, s_e, np.inf).min(axis=1)
        smax = np.where(region, s_e, -np.inf).max(axis=1)
        width = smax - smin
        reason = np.full(len(ec), "", dtype=object)

        def fail(mask, why_):
            reason[mask & (reason == "")] = why_

        fail(count < 3, "empty")
        fail((width + 0.01 > g.max_opening) | (width < 0.001), "width")
        if person is not None:
            fail((region & (L == person)[None]).any(axis=1), "part")
        thin = width < cfg.thin_width
        q_anti = np.zeros(len(ec))
        for e in np.flatnonzero(thin & (reason == "")):
            # a rod thinner than two pixels: convex, grasped square to its axis
            axis = axes[ec[e]]
            q_anti[e] = 1.0 if axis is None else float(np.sqrt(max(0.0, 1.0 - (a_e[e] @ axis) ** 2)))
        live = np.flatnonzero(~thin & (reason == ""))
        if len(live):
            # contact normals: points within contact_band of each extreme; the upper
            # quartile of their alignment (edge points of a top face between the pads
            # face up, not at the pad)
            na = np.einsum("ek,mk->em", a_e[live], N)
            reg, sl = region[live], s_e[live]
            q1 = _masked_quantile(na, reg & (sl >= (smax[live] - cfg.contact_band)[:, None]), 0.75)
            q2 = _masked_quantile(-na, reg & (sl <= (smin[live] + cfg.contact_band)[:, None]), 0.75)
            q_anti[live] = np.minimum(q1, q2)
        fail(q_anti < cos_f, "antipodal")
        opening = np.minimum(width + cfg.open_extra, g.max_opening)
        k_open = np.minimum(np.searchsorted(g.openings, np.minimum(opening, g.openings[-1]) - 1e-9),
                            len(g.openings) - 1)
        fail(ez - g.lowest[k_open] < cfg.table_z + cfg.collision_margin, "table")
        qn = (q_anti - cos_f) / (1 - cos_f)
        qn[thin] *= 0.5  # the rod assumption is weaker evidence than measured normals
        # an empty region (failed above) has no middle: inf + -inf would be NaN (a warning in the log)
        seen = count > 0
        mid = 0.5 * (np.where(seen, smin, 0.0) + np.where(seen, smax, 0.0))
        tcps = c1[ec] + mid[:, None] * a_e
        tcps[:, 2] = ez

        # -- the gripper check on the survivors.  The table top is checked as a plane;
        # everything standing on it as points, and the object's own (completed) points
        # wherever they are not between the pads.  Only points within the gripper's
        # horizontal reach + 1 cm can come within 1 cm of it (its hulls lie inside
        # their boxes), where the collision test and the clearance score saturate:
        # the KD-tree query radius is that, not a fixed 16 cm (a third of the points).
        near = (np.linalg.norm(scene - obj.points.mean(axis=0), axis=1) < 0.35) & \
               (scene[:, 2] > cfg.table_z + 0.003)
        others = np.vstack([scene[near], P])
        tree = cKDTree(others[:, :2])
        hand_pts = None
        if clear_of_hand:
            hp = [] if glove is None or len(glove) == 0 else [glove]
            if hand is not None:
                hp.append(np.asarray(hand, float)[None])
            hand_pts = np.vstack(hp) if hp else None
        part_pts = P[~allowed] if person is not None else None
        # (only points within the gripper's horizontal reach + the margin can come within
        # the margin of it, as for the scene's points below)
        part_tree = None if part_pts is None or not len(part_pts) else cKDTree(part_pts[:, :2])
        hand_tree = None if hand_pts is None or not len(hand_pts) else cKDTree(hand_pts[:, :2])
        centre = P.mean(axis=0)  # the object's centroid: the nearer, the less torque on the grasp
        r_query = g.reach + _CLEAR_SAT

        def local_frame(pts, e_of):
            # world points -> TCP frames of the grasps e_of: x = a, y = z_g x a = (a_y, -a_x, 0), z = -up
            rel = pts - tcps[e_of]
            ax, ay = a_e[e_of, 0], a_e[e_of, 1]
            return np.column_stack([rel[:, 0] * ax + rel[:, 1] * ay, rel[:, 0] * ay - rel[:, 1] * ax, -rel[:, 2]])

        clear = np.full(len(ec), np.nan)

        def grip_checks(es):
            # the gripper tests of the grasps ``es`` at once (one KD-tree query, one
            # clearance call per test), as checking them one by one did (that cost 1.2 ms
            # of NumPy call overhead per grasp, 120 grasps a frame); the hand's test (the
            # glove's points near each grasp) first, the scene's (hundreds of points a
            # grasp) on the grasps that passed it: the screwdriver alone on the last 400
            # scene frames of two fetch runs took 7.5-7.9 s of CPU instead of 11.8-12.9,
            # the same candidates (50 frames of three tasks compared)
            lists = tree.query_ball_point(tcps[es, :2], r_query)
            lens = np.fromiter(map(len, lists), np.int64, len(lists))
            flat = np.fromiter(itertools.chain.from_iterable(lists), np.int64, int(lens.sum()))
            rep = np.repeat(np.arange(len(es)), lens)

            def points_test(pts, pts_tree, margin, why_):
                live = es[reason[es] == ""]
                if pts is None or not len(pts) or not len(live):
                    return
                close_by = pts_tree.query_ball_point(tcps[live, :2], g.reach + margin)
                n_near = np.fromiter(map(len, close_by), np.int64, len(close_by))
                at = np.fromiter(itertools.chain.from_iterable(close_by), np.int64, int(n_near.sum()))
                rep_p = np.repeat(np.arange(len(live)), n_near)
                c = g.clearances(local_frame(pts[at], live[rep_p]), rep_p, k_open[live], margin)
                reason[live[c < margin]] = why_

            points_test(hand_pts, hand_tree, cfg.hand_clearance, "hand")
            keep = reason[es[rep]] == ""
            flat, rep = flat[keep], rep[keep]
            local = local_frame(others[flat], es[rep])
            inner = (np.abs(local[:, 0]) < opening[es][rep] / 2) & (np.abs(local[:, 1]) <= phw) & \
                    (local[:, 2] >= pz0) & (local[:, 2] <= pz1)
            live = reason[es] == ""
            cl = g.clearances(local[~inner], rep[~inner], k_open[es], _CLEAR_SAT)
            clear[es[live]] = cl[live]
            fail(clear < cfg.collision_margin, "collision")
            points_test(part_pts, part_tree, cfg.part_margin, "part")

        # in rounds: each seed's first height that passed the cheap tests, then, where
        # that failed, its next (the cloth's corner: 168 survivors of 3 heights for 60
        # seeds and directions, each one checked against 670 points)
        checked = np.zeros(len(ec), bool)
        todo = np.flatnonzero(reason == "")
        while len(todo):
            first = todo[np.r_[True, ec[todo[1:]] != ec[todo[:-1]]]]  # per seed, its first unchecked survivor
            grip_checks(first)
            checked[first] = True
            done = set(ec[first[reason[first] == ""]])
            todo = np.array([e for e in todo if not checked[e] and ec[e] not in done], np.int64)

        out: list[GraspCandidate] = []
        starts = np.flatnonzero(np.r_[True, ec[1:] != ec[:-1]])
        for lo, hi in zip(starts, np.r_[starts[1:], len(ec)]):
            passed = [e for e in range(lo, hi) if reason[e] == "" and checked[e]]
            if not passed:
                reject(reason[lo])
                continue
            e = passed[0]  # the first height that passes every test
            tcp, clearance = tcps[e], float(clear[e])
            part = label_names[int(np.argmax(np.bincount(L[region[e]])))]  # the part most between the pads
            k_c = float(np.exp(-(np.hypot(tcp[0] - centre[0], tcp[1] - centre[1]) / 0.06) ** 2))
            score = 0.4 * qn[e] + 0.2 * min(1.0, clearance / _CLEAR_SAT) + 0.4 * k_c
            # orientation filled in for the kept candidates only (scipy's Rotation: 0.4 ms each)
            out.append(GraspCandidate(tcp.copy(), None, float(width[e]), float(np.clip(score, 0, 1)),
                                      part, a_e[e].copy(), float(q_anti[e]), clearance))
        out.sort(key=lambda gc: -gc.score)
        kept: list[GraspCandidate] = []
        for gc in out:
            if all(np.linalg.norm(gc.position - k.position) >= 0.01
                   or abs(float(gc.closing @ k.closing)) < np.cos(np.radians(15)) for k in kept):
                kept.append(gc)
            if len(kept) >= cfg.max_candidates:
                break
        return [replace(gc, orientation=grasp_quaternion(gc.closing)) for gc in kept]

    # ---------------------------------------------------------------------- all
    def detect(self, frame: Frame, task: str | None = None, hand=None,
               names=None) -> dict[str, list[GraspCandidate]]:
        """Candidates for every object seen in the frame (:meth:`detect_objects`'s, without
        the objects' extents)."""
        return {name: d.candidates for name, d in self.detect_objects(frame, task, hand, names).items()}

    def detect_objects(self, frame: Frame, task: str | None = None, hand=None,
                       names=None) -> dict[str, "DetectedObject"]:
        """Candidates and extent of every object seen in the frame.

        Parameters
        ----------
        frame : Frame
            A ``camera/scene/rgbd`` frame.
        task : str, optional
            The decided task (``task/intent``): ``OHTH_*`` handovers keep the person's part
            free, ``OHTR_*`` fetches keep clear of the hand.
        hand : array_like (3,), optional
            The tracked hand position (``hands/right``).
        names : iterable of str, optional
            Only these objects (default: all of :attr:`objects`).
        """
        hsv = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2HSV)
        scene, scene_px = frame.points()
        gm = glove_mask(frame.rgb) > 0
        glove = None
        hand_arr = None if hand is None else np.asarray(hand, float)
        if gm.any():
            glove, _ = frame.points(gm)
            if hand_arr is not None:
                glove = glove[np.linalg.norm(glove - hand_arr, axis=1) < self.config.hand_radius]
        out = {}
        for spec in self.objects:
            if names is not None and spec.name not in names:
                continue
            obj = self.segment(frame, spec, hand_arr, hsv)
            if obj is None:
                continue
            self.complete(frame, obj)
            # the scene cloud less the object's own observed points (candidates adds its
            # completed cloud: a third of the points each grasp was checked against were
            # these twice) and less the soft parts' pixels
            drop = np.zeros(frame.depth.size, bool)
            drop[obj.pixels] = True
            if spec.soft:
                for m in self._part_masks(hsv, ObjectSpec(spec.name, spec.soft, ())):
                    drop |= m.reshape(-1)
            env = scene[~drop[scene_px]]
            clear = (bool(task) and task.startswith("OHTR")) or self.held_by_person(obj, glove)  # (a fetch)
            out[spec.name] = DetectedObject(
                self.candidates(frame, obj, spec, env, task, hand_arr, glove, clear_of_hand=clear),
                object_extent(obj.full_points, self.config.table_z), clear)
        return out

    def held_by_person(self, obj: ObjectCloud, glove: np.ndarray | None) -> bool:
        """Whether the object's observed points come within ``held_gap`` of the glove's."""
        if glove is None or len(glove) == 0 or self.config.held_gap <= 0:
            return False
        from scipy.spatial import cKDTree

        d, _ = cKDTree(glove).query(obj.points, k=1, distance_upper_bound=self.config.held_gap)
        return bool(np.isfinite(d).any())

    @staticmethod
    def message(result: dict, frame: Frame, inputs: list[dict], task: str | None = None) -> dict:
        """The ``grasp_set`` message (``grasp/pose``) of :meth:`detect_objects`'s result (or
        :meth:`detect`'s: candidates only, no extents); ``task``: the decided task the
        candidates were constrained for (None: none), said so in the message (a fetch takes
        only a grasp kept clear of the hand)."""
        objects = []
        for name, found in result.items():
            cands = found.candidates if isinstance(found, DetectedObject) else found
            entry = {"object": name, "candidates": [
                {"pose": {"position": [float(v) for v in gc.position],
                          "orientation": [float(v) for v in gc.orientation]},
                 "width": float(gc.width), "score": float(gc.score), "part": gc.part} for gc in cands]}
            if isinstance(found, DetectedObject):
                entry["extent"] = found.extent.message()
                entry["clear_of_hand"] = bool(found.clear_of_hand)
            objects.append(entry)
        return {"stamp_ns": int(frame.stamp_ns), "inputs": inputs[:64], "task": task, "objects": objects}
