"""Single-axis Uniform Interval Interpolation (SUII), Qian et al., Algorithm 1.

Every demonstration is resampled at ``n_points`` equal intervals along the monotone
human axis :math:`F_{dim}` (for OCWC the hand's ``y``), so that index :math:`k` of every
resampled demonstration corresponds to the same position along that axis, whatever the
person's speed.  The reference is the mean of the resampled human trajectories.  A
partial observation is resampled from its own first axis value with the reference's mean
step, and open-end DTW (Giorgino 2009, dtw-python) of it against the reference gives the
reference index of each observed point; the index of the last one is the phase.

The resampling (Algorithm 1, lines 2-6), for a strictly monotone axis :math:`a(t)`:

.. math::

    g_k = a_0 + k\\,\\Delta,\\qquad \\Delta = (a_{T} - a_0)/(n-1),\\qquad
    x(g_k) = x_i + \\frac{g_k - a_i}{a_{i+1} - a_i}(x_{i+1} - x_i),\\quad a_i \\le g_k < a_{i+1}

applied to every human and robot column and to the time stamps, so all are aligned to
the same index sequence.

DTW backend (one function, :func:`open_end_dtw`).  Measured on this machine (2 shared
cores, Python 3.11, numpy 2.4) for a 60-point observation against a 100-point 3-D
reference, 300 repetitions (median / p99): ``dtw-python`` 1.9 ``dtw(..., open_end=True)``
with backtracking 630 / 1480 µs (symmetric2) and 650 / 850 µs (asymmetric); with
``distance_only=True`` 330 / 600 µs; dtw-python's C core alone ~270 µs (its backtracking
is Python); dtaidistance 2.5.1 ``dtw_ndim.warping_paths`` 53 ms.  The row-vectorised
numpy recursion below for the ``asymmetric`` step pattern (the same recursion as
dtw-python's ``asymmetric``; ``tests/test_suii.py`` checks path and distance agree) is the
default, about 1.7x faster than dtw-python; any other dtw-python step pattern name
(e.g. ``"symmetric2"``) routes to dtw-python.  Asymmetric suits the open end: every
observed point is matched exactly once, so ends are compared on equal terms.

Whole :meth:`SUII.estimate` on OCWC data (N = 100 demos, n_points = 100), median / p99 µs:
M = 12: 175 / 240; M = 58: 410 / 570; M = 100: 640 / 970 (under load from other sessions;
about half that on a quiet machine).  For the hot path, :class:`SUIITracker` computes only
the rows new samples add and gives identical results: ~200 µs median late in a motion.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.spatial.distance import cdist

from pickassist.errors import UserError

__all__ = [
    "NonMonotoneAxisError",
    "Resampled",
    "SUII",
    "SUIIEstimate",
    "SUIITracker",
    "open_end_dtw",
    "resample_uniform_axis",
]


class NonMonotoneAxisError(UserError, ValueError):
    """The SUII axis is not strictly monotone where it must be."""


@dataclass(frozen=True)
class Resampled:
    """A trajectory resampled on a uniform grid along one human axis.

    Attributes
    ----------
    t : ndarray, shape (M,)
        Time at which each grid point is reached (linear interpolation of the stamps).
    human : ndarray, shape (M, Dh)
        Human degrees of freedom at the grid points (the axis column equals ``axis_values``).
    robot : ndarray, shape (M, Dr) or None
        Robot degrees of freedom at the same grid points, if given.
    axis_values : ndarray, shape (M,)
        The grid :math:`g_k` along the axis.
    """

    t: np.ndarray
    human: np.ndarray
    robot: np.ndarray | None
    axis_values: np.ndarray


def _monotone_axis(a: np.ndarray, direction: float, tolerance: float, axis: int) -> np.ndarray:
    """Return the sample mask that keeps a strictly monotone axis (after tolerance clipping).

    ``direction * a`` must be non-decreasing up to ``tolerance``: reversals no larger than
    ``tolerance`` (sensor noise) are removed by dropping the samples that do not advance
    past the running maximum; a larger reversal raises.
    """
    s = direction * a
    run = np.maximum.accumulate(s)
    back = run - s
    if back.max(initial=0.0) > tolerance:
        i = int(np.argmax(back > tolerance))
        raise NonMonotoneAxisError(
            f"SUII axis {axis} is not monotone: sample {i} goes back by {back[i]:.4g} "
            f"(tolerance {tolerance:g}) against the motion's direction "
            f"({'increasing' if direction > 0 else 'decreasing'})")
    keep = np.ones(s.shape[0], dtype=bool)
    if s.shape[0] > 1:
        keep[1:] = s[1:] > run[:-1]
    return keep


def _interp_rows(x: np.ndarray, grid: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Linear interpolation of every column of ``values`` (T, D) at ``grid`` along increasing ``x``."""
    idx = np.searchsorted(x, grid, side="right") - 1
    idx = np.clip(idx, 0, x.shape[0] - 2)
    w = (grid - x[idx]) / (x[idx + 1] - x[idx])
    w = np.clip(w, 0.0, 1.0)[:, None]
    return values[idx] * (1.0 - w) + values[idx + 1] * w


