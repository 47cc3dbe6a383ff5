"""Hand tracker core: glove detection in HSV + depth, KCF tracking, 3-D position (no Zenoh).

The paper's cell follows the person's hand with a KCF tracker on a Kinect (Qian et al.,
section 5.3; KCF is Henriques et al. 2015, "High-speed tracking with kernelized
correlation filters", as implemented by OpenCV's ``TrackerKCF``).  This core does the
same on ``camera/hand/rgbd`` frames:

1. **Detect** (at the start and whenever the track is lost): the glove's colour in HSV,
   ``H in [h_lo, h_hi], S >= s_lo, V >= v_lo`` (OpenCV's H in 0..179), restricted to
   pixels with a depth reading; the largest connected component of at least
   ``min_area`` pixels is the hand.  Its box initialises KCF.
2. **Track**: KCF's ``update`` gives the new box.  The track is accepted only while the
   glove fills at least ``min_fill`` of the box (KCF alone happily follows an occluder);
   otherwise it is *lost* and step 1 runs on the same frame.  Inside the KCF box grown by
   ``search_margin`` the glove's pixels are taken again, which gives the precise box (KCF
   keeps its initial size; it is re-initialised when the glove's box has changed size by
   more than ``reinit_scale``).
3. **Locate**: the glove pixels with depth are back-projected
   (:meth:`~pickassist.perception.frames.Frame.deproject`); points further than
   ``outlier_m`` from their median are dropped, and the mean of the rest plus the
   glove-model ``offset`` is the hand position.  The offset goes from the centroid of the
   glove's visible surface to the palm centre (what ``sim/truth`` calls the hand); it
   is calibrated with :func:`calibrate_offset` against known positions.

``confidence = min(1, n / n_full) * min(1, fill / fill_full) * c_vis`` with ``n`` the number
of glove points used, ``fill`` the glove's share of the tracked box and ``c_vis`` the
visible-area factor of step 5.

Partial occlusion (the robot's gripper at the hand-over).  In the cell runs the gripper
holding the tool came to the resting hand, split the glove's image in two halves, and
the largest half alone moved the position 4-6 cm in one frame (series final3,
OHTH_screwdriver seed 5); those jumps started "motions" at the predictor.  Three rules
handle it honestly:

4. **Parts**: a glove split by an occluder is still one glove: every glove component of
   at least ``part_min_area`` pixels whose centre lies in the largest one's box grown by
   ``search_margin`` of its size, or by the glove's last fully visible box size if that is
   more (the largest part may be a half), is part of it.
5. **Visible area**: the glove's metric area ``A = n_px Z^2 / (fx fy)`` (``Z`` its median
   depth, so the area does not change with the distance to the camera) is compared with
   a reference ``A_ref = max(A, A_ref exp(-|dp| / area_len_m))``, the recent unoccluded
   area, forgotten along the path ``|dp|`` the hand travels (a moving hand turns and shows
   another area; a resting one does not, however long the gripper stays at it).  With
   ``v = A / A_ref``, ``c_vis = clip((v - visible_lo) / (visible_hi - visible_lo), 0, 1)``:
   a glove hidden by a third or more gets confidence 0 (its visible centroid was 3-5 cm
   off in the cell runs), one 5 % hidden keeps its full confidence.
6. **Motion gate**: a constant-velocity Kalman filter (OpenCV ``cv2.KalmanFilter``) on the
   3-D palm position, state ``x = (p, v)``, ``x_k = F x_{k-1} + w`` with ``F = [[I, dt I],
   [0, I]]`` and the white-acceleration noise ``Q = accel_std^2 [[dt^4/4 I, dt^3/2 I],
   [dt^3/2 I, dt^2 I]]``; ``dt`` from the frames' stamps (never the clock).  A measurement
   ``y`` with ``nu = y - p_pred``, ``S = P_pp + R``, is accepted when
   ``nu^T S^-1 nu <= chi2_3(gate_quantile)``: a hand (peak accelerations 4-8.5 m/s^2 in the
   demonstrations) cannot move further than that in ``dt``.  An accepted measurement
   corrects the filter with ``R = meas_std^2 I / max(c_vis, 0.05)`` (a partly hidden
   glove is a poorer measurement) and is published as measured (the filter is the gate's
   motion model: its smoothing, a fraction of a millimetre, only shifted when the
   predictor's decision threshold was crossed); a rejected one is not used, the
   prediction is published instead and the confidence is capped at
   ``gated_confidence`` (below the predictor's ``min_confidence``).  Measurements that
   disagree with the filter for longer than ``reset_after_s`` (or a track lost that long)
   restart it on the measurement.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from pickassist.perception.frames import Frame

__all__ = ["DEFAULT_GLOVE_OFFSET", "HandEstimate", "HandTracker", "TrackerConfig", "calibrate_offset",
           "glove_mask", "make_kcf"]

DEFAULT_GLOVE_OFFSET = (0.0175, 0.0133, -0.0087)
"""World-frame offset (m) from the glove's visible-surface centroid to the palm centre, for the
hand camera of :func:`pickassist.world_core.sim.default_cameras` and the glove of
:mod:`pickassist.world_core.scene` (fingers towards -x).  Measured with
:func:`calibrate_offset` on the synthetic fetch demonstration (seed 7, index 0);
``tests/test_tracker.py`` re-measures it on another demonstration and checks the two agree."""


_POS, _VEL = np.arange(3), np.arange(3, 6)  # state indices of the position and velocity


def make_kcf():
    """A new OpenCV KCF tracker (``cv2.TrackerKCF_create``, or the ``cv2.legacy`` one)."""
    if hasattr(cv2, "TrackerKCF_create"):
        return cv2.TrackerKCF_create()
    if hasattr(cv2, "legacy") and hasattr(cv2.legacy, "TrackerKCF_create"):
        return cv2.legacy.TrackerKCF_create()
    raise RuntimeError("OpenCV has no KCF tracker: install opencv-contrib-python-headless "
                       "(and not opencv-python-headless next to it)")


@dataclass(frozen=True)
class TrackerConfig:
    """Parameters of :class:`HandTracker` (see the module docstring)."""

    h_lo: int = 100
    h_hi: int = 125
    s_lo: int = 120
    v_lo: int = 40
    min_area: int = 30
    min_fill: float = 0.12
    search_margin: float = 0.5
    reinit_scale: float = 0.3
    outlier_m: float = 0.12
    offset: tuple[float, float, float] = DEFAULT_GLOVE_OFFSET
    n_full: int = 80
    fill_full: float = 0.35
    part_min_area: int = 12
    """Glove components smaller than this (pixels) are colour noise, not parts (rule 4)."""
    area_len_m: float = 0.3
    """Path length (m) over which the area reference is forgotten (rule 5)."""
    visible_lo: float = 0.65
    visible_hi: float = 0.95
    """Visible-area ratios of confidence factor 0 and 1 (rule 5)."""
    accel_std: float = 5.0
    """White-acceleration standard deviation (m/s^2) of the motion filter (rule 6)."""
    meas_std: float = 0.005
    """Standard deviation (m) of a fully visible glove's measured position (rule 6)."""
    gate_quantile: float = 0.999
    """chi-square(3) quantile of the innovation gate (rule 6)."""
    gated_confidence: float = 0.1
    """Confidence cap of a gated sample, under ``TRUSTED_HAND_CONFIDENCE`` (0.3)."""
    reset_after_s: float = 0.5
    """Disagreement with the filter (or a lost track) this long restarts it (rule 6)."""
    init_speed_std: float = 0.5
    """Standard deviation (m/s) of the velocity when the filter starts (a hand at rest or
    reaching at up to about 0.9 m/s)."""


