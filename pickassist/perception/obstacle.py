"""Obstacle measurement core: the box's size and pose from the scene camera (no Zenoh).

The paper's obstacle detector measures the box the person covers with the cloth: its
width and height are the environment parameters ``e`` of the EIProMP (Qian et al.,
section 3, eq. 5-6; Table 1 lists the nine sizes of the demonstrations).  From one
``camera/scene/rgbd`` frame:

1. depth -> point cloud in the world frame (:meth:`~pickassist.perception.frames.Frame.points`),
   glove-coloured pixels, grown by ``glove_dilate_px`` (the JPEG-blurred edge), left out
   (a hand resting on the box is not part of it), and
   the cloth's (``exclude_hsv``: the cloth drawn over the box is not the box either);
2. crop to the workspace box ``[workspace_min, workspace_max]``; with a robot state
   (:class:`~pickassist.perception.self_filter.RobotPose`, the one nearest the frame's
   stamp) the robot's own points are removed: every point within ``self_filter_margin``
   of the arm's and the gripper's links at its joints and gripper opening, or of the
   object it holds (:class:`~pickassist.perception.self_filter.RobotSelfFilter`).
   Without it the arm near the box, and the screw box it carries over it, merge into
   the box (0.44-0.60 m boxes at confidence ~0.45); voxel down-sampling (``voxel`` m)
   for the plane and the clustering;
3. RANSAC plane (open3d ``segment_plane``, seeded with ``o3d.utility.random.seed`` and
   run on one thread, which makes it deterministic): the table top ``n . p + d = 0`` with
   ``n`` turned to point up;
4. points more than ``min_height`` above the plane, clustered with DBSCAN (open3d
   ``cluster_dbscan``, ``eps``, ``min_points``); the box is the cluster nearest the
   expected place ``expected_xy`` (the cell's obstacle position); with the robot
   filtered out, the pieces of the box top its shadow cut off are joined to it
   (:meth:`ObstacleEstimator._join_shadowed`);
5. its oriented bounding box, gravity-aligned: the cluster's full-resolution points
   are projected on the table plane and the minimum-area rectangle of the projection
   (rotating calipers, ``cv2.minAreaRect``) gives the footprint ``l x w`` and ``yaw``;
   the height ``h`` is the ``height_quantile`` of the points' distances to the plane.
   The rectangle is fitted to pixel centres; on the world's rendered frames its sides
   come out within a millimetre of the truth (``tests/test_obstacle.py``), so no
   pixel-footprint correction is added (adding half a pixel pitch per side made every
   width 3.5 mm too large).

``l`` is the side nearer the world x axis (``|yaw| <= 45 deg``), matching
:func:`pickassist.geometry.obstacle_box` (length along x, width along y).
``confidence = min(1, n / n_full) * fill`` where ``fill`` is the share of the
rectangle's top-view cells (``voxel`` m) that hold a point of the box; cells whose top
the robot hides from the camera and that hold no point are not counted (unknown, not
empty).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from pickassist.geometry import CELL
from pickassist.perception.frames import Frame
from pickassist.perception.self_filter import RobotPose, RobotSelfFilter
from pickassist.perception.tracker import glove_mask

__all__ = ["ObstacleConfig", "ObstacleEstimator", "ObstacleMeasurement", "PublishGate"]


def _o3d():
    import open3d as o3d  # open3d-cpu; imported on first use (2-3 s)

    return o3d


@dataclass(frozen=True)
class ObstacleConfig:
    """Parameters of :class:`ObstacleEstimator` (see the module docstring)."""

    workspace_min: tuple[float, float, float] = (-0.30, -0.45, CELL.table_top_z - 0.05)
    workspace_max: tuple[float, float, float] = (0.50, 0.45, CELL.table_top_z + 0.60)
    voxel: float = 0.006
    plane_distance: float = 0.006
    ransac_iterations: int = 200
    min_height: float = 0.012
    eps: float = 0.02
    min_points: int = 10
    expected_xy: tuple[float, float] = CELL.obstacle_xy
    height_quantile: float = 0.99
    n_full: int = 300
    seed: int = 0
    exclude_hsv: tuple = (((16, 140, 60), (32, 255, 255)),)
    """HSV boxes of pixels that are not the box: the cloth (drawn over it in the covering task)."""
    glove_dilate_px: int = 2
    """The glove's mask grown by this many pixels (its JPEG-blurred edge)."""
    self_filter_margin: float = 0.025
    """Points within this distance (m) of the robot (or what it holds) are left out."""
    join_height_tol: float = 0.015
    """Pieces of the box top cut apart by the robot's shadow are joined when their tops agree to this (m)..."""
    join_pixels: int = 3
    """... and when they border the robot's pixels to within this many pixels."""