def resample_uniform_axis(t, human, axis: int, n_points: int | None = None, robot=None,
                          start: float | None = None, step: float | None = None,
                          tolerance: float = 0.0, first_index: int = 0) -> Resampled:
    """Resample a trajectory on a uniform grid along ``human[:, axis]`` (Algorithm 1, l. 2-6).

    Parameters
    ----------
    t : array_like, shape (T,)
        Sample times.
    human : array_like, shape (T, Dh)
        Human trajectory; ``human[:, axis]`` must be strictly monotone (either way).
    axis : int
        The monotone axis :math:`F_{dim}`.
    n_points : int, optional
        Full-demonstration mode: ``n_points`` grid points at equal intervals from the first
        to the last axis value (both included).
    robot : array_like, shape (T, Dr), optional
        Robot trajectory, interpolated at the same positions.
    start, step : float, optional
        Partial-observation mode (give both, not ``n_points``): grid
        :math:`g_k = \\text{start} + k\\,\\text{step}` for every :math:`g_k` not beyond the last
        observed axis value.  ``step``'s sign is the motion's direction; ``start`` must lie
        within the observed range.
    tolerance : float
        Axis reversals up to this size (axis units) are treated as noise: samples that do
        not advance past the running extreme are dropped.  Default 0 (strict).

    Returns
    -------
    Resampled

    Raises
    ------
    ValueError
        On a non-monotone axis (``NonMonotoneAxisError``, also a ``UserError``), bad shapes
        or inconsistent arguments.
    """
    t = np.asarray(t, dtype=float)
    human = np.asarray(human, dtype=float)
    if human.ndim != 2 or t.ndim != 1 or t.shape[0] != human.shape[0]:
        raise ValueError(f"t must be (T,) and human (T, Dh); got {t.shape} and {human.shape}")
    if not 0 <= axis < human.shape[1]:
        raise ValueError(f"axis {axis} out of range for {human.shape[1]} human columns")
    rob = None if robot is None else np.asarray(robot, dtype=float)
    if rob is not None and (rob.ndim != 2 or rob.shape[0] != t.shape[0]):
        raise ValueError(f"robot must be (T, Dr) with T={t.shape[0]}; got {rob.shape}")
    a = human[:, axis]
    full = n_points is not None
    if full and first_index:
        raise ValueError("first_index is for the partial mode (start and step)")
    if full == (start is not None or step is not None):
        raise ValueError("give either n_points (full demo) or start and step (partial observation)")
    if full:
        if int(n_points) < 2:
            raise ValueError(f"n_points must be at least 2, got {n_points}")
        if t.shape[0] < 2 or a[-1] == a[0]:
            raise NonMonotoneAxisError(f"SUII axis {axis} does not move (first = last = {a[0]:.6g})")
        direction = 1.0 if a[-1] > a[0] else -1.0
    else:
        if start is None or step is None or not np.isfinite(step) or step == 0:
            raise ValueError("partial mode needs a finite start and a non-zero step")
        direction = 1.0 if step > 0 else -1.0
    keep = _monotone_axis(a, direction, tolerance, axis)
    if not keep.all():
        t, human, a = t[keep], human[keep], a[keep]
        rob = None if rob is None else rob[keep]
    s = direction * a
    if full:
        grid = np.linspace(a[0], a[-1], int(n_points))
    else:
        s0 = direction * float(start)
        if s0 < s[0] - 1e-12 * max(1.0, abs(s0)):
            raise ValueError(f"start {start!r} lies before the first observed axis value {a[0]!r}")
        span = s[-1] - s0
        k = int(np.floor(span / abs(step) + 1e-9)) if span >= 0 else -1
        if k < 0:
            raise ValueError(f"start {start!r} lies beyond the last observed axis value {a[-1]!r}")
        grid = float(start) + step * np.arange(int(first_index), k + 1)
        if grid.size == 0:
            dh, dr = human.shape[1], (0 if rob is None else rob.shape[1])
            return Resampled(t=np.zeros(0), human=np.zeros((0, dh)),
                             robot=None if rob is None else np.zeros((0, dr)),
                             axis_values=grid)
    g = direction * grid
    if s.shape[0] == 1:
        cols = np.column_stack([t, human] + ([rob] if rob is not None else []))
        out = np.repeat(cols, g.shape[0], axis=0)
    else:
        cols = np.column_stack([t[:, None], human] + ([rob] if rob is not None else []))
        out = _interp_rows(s, g, cols)
    dh = human.shape[1]
    h = out[:, 1:1 + dh]
    h[:, axis] = grid
    r = out[:, 1 + dh:] if rob is not None else None
    return Resampled(t=out[:, 0], human=h, robot=r, axis_values=grid)