def glove_mask(rgb: np.ndarray, cfg: TrackerConfig = TrackerConfig()) -> np.ndarray:
    """uint8 mask (255 = glove colour) of an RGB image: the HSV box of :class:`TrackerConfig`."""
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    return cv2.inRange(hsv, (cfg.h_lo, cfg.s_lo, cfg.v_lo), (cfg.h_hi, 255, 255))


@dataclass(frozen=True)
class HandEstimate:
    """One tracker output.

    Attributes
    ----------
    detected : bool
    position : ndarray (3,) or None
        Palm centre in the world (m).
    confidence : float
    box : tuple (u_min, v_min, u_max, v_max) or None
        The glove's box in the image (pixels).
    mode : str
        ``"detect"`` (found by colour on this frame), ``"track"`` (KCF), ``"lost"``.
    raw : ndarray (3,) or None
        Centroid of the glove's visible surface, before the offset.
    visible : float
        Glove area relative to the recent unoccluded area (rule 5), 0 when not detected.
    gated : bool
        The measurement was rejected by the motion gate (rule 6): ``position`` is the
        filter's prediction.
    measured : ndarray (3,) or None
        The palm position measured on this frame (``raw`` plus the offset), before the filter.
    """

    detected: bool
    position: np.ndarray | None
    confidence: float
    box: tuple | None
    mode: str
    raw: np.ndarray | None = None
    visible: float = 0.0
    gated: bool = False
    measured: np.ndarray | None = None