@dataclass(frozen=True)
class ObstacleMeasurement:
    """One measurement of the box.

    Attributes
    ----------
    detected : bool
    center : ndarray (3,)
        Box centre in the world (m): footprint centre, half the height above the table.
    size : ndarray (3,)
        ``l, w, h`` (m).
    yaw : float
        Rotation of the box's x axis about +z (rad), in (-pi/4, pi/4].
    confidence : float
    n_points : int
        Points of the box's cluster (full resolution).
    plane : ndarray (4,)
        Table plane ``n . p + d = 0``, ``n`` up.
    robot : RobotPose or None
        The robot state whose links were filtered out (None: no robot state, no filter).
    robot_points : int
        Workspace points removed as the robot's.
    """

    detected: bool
    center: np.ndarray
    size: np.ndarray
    yaw: float
    confidence: float
    n_points: int = 0
    plane: np.ndarray | None = None
    robot: RobotPose | None = None
    robot_points: int = 0


@dataclass
class ObstacleEstimator:
    """Depth frame -> the obstacle box (see the module docstring).

    Parameters
    ----------
    config : ObstacleConfig
    self_filter : RobotSelfFilter, optional
        Made on the first measurement given a robot state (it loads the robot model).
    """

    config: ObstacleConfig = field(default_factory=ObstacleConfig)
    self_filter: RobotSelfFilter | None = None

    def measure(self, frame: Frame, robot: RobotPose | None = None) -> ObstacleMeasurement:
        """Measure the box in one frame; ``detected=False`` if there is no box to see.

        Parameters
        ----------
        frame : Frame
        robot : RobotPose, optional
            The robot's state at the frame's stamp (:meth:`RobotStateHistory.nearest
            <pickassist.perception.self_filter.RobotStateHistory.nearest>`): its points are
            left out.  Without one the cloud is measured as it is.
        """
        o3d = _o3d()
        cfg = self.config
        glove = glove_mask(frame.rgb)
        if cfg.glove_dilate_px > 0:
            # the glove's edge pixels (JPEG blurs its colour into the box's) are the hand too:
            # undilated they merged into the box beside it (+8 mm length, OHTH_screw seed 3)
            k = 2 * int(cfg.glove_dilate_px) + 1
            glove = cv2.dilate(glove, np.ones((k, k), np.uint8))
        keep = glove == 0
        if cfg.exclude_hsv:
            hsv = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2HSV)
            for lo, hi in cfg.exclude_hsv:
                keep &= cv2.inRange(hsv, lo, hi) == 0
        pts, idx = frame.points(keep)
        lo, hi = np.asarray(cfg.workspace_min), np.asarray(cfg.workspace_max)
        inside = np.all((pts >= lo) & (pts <= hi), axis=1)
        pts, idx = pts[inside], idx[inside]
        removed = 0
        if robot is not None:
            if self.self_filter is None:
                self.self_filter = RobotSelfFilter(margin=cfg.self_filter_margin)
            own = self.self_filter.mask(pts, robot.joints, robot.gripper_width, robot.held_object)
            removed = int(own.sum())
            own_px = idx[own]
            pts, idx = pts[~own], idx[~own]
        none = ObstacleMeasurement(False, np.zeros(3), np.zeros(3), 0.0, 0.0, robot=robot, robot_points=removed)
        if len(pts) < 100:
            return none
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        down = cloud.voxel_down_sample(cfg.voxel)
        o3d.utility.random.seed(int(cfg.seed))
        # one thread: open3d's parallel RANSAC draws its samples in thread order, so the same
        # seed gave planes 1e-5 apart from run to run under load (test_seeded_and_deterministic)
        threads = o3d.utility.get_max_threads()
        o3d.utility.set_max_threads(1)
        try:
            plane, inl = down.segment_plane(distance_threshold=cfg.plane_distance, ransac_n=3,
                                            num_iterations=cfg.ransac_iterations)
        finally:
            o3d.utility.set_max_threads(threads)
        plane = np.asarray(plane, float)
        plane /= np.linalg.norm(plane[:3])
        if plane[2] < 0:
            plane = -plane
        if plane[2] < 0.9:  # not a table-like plane: the crop holds no table
            return none
        n, d = plane[:3], plane[3]
        dpts = np.asarray(down.points)
        above = dpts @ n + d > cfg.min_height
        if above.sum() < cfg.min_points:
            return none
        sub = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dpts[above]))
        labels = np.asarray(sub.cluster_dbscan(eps=cfg.eps, min_points=cfg.min_points, print_progress=False))
        if labels.size == 0 or labels.max() < 0:
            return none
        apts = dpts[above]
        best, best_d = -1, np.inf
        exy = np.asarray(cfg.expected_xy, float)
        for k in range(labels.max() + 1):
            cp = apts[labels == k]
            # distance from the expected place to the cluster's nearest point (0 if over it)
            dist = float(np.min(np.linalg.norm(cp[:, :2] - exy, axis=1)))
            if dist < best_d:
                best, best_d = k, dist
        h_all = pts @ n + d
        take = labels == best
        if removed:
            take = self._join_shadowed(take, labels, apts, apts @ n + d, frame, own_px)
        cl = apts[take]
        # full-resolution points of that cluster: within one voxel of its down-sampled points
        cand = h_all > cfg.min_height
        cmin, cmax = cl.min(axis=0) - cfg.voxel, cl.max(axis=0) + cfg.voxel
        cand &= np.all((pts >= cmin) & (pts <= cmax), axis=1)
        from scipy.spatial import cKDTree

        tree = cKDTree(cl)
        cidx = np.flatnonzero(cand)
        dd, _ = tree.query(pts[cidx], k=1, distance_upper_bound=cfg.voxel * 1.5)
        sel = cidx[np.isfinite(dd)]
        if len(sel) < cfg.min_points:
            return none
        bp = pts[sel]
        bh = h_all[sel]
        # plane basis: e1 = world x projected on the plane, e2 = n x e1
        e1 = np.array([1.0, 0.0, 0.0]) - n[0] * n
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        q = np.column_stack([bp @ e1, bp @ e2]).astype(np.float32)
        (rc1, rc2), (s1, s2), ang = cv2.minAreaRect(q)
        yaw = np.radians(ang)
        # l along the side nearer e1 (world x): fold yaw into (-pi/4, pi/4]
        while yaw > np.pi / 4:
            yaw -= np.pi / 2
            s1, s2 = s2, s1
        while yaw <= -np.pi / 4:
            yaw += np.pi / 2
            s1, s2 = s2, s1
        length, width = s1, s2
        height = float(np.quantile(bh, cfg.height_quantile))
        foot = rc1 * e1 + rc2 * e2
        foot = foot - (foot @ n + d) * n  # on the plane
        center = foot + n * height / 2.0
        # fill: top-view occupancy of the rectangle
        c, s = np.cos(yaw), np.sin(yaw)
        loc = (q - np.array([rc1, rc2], np.float32)) @ np.array([[c, -s], [s, c]], np.float32)
        cells = np.unique(np.floor(loc / cfg.voxel).astype(np.int64), axis=0)
        n_cells = max(int(np.ceil(length / cfg.voxel) * np.ceil(width / cfg.voxel)), 1)
        if removed:
            # cells of the top the robot hides from the camera are unknown, not empty
            n_cells = max(n_cells - self._hidden_cells(frame, own_px, cells, (rc1, rc2), (c, s), length,
                                                       width, height, e1, e2, n, d), 1)
        fill = min(1.0, len(cells) / n_cells)
        conf = min(1.0, len(sel) / cfg.n_full) * fill
        return ObstacleMeasurement(True, center, np.array([length, width, height]), float(yaw),
                                   float(np.clip(conf, 0.0, 1.0)), int(len(sel)), plane, robot, removed)

    def _join_shadowed(self, take: np.ndarray, labels: np.ndarray, apts: np.ndarray, heights: np.ndarray,
                       frame: Frame, own_px: np.ndarray) -> np.ndarray:
        """Join to the box the pieces of its top that the robot's shadow cut off.

        The arm between the camera and the box hides a band of the box top; with the arm's
        points removed the rest of the top falls apart into several DBSCAN clusters.  A
        cluster is another piece of the box when both it and the box's cluster border the
        robot in the image (a point projects within ``join_pixels`` pixels of a removed
        robot pixel) and its top (``height_quantile`` of its heights above the plane) is
        the box's to within ``join_height_tol``: a box top is flat, and nothing else in the
        cell stands that high beside it (tools <= 7 cm, boxes >= 11.7 cm).  Slivers too thin
        for a cluster of their own (DBSCAN noise) are joined point by point on the same test.
        """
        cfg = self.config
        robot_px = np.zeros(frame.depth.size, np.uint8)
        robot_px[own_px] = 1
        k = 2 * int(cfg.join_pixels) + 1
        near_robot = cv2.dilate(robot_px.reshape(frame.depth.shape), np.ones((k, k), np.uint8)) > 0
        uv, _ = frame.project(apts)
        u = np.clip(np.round(uv[:, 0]).astype(int), 0, frame.width - 1)
        v = np.clip(np.round(uv[:, 1]).astype(int), 0, frame.height - 1)
        touches = near_robot[v, u]
        if not touches[take].any():
            return take
        top = float(np.quantile(heights[take], cfg.height_quantile))
        out = take.copy()
        for j in np.unique(labels[(labels >= 0) & ~take & touches]):
            piece = labels == j
            if abs(float(np.quantile(heights[piece], cfg.height_quantile)) - top) <= cfg.join_height_tol:
                out |= piece
        # slivers too thin for a DBSCAN cluster (noise) between the robot's pixels and the
        # top's edge: each point at the top's height that borders the robot
        out |= (labels < 0) & touches & (np.abs(heights - top) <= cfg.join_height_tol)
        return out

    def _hidden_cells(self, frame: Frame, own_px: np.ndarray, cells: np.ndarray, rc, cs, length: float,
                      width: float, height: float, e1, e2, n, d) -> int:
        """Empty top-view cells of the box's rectangle whose top the robot hides from the camera.

        Each cell centre of the rectangle (``voxel`` grid in the box's frame), lifted to the
        box top, is projected into the frame; it is hidden when it lands on a pixel removed
        as the robot's (the robot stands between the camera and the box).
        """
        v = self.config.voxel
        robot_img = np.zeros(frame.depth.size, bool)
        robot_img[own_px] = True
        robot_img = robot_img.reshape(frame.depth.shape)
        i0 = np.arange(int(np.floor(-length / 2 / v)), int(np.ceil(length / 2 / v)))
        i1 = np.arange(int(np.floor(-width / 2 / v)), int(np.ceil(width / 2 / v)))
        grid = np.stack(np.meshgrid(i0, i1, indexing="ij"), -1).reshape(-1, 2)
        c, s = cs
        # loc = (q - rc) M with M = [[c, -s], [s, c]]  =>  q = rc + loc M^T
        q = np.asarray(rc, float) + ((grid + 0.5) * v) @ np.array([[c, -s], [s, c]]).T
        pw = q[:, :1] * e1 + q[:, 1:] * e2
        pw = pw - (pw @ n + d)[:, None] * n + n * height
        uv, z = frame.project(pw)
        u, w = np.round(uv[:, 0]), np.round(uv[:, 1])
        ok = (z > 0) & (u >= 0) & (u < frame.width) & (w >= 0) & (w < frame.height)
        hidden = np.zeros(len(grid), bool)
        hidden[ok] = robot_img[w[ok].astype(int), u[ok].astype(int)]
        occupied = {tuple(x) for x in cells.tolist()}
        return int(sum(1 for g, h in zip(grid.tolist(), hidden) if h and tuple(g) not in occupied))

    @staticmethod
    def message(m: ObstacleMeasurement, frame: Frame, key: str) -> dict:
        """The ``obstacle`` message (``env/obstacle``) of one measurement.

        ``inputs`` names the frame and, when the robot was filtered out, the ``robot/state``
        message whose joints were used (DESIGN section 2): a message without it was
        measured without a self-filter.
        """
        inputs = [{"key": key, "seq": int(frame.seq)}]
        if m.robot is not None:
            inputs.append({"key": m.robot.key, "seq": int(m.robot.seq)})
        return {
            "stamp_ns": int(frame.stamp_ns),
            "inputs": inputs,
            "detected": bool(m.detected),
            "center": [float(v) for v in m.center],
            "size": [float(max(v, 0.0)) for v in m.size],
            "yaw": float(m.yaw),
            "confidence": float(m.confidence),
        }


@dataclass
class PublishGate:
    """Publish when the measurement changes, and at least every ``max_interval_ns`` (message stamps).

    A change is ``detected`` flipping, the centre or the size moving by more than ``tol_m``,
    or the yaw by more than ``tol_yaw`` rad, against the last published measurement.
    """

    tol_m: float = 0.004
    tol_yaw: float = 0.03
    max_interval_ns: int = 1_000_000_000
    _last: ObstacleMeasurement | None = None
    _last_ns: int | None = None

    def should_publish(self, m: ObstacleMeasurement, stamp_ns: int) -> bool:
        last = self._last
        due = (last is None or self._last_ns is None or stamp_ns - self._last_ns >= self.max_interval_ns
               or stamp_ns < self._last_ns)
        changed = last is None or m.detected != last.detected or (m.detected and (
            np.max(np.abs(m.center - last.center)) > self.tol_m
            or np.max(np.abs(m.size - last.size)) > self.tol_m
            or abs(m.yaw - last.yaw) > self.tol_yaw))
        if due or changed:
            self._last, self._last_ns = m, int(stamp_ns)
            return True
        return False