# ----------------------------------------------------------------------------- DTW

def _asymmetric_rows(cost: np.ndarray, rows: list[np.ndarray]) -> None:
    """Append the DP rows for ``cost`` (K, N) to ``rows`` (padded rows of length N + 2).

    :math:`D_{0,0} = c_{0,0}`, :math:`D_{0,j>0} = \\infty`,
    :math:`D_{i,j} = c_{i,j} + \\min(D_{i-1,j},\\,D_{i-1,j-1},\\,D_{i-1,j-2})` (dtw-python's
    ``asymmetric`` step pattern: the query advances by one, the reference by 0, 1 or 2).
    Row ``r`` stores :math:`D_{i,j}` at ``r[2 + j]``, with two infinite padding cells.
    """
    K, N = cost.shape
    block = np.full((K, N + 2), np.inf)
    new = list(block)
    start = 0
    if not rows:
        new[0][2] = cost[0, 0]
        rows.append(new[0])
        start = 1
    tmp = np.empty(N)
    # Python lists of row views and bound ufuncs: ~150 us for 85 x 100 on the dev machine
    # against ~175 us indexing 2-D views and ~550 us with a strided (N, 3) min.
    mn, add = np.minimum, np.add
    prev = rows[-1]
    for k in range(start, K):
        mn(prev[2:], prev[1:-1], out=tmp)
        mn(tmp, prev[:-2], out=tmp)
        cur = new[k]
        add(cost[k], tmp, out=cur[2:])
        rows.append(cur)
        prev = cur


def _backtrack(rows: list[np.ndarray]) -> tuple[np.ndarray, float]:
    """Open end :math:`j^* = \\arg\\min_j D_{M-1,j}` and the path back to (0, 0).

    Every query point is matched exactly once, so the costs of different ends are
    comparable without normalisation.  On ties the diagonal is preferred, then the
    stay step, then the double step (as dtw-python's backtracking does).
    """
    M = len(rows)
    last = rows[-1][2:]
    j = int(np.argmin(last))
    dist = float(last[j])
    path = np.empty(M, dtype=np.int64)
    path[-1] = j
    inf = float("inf")
    for i in range(M - 1, 0, -1):
        prev = rows[i - 1]  # prev[2 + j] = D[i-1, j]
        best, bj = (float(prev[j + 1]), j - 1) if j >= 1 else (inf, j)
        v = float(prev[j + 2])
        if v < best:
            best, bj = v, j
        if j >= 2:
            v = float(prev[j])
            if v < best:
                best, bj = v, j - 2
        j = bj
        path[i - 1] = j
    return path, dist


def _predecessors(prev: np.ndarray) -> np.ndarray:
    """For every column ``j`` of the next DP row, the column of row ``prev`` (padded as in
    :func:`_asymmetric_rows`) that :func:`_backtrack` steps back to from ``j``.

    The same rule, vectorised: the smallest of :math:`D_{i-1,j-1}` (diagonal),
    :math:`D_{i-1,j}` (stay) and :math:`D_{i-1,j-2}` (double step), ties preferring that
    order; column 0 steps back to 0.  ``prev`` may be a stack of rows (R, N + 2): then
    one call serves every row a sample added.
    """
    n = prev.shape[-1] - 2
    j = np.arange(n)
    diag, stay, double = prev[..., 1:-1], prev[..., 2:], prev[..., :-2]
    take = stay < diag
    pred = np.where(take, j, j - 1)
    best = np.where(take, stay, diag)
    pred = np.where(double < best, j - 2, pred)
    pred[..., 0] = 0
    return pred