@dataclass
class HandTracker:
    """Glove detector + KCF tracker + depth back-projection for one hand.

    Parameters
    ----------
    config : TrackerConfig
    side : {"right", "left"}
        The hand this tracker reports (``hands/<side>``).
    """

    config: TrackerConfig = field(default_factory=TrackerConfig)
    side: str = "right"

    def __post_init__(self):
        if self.side not in ("left", "right"):
            raise ValueError(f"side must be 'left' or 'right', got {self.side!r}")
        self._kcf = None
        self._kcf_size: tuple[int, int] | None = None
        self.lost_count = 0
        self.redetections = 0
        self.gated_count = 0
        self._kernel = np.ones((3, 3), np.uint8)
        from scipy.stats import chi2  # here, not at import: 1.3 s that every importer of
        # glove_mask (the grasp and obstacle services) paid at start-up

        self._gate = float(chi2.ppf(self.config.gate_quantile, df=3))
        self._kf = None
        self._kf_stamp: int | None = None     # stamp the filter's state describes
        self._agree_stamp: int | None = None  # last stamp a measurement agreed with the filter
        self._area_ref: float | None = None
        self._area_pos: np.ndarray | None = None  # where the hand was when A_ref was last updated
        self._full_wh: tuple[int, int] | None = None  # glove box size when last fully visible

    def reset(self) -> None:
        """Forget the track (the next frame starts with a detection); the motion filter
        and the area reference are kept (a re-detected glove is gated as a tracked one)."""
        self._kcf = None
        self._kcf_size = None

    def reset_filter(self) -> None:
        """Forget the motion filter and the visible-area reference."""
        self._kf = None
        self._kf_stamp = self._agree_stamp = None
        self._area_ref = self._area_pos = None
        self._full_wh = None

    # ------------------------------------------------------------------ parts
    def _mask(self, frame: Frame) -> np.ndarray:
        m = glove_mask(frame.rgb, self.config)
        m[frame.depth <= 0] = 0
        return m

    def _largest(self, mask: np.ndarray, x0: int = 0, y0: int = 0):
        """Box (x, y, w, h) in full-image pixels, area and mask of the glove: the largest
        glove component and the parts an occluder split from it (rule 4)."""
        cfg = self.config
        n, labels, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
        if n <= 1:
            return None, 0, None
        k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        area = int(stats[k, cv2.CC_STAT_AREA])
        if area < cfg.min_area:
            return None, area, None
        x, y, w, h = (int(v) for v in stats[k, :4])
        mx, my = w * cfg.search_margin, h * cfg.search_margin
        if self._full_wh is not None:  # a half of a split glove: look as far as the whole one
            mx, my = max(mx, self._full_wh[0]), max(my, self._full_wh[1])
        parts = [j for j in range(1, n) if j != k and stats[j, cv2.CC_STAT_AREA] >= cfg.part_min_area
                 and x - mx <= cents[j, 0] <= x + w + mx and y - my <= cents[j, 1] <= y + h + my]
        if not parts:
            return (x + x0, y + y0, w, h), area, (labels == k)
        keep = [k] + parts
        comp = np.isin(labels, keep)
        xs, ys = stats[keep, 0], stats[keep, 1]
        xe, ye = xs + stats[keep, 2], ys + stats[keep, 3]
        bx, by = int(xs.min()), int(ys.min())
        return (bx + x0, by + y0, int(xe.max()) - bx, int(ye.max()) - by), int(stats[keep, 4].sum()), comp

    def _init_kcf(self, frame: Frame, box) -> None:
        x, y, w, h = box
        pad = 3
        x0, y0 = max(x - pad, 0), max(y - pad, 0)
        x1, y1 = min(x + w + pad, frame.width), min(y + h + pad, frame.height)
        self._kcf = make_kcf()
        self._kcf.init(frame.rgb, (x0, y0, x1 - x0, y1 - y0))
        self._kcf_size = (x1 - x0, y1 - y0)

    def _locate(self, frame: Frame, comp: np.ndarray, x0: int, y0: int):
        """Centroid of the glove's visible surface from the component's depth pixels."""
        vs, us = np.nonzero(comp)
        us = us + x0
        vs = vs + y0
        z = frame.depth[vs, us]
        pts = frame.deproject(us, vs, z)
        med = np.median(pts, axis=0)
        keep = np.linalg.norm(pts - med, axis=1) <= self.config.outlier_m
        if keep.sum() < max(5, self.config.min_area // 3):
            return None, 0, 0.0
        # Metric area of the visible glove (rule 5): pixels times Z^2 / (fx fy).
        zm = float(z.mean())
        return pts[keep].mean(axis=0), int(keep.sum()), len(z) * zm * zm / (frame.fx * frame.fy)

    def _visible(self, area: float, pos: np.ndarray) -> float:
        """``A / A_ref`` with ``A_ref = max(A, A_ref exp(-|dp| / area_len_m))`` (rule 5)."""
        if self._area_ref is None:
            self._area_ref = area
        else:
            moved = float(np.linalg.norm(pos - self._area_pos))
            self._area_ref = max(area, self._area_ref * float(np.exp(-moved / self.config.area_len_m)))
        self._area_pos = pos
        return area / self._area_ref if self._area_ref > 0 else 0.0

    def _new_filter(self, pos: np.ndarray, stamp: int) -> None:
        cfg = self.config
        kf = cv2.KalmanFilter(6, 3, 0, cv2.CV_64F)
        kf.measurementMatrix = np.hstack([np.eye(3), np.zeros((3, 3))])
        kf.statePost = np.concatenate([pos, np.zeros(3)]).reshape(6, 1)
        kf.errorCovPost = np.diag([cfg.meas_std ** 2] * 3 + [cfg.init_speed_std ** 2] * 3)
        self._kf, self._kf_stamp, self._agree_stamp = kf, stamp, stamp

    def _filter(self, meas: np.ndarray, stamp: int, c_vis: float):
        """Gate and filter one measured position (rule 6): ``(position, gated)``."""
        cfg = self.config
        if self._kf is None:
            self._new_filter(meas, stamp)
            return meas, False
        kf = self._kf
        dt = max(stamp - self._kf_stamp, 0) * 1e-9
        # F = [[I, dt I], [0, I]], Q = accel_std^2 [[dt^4/4 I, dt^3/2 I], [dt^3/2 I, dt^2 I]]
        # (filled by index: np.block costs as much as the whole filter step)
        i, j = _POS, _VEL
        f = np.eye(6)
        f[i, j] = dt
        q = np.zeros((6, 6))
        a2 = cfg.accel_std ** 2
        q[i, i], q[i, j], q[j, i], q[j, j] = a2 * dt ** 4 / 4, a2 * dt ** 3 / 2, a2 * dt ** 3 / 2, a2 * dt ** 2
        kf.transitionMatrix, kf.processNoiseCov = f, q
        r = cfg.meas_std ** 2 / max(c_vis, 0.05)
        i3 = np.eye(3)
        kf.measurementNoiseCov = r * i3
        pred = kf.predict()
        self._kf_stamp = stamp
        nu = meas - pred[:3, 0]
        s_mat = kf.errorCovPre[:3, :3] + r * i3
        nis = float(nu @ np.linalg.solve(s_mat, nu))  # nu^T S^-1 nu
        if nis <= self._gate:
            kf.correct(meas.reshape(3, 1))
            self._agree_stamp = stamp
            return meas, False
        # Rejected: the prediction stands (statePost = statePre after predict without correct).
        kf.statePost = kf.statePre.copy()
        kf.errorCovPost = kf.errorCovPre.copy()
        if (stamp - self._agree_stamp) * 1e-9 > cfg.reset_after_s:
            self._new_filter(meas, stamp)  # disagreeing this long: the filter is the one that is wrong
            return meas, False
        self.gated_count += 1
        return pred[:3, 0].copy(), True

    # ------------------------------------------------------------------- step
    def step(self, frame: Frame) -> HandEstimate:
        """Process one frame: track (or detect), then locate the hand in 3-D."""
        cfg = self.config
        mask = self._mask(frame)
        mode = "track"
        comp = None
        x0 = y0 = 0
        fill = 0.0
        if self._kcf is not None:
            ok, kbox = self._kcf.update(frame.rgb)
            if ok:
                kx, ky, kw, kh = (int(round(v)) for v in kbox)
                kx0, ky0 = max(kx, 0), max(ky, 0)
                kx1, ky1 = min(kx + kw, frame.width), min(ky + kh, frame.height)
                inside = mask[ky0:ky1, kx0:kx1]
                area = max((kx1 - kx0) * (ky1 - ky0), 1)
                fill = float(np.count_nonzero(inside)) / area
                if fill >= cfg.min_fill:
                    mx, my = int(kw * cfg.search_margin), int(kh * cfg.search_margin)
                    x0, y0 = max(kx0 - mx, 0), max(ky0 - my, 0)
                    x1, y1 = min(kx1 + mx, frame.width), min(ky1 + my, frame.height)
                    box, _, comp = self._largest(mask[y0:y1, x0:x1], x0, y0)
                    if box is None:
                        comp = None
            if comp is None:
                self.lost_count += 1
                self.reset()
        if comp is None:
            mode = "detect"
            x0 = y0 = 0
            box, _, comp = self._largest(mask)
            if box is None:
                return self._lost(frame)
            if self.lost_count or self.redetections:
                self.redetections += 1
            self._init_kcf(frame, box)
            fill = float(comp.sum()) / max(box[2] * box[3], 1)
        else:
            bw, bh = box[2], box[3]
            kw, kh = self._kcf_size
            if abs(bw - kw) > cfg.reinit_scale * kw or abs(bh - kh) > cfg.reinit_scale * kh:
                self._init_kcf(frame, box)
        raw, n, area = self._locate(frame, comp, x0, y0)
        if raw is None:
            return self._lost(frame)
        measured = raw + np.asarray(cfg.offset, float)
        # The path travelled is the filter's (a biased, partly hidden measurement is not a motion).
        ref_pos = measured if self._kf is None else self._kf.statePost[:3, 0].copy()
        visible = self._visible(area, ref_pos)
        c_vis = float(np.clip((visible - cfg.visible_lo) / (cfg.visible_hi - cfg.visible_lo), 0.0, 1.0))
        if visible >= cfg.visible_hi:
            self._full_wh = (box[2], box[3])
        pos, gated = self._filter(measured, frame.stamp_ns, c_vis)
        conf = min(1.0, n / cfg.n_full) * min(1.0, fill / cfg.fill_full) * c_vis
        if gated:
            conf = min(conf, cfg.gated_confidence)
        x, y, w, h = box
        return HandEstimate(True, pos, float(np.clip(conf, 0.0, 1.0)), (float(x), float(y), float(x + w - 1),
                                                                          float(y + h - 1)), mode, raw,
                            float(visible), gated, measured)

    def _lost(self, frame: Frame) -> HandEstimate:
        """No glove on this frame; a track lost for ``reset_after_s`` restarts the filter."""
        if self._agree_stamp is not None and (frame.stamp_ns - self._agree_stamp) * 1e-9 > self.config.reset_after_s:
            self.reset_filter()
        return HandEstimate(False, None, 0.0, None, "lost")

    def message(self, est: HandEstimate, frame: Frame, key: str) -> dict:
        """The ``hand_observation`` message (``hands/<side>``) of one estimate."""
        return {
            "stamp_ns": int(frame.stamp_ns),
            "inputs": [{"key": key, "seq": int(frame.seq)}],
            "side": self.side,
            "detected": bool(est.detected),
            "position": None if est.position is None else [float(v) for v in est.position],
            "confidence": float(est.confidence),
            "camera": frame.camera or "hand",
            "box": None if est.box is None else [float(v) for v in est.box],
        }


def calibrate_offset(raw_centroids, true_positions) -> np.ndarray:
    """Least-squares constant offset ``o`` minimising ``sum |raw_i + o - truth_i|^2``: the mean difference."""
    r = np.asarray(raw_centroids, float)
    t = np.asarray(true_positions, float)
    if r.shape != t.shape or r.ndim != 2 or r.shape[1] != 3 or len(r) == 0:
        raise ValueError(f"need matching (N, 3) arrays, got {r.shape} and {t.shape}")
    return (t - r).mean(axis=0)