def _asymmetric_open_end(cost: np.ndarray) -> tuple[np.ndarray, float]:
    """Open-end DTW, asymmetric step pattern, numpy row recursion (see :func:`_asymmetric_rows`)."""
    rows: list[np.ndarray] = []
    _asymmetric_rows(cost, rows)
    return _backtrack(rows)


def open_end_dtw(query: np.ndarray, reference: np.ndarray,
                 step_pattern: str = "asymmetric") -> tuple[np.ndarray, float]:
    """Open-end DTW of ``query`` (M, D) against ``reference`` (N, D) with Euclidean costs.

    Returns the reference index matched to each query point (shape (M,), non-decreasing,
    starting at 0) and the accumulated distance.  ``"asymmetric"`` uses the numpy recursion
    (:func:`_asymmetric_open_end`); any other name is a dtw-python step pattern (e.g.
    ``"symmetric2"``) run by ``dtw.dtw(..., open_end=True)``, where each query index keeps
    the largest reference index it is aligned with.
    """
    q = np.asarray(query, dtype=float)
    r = np.asarray(reference, dtype=float)
    cost = cdist(q, r)  # Euclidean local distance, as dtw-python's default
    if q.shape[0] == 1:
        return np.zeros(1, dtype=np.int64), float(cost[0, 0])
    if step_pattern == "asymmetric":
        return _asymmetric_open_end(cost)
    import dtw as dtw_python

    al = dtw_python.dtw(cost, step_pattern=step_pattern, open_end=True)
    idx = np.zeros(q.shape[0], dtype=np.int64)
    np.maximum.at(idx, al.index1, al.index2)
    return idx, float(al.distance)


# ----------------------------------------------------------------------------- SUII

@dataclass(frozen=True)
class SUIIEstimate:
    """SUII's phase estimate of a partial observation.

    Attributes
    ----------
    index_last : int
        Reference index of the last resampled observed point (the phase index).
    indices : ndarray, shape (M,)
        Reference index of each resampled observed point.
    observation : Resampled
        The observation resampled with the reference's step.
    n_points : int
        Length of the reference grid.
    distance : float
        Accumulated DTW distance of the alignment.
    """

    index_last: int
    indices: np.ndarray
    observation: Resampled
    n_points: int
    distance: float = float("nan")

    @property
    def phase_last(self) -> float:
        """``index_last / (n_points - 1)``, in [0, 1]."""
        return self.index_last / (self.n_points - 1)


class SUII:
    """Single-axis Uniform Interval Interpolation phase estimator (Qian et al., Algorithm 1).

    Parameters
    ----------
    axis : int
        Index of the monotone human column :math:`F_{dim}`.
    n_points : int
        Grid points per demonstration (the paper uses 100).
    step_pattern : str
        DTW step pattern, see :func:`open_end_dtw` (default ``"asymmetric"``).
    tolerance : float
        Axis reversal treated as noise in observations (see :func:`resample_uniform_axis`);
        demonstrations are always resampled strictly.
    """

    def __init__(self, axis: int, n_points: int = 100, step_pattern: str = "asymmetric",
                 tolerance: float = 0.0) -> None:
        if n_points < 2:
            raise ValueError(f"n_points must be at least 2, got {n_points}")
        self.axis = int(axis)
        self.n_points = int(n_points)
        self.step_pattern = step_pattern
        self.tolerance = float(tolerance)
        self.resampled_human: np.ndarray | None = None
        self.resampled_robot: np.ndarray | None = None
        self.resampled_t: np.ndarray | None = None
        self.reference: np.ndarray | None = None
        self.start: float | None = None
        self.step: float | None = None

    def fit(self, demos: Sequence[tuple]) -> "SUII":
        """Resample every demo ``(t, human, robot)`` (robot may be None) at ``n_points``.

        Stores ``resampled_human`` (N, n_points, Dh), ``resampled_robot`` (N, n_points, Dr)
        (None if no robot was given), ``resampled_t`` (N, n_points), the ``reference`` =
        mean resampled human trajectory (Algorithm 1, line 7), and the mean ``start`` and
        mean signed ``step`` along the axis.
        """
        if len(demos) == 0:
            raise ValueError("SUII.fit needs at least one demonstration")
        res = []
        for k, item in enumerate(demos):
            t, human = item[0], item[1]
            robot = item[2] if len(item) > 2 else None
            try:
                res.append(resample_uniform_axis(t, human, self.axis, self.n_points, robot=robot))
            except ValueError as exc:
                raise type(exc)(f"demonstration {k}: {exc}") from None
        dirs = {float(np.sign(r.axis_values[-1] - r.axis_values[0])) for r in res}
        if len(dirs) != 1:
            raise NonMonotoneAxisError("SUII.fit: demonstrations move along the axis in "
                                       "opposite directions")
        self.resampled_human = np.stack([r.human for r in res])
        self.resampled_t = np.stack([r.t for r in res])
        self.resampled_robot = (np.stack([r.robot for r in res])
                                if all(r.robot is not None for r in res) else None)
        self.reference = self.resampled_human.mean(axis=0)
        self._reference_t = (self.resampled_t - self.resampled_t[:, :1]).mean(axis=0)
        self.start = float(np.mean([r.axis_values[0] for r in res]))
        self.step = float(np.mean([(r.axis_values[-1] - r.axis_values[0]) / (self.n_points - 1)
                                   for r in res]))
        return self

    @property
    def reference_t(self) -> np.ndarray:
        """Mean time since the demo's start at which each index is reached, shape (n_points,)."""
        self._check_fitted()
        return self._reference_t

    @classmethod
    def from_reference(cls, axis: int, n_points: int, reference, reference_t, start: float,
                       step: float, step_pattern: str = "asymmetric",
                       tolerance: float = 0.0) -> "SUII":
        """A fitted estimator from its parameters alone (a model file), without the demos.

        ``resampled_*`` stay None: only :meth:`estimate` and :class:`SUIITracker` need
        the reference, its times, the start and the step.
        """
        suii = cls(axis, n_points, step_pattern=step_pattern, tolerance=tolerance)
        reference = np.array(reference, dtype=float)
        reference_t = np.array(reference_t, dtype=float)
        if reference.ndim != 2 or reference.shape[0] != n_points or not 0 <= axis < reference.shape[1]:
            raise ValueError(f"SUII reference must have shape ({n_points}, Dh) with axis {axis} "
                             f"inside it, got {reference.shape}")
        if reference_t.shape != (n_points,):
            raise ValueError(f"SUII reference_t must have shape ({n_points},), got {reference_t.shape}")
        if not (np.isfinite(start) and np.isfinite(step) and step != 0.0):
            raise ValueError(f"SUII start and step must be finite and step non-zero, got {start}, {step}")
        suii.reference, suii._reference_t = reference, reference_t
        suii.start, suii.step = float(start), float(step)
        return suii

    def _check_fitted(self) -> None:
        if self.reference is None:
            raise RuntimeError("SUII is not fitted; call fit() first")

    def resample_observation(self, t_obs, human_obs) -> Resampled:
        """The observation on the grid from its own first axis value in the reference's step."""
        self._check_fitted()
        human_obs = np.asarray(human_obs, dtype=float)
        return resample_uniform_axis(t_obs, human_obs, self.axis, start=float(human_obs[0, self.axis]),
                                     step=self.step, tolerance=self.tolerance)

    def estimate(self, t_obs, human_obs) -> SUIIEstimate:
        """Phase of a partial observation (Algorithm 1, lines 8-10).

        The observation is resampled from its first axis value with the reference's step
        and aligned to :attr:`reference` by open-end DTW; ``indices[k]`` is the reference
        index of resampled point ``k`` and ``index_last`` the phase index.
        """
        obs = self.resample_observation(t_obs, human_obs)
        idx, dist = open_end_dtw(obs.human, self.reference, self.step_pattern)
        idx = np.minimum(idx, self.n_points - 1)
        return SUIIEstimate(index_last=int(idx[-1]), indices=idx, observation=obs,
                            n_points=self.n_points, distance=dist)

    def true_index(self, t_full, human_full, t_cut: float) -> int:
        """Index of the test demo's own ``n_points`` grid reached by time ``t_cut``.

        The demo is resampled over its full axis range; the result is the largest
        :math:`k` with :math:`t_k \\le t_{cut}` (0 if ``t_cut`` precedes the start).
        """
        r = resample_uniform_axis(t_full, human_full, self.axis, self.n_points)
        k = int(np.searchsorted(r.t, float(t_cut) + 1e-12, side="right")) - 1
        return int(min(max(k, 0), self.n_points - 1))


class SUIITracker:
    """Incremental :meth:`SUII.estimate` for one growing observation (the per-step hot path).

    SUII's resampled observation points and DTW rows never change once computed: grid
    point :math:`g_k` is interpolated between the samples either side of it, which later
    samples (further along the monotone axis) do not alter, and row :math:`i` of the
    asymmetric DP depends only on rows :math:`< i`.  So each :meth:`update` resamples and
    aligns only the grid points the new samples added, then backtracks.  The result equals
    ``suii.estimate(t_obs, human_obs)`` (tested); the step pattern is always
    ``"asymmetric"``.  An observation that does not extend the previous one (different
    first samples, fewer samples) starts over.
    """

    def __init__(self, suii: SUII) -> None:
        suii._check_fitted()
        self.suii = suii
        self.reset()

    def reset(self) -> None:
        """Forget the cached observation."""
        self._t = np.zeros(0)
        self._h = np.zeros((0, 0))
        self._rows: list[np.ndarray] = []
        self._pred: list[list[int] | None] = []
        self._path = np.zeros(0, dtype=np.int64)
        self._obs_t: list[np.ndarray] = []
        self._obs_h: list[np.ndarray] = []
        self._obs_a: list[np.ndarray] = []
        self._n_grid = 0
        self._start: float | None = None

    def _extends(self, t: np.ndarray, h: np.ndarray) -> bool:
        n = self._t.shape[0]
        return (n > 0 and t.shape[0] >= n and h.shape[1] == self._h.shape[1]
                and np.array_equal(t[:n], self._t) and np.array_equal(h[:n], self._h))

    def update(self, t_obs, human_obs) -> SUIIEstimate:
        """Phase of the observation so far (all samples since the motion started)."""
        s = self.suii
        t = np.asarray(t_obs, dtype=float)
        h = np.asarray(human_obs, dtype=float)
        if not self._extends(t, h):
            self.reset()
            self._start = float(h[0, s.axis])
        new = resample_uniform_axis(t, h, s.axis, start=self._start, step=s.step,
                                    tolerance=s.tolerance, first_index=self._n_grid)
        if new.t.shape[0]:
            _asymmetric_rows(cdist(new.human, s.reference), self._rows)
            self._obs_t.append(new.t)
            self._obs_h.append(new.human)
            self._obs_a.append(new.axis_values)
            self._n_grid += new.t.shape[0]
            if len(self._obs_t) > 1:  # keep one array each so the next concatenate is cheap
                self._obs_t = [np.concatenate(self._obs_t)]
                self._obs_h = [np.concatenate(self._obs_h)]
                self._obs_a = [np.concatenate(self._obs_a)]
        self._t, self._h = t.copy(), h.copy()
        idx, dist = self._backtrack()
        idx = np.minimum(idx, s.n_points - 1)
        obs = Resampled(t=self._obs_t[0], human=self._obs_h[0], robot=None,
                        axis_values=self._obs_a[0])
        return SUIIEstimate(index_last=int(idx[-1]), indices=idx, observation=obs,
                            n_points=s.n_points, distance=dist)

    def _backtrack(self) -> tuple[np.ndarray, float]:
        """:func:`_backtrack` of the rows so far, reusing the previous path.

        Each row's step-back columns are computed once (:func:`_predecessors`), so the
        path from any cell is fixed once its row exists.  Walking back from the new open
        end, the walk joins the previous path as soon as it reaches one of its cells, and
        from there on is that path: only the steps to that cell are taken (in replays of
        cell runs a median of 5, about the rows a 10 Hz sample adds, against ~65 for the
        whole path).  Same path and distance as :func:`_backtrack` (tested).
        """
        rows = self._rows
        first = len(self._pred)
        if first == 0 and rows:
            self._pred.append(None)  # row 0 has no predecessor
            first = 1
        if first < len(rows):
            # One vectorised call for all rows this update added (a sample adds ~5).
            self._pred.extend(_predecessors(np.stack(rows[first - 1:-1])).tolist())
        m = len(rows)
        last = rows[-1][2:]
        j = int(np.argmin(last))
        dist = float(last[j])
        old = self._path
        n_old = old.shape[0]
        path = np.empty(m, dtype=np.int64)
        path[-1] = j
        pred = self._pred
        for i in range(m - 1, 0, -1):
            j = pred[i][j]
            r = i - 1
            if r < n_old and old[r] == j:
                path[:i] = old[:i]
                break
            path[r] = j
        self._path = path
        return path, dist  # the caller clips it into a new array
