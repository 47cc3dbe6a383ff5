"""From SUII indices back to time, so a predicted trajectory can be executed.

SUII (Qian et al., Algorithm 1) gives the phase as an index into a grid that is uniform
along the monotone axis, not in time.  A prediction on that grid is executed by giving
each index a time.  The demonstrations tell the mean time :math:`\\bar t_k` (since the
demo's start) at which index :math:`k` is reached (``SUII.reference_t``); the
observation tells how fast this person is going relative to that mean.

With the observation's last resampled point matched to reference index :math:`i_L` at
time :math:`t^{o}_L`, and the first point matched past the first point's index (usually
the second point) matched to :math:`i_1` at :math:`t^{o}_1` (``estimate.observation.t``),
the observed rate of progress relative to the demos is

.. math::

    r = \\frac{t^{o}_L - t^{o}_1}{\\bar t_{i_L} - \\bar t_{i_1}}

(:func:`time_scale`; :math:`r > 1` means slower than the demos' mean; :math:`r = 1` until
the observation has progressed over an index past its first point's), and every index is
given

.. math::

    \\hat t_k = t^{o}_L + r\\,(\\bar t_k - \\bar t_{i_L}).

The first point is left out of the rate: it is where the hand was when a motion was
seen to start (in the cell, the last resting sample before the hand had moved 2 cm), and
the time it was reached says when the start detector fired, not when the person started.
The demos' times do start at the person's start, and their first index takes the slow
first part of a reach: 0.29 s of a 2.4 s covering.  Counted from the first point, the
person of a cell covering run went at :math:`r = 0.35` of the demos' pace instead of 0.82,
and the plans predicted the motion's end 1.1 s early at phase 0.1 (median of 10 runs;
0.5-0.8 s early on hand-overs and fetches); from the second point, within 0.2 s from
phase 0.2 on.

For :math:`k > i_L` the hand has not yet reached grid point :math:`k` by the last observed
sample at ``t_obs_last``, so if :math:`\\hat t_{i_L+1} < t_{obs,last}` the future part is
delayed by the difference (it starts at ``t_obs_last``).  This is the constant-rate
extrapolation of the time-scaling factor :math:`\\alpha = 1/r` of Maeda et al. (2017),
applied on the SUII grid.
"""

from __future__ import annotations

import numpy as np

from pickassist.phase.suii import SUIIEstimate

__all__ = ["index_at_time", "index_times", "time_at_index", "time_scale"]


def time_scale(estimate: SUIIEstimate, reference_t: np.ndarray) -> float:
    """Observed time per index relative to the demos' mean, :math:`r`, from the first
    point matched past the first point's index to the last (see module docstring);
    1.0 until the observation has progressed past that point."""
    ref = np.asarray(reference_t, dtype=float)
    idx = np.asarray(estimate.indices)
    il = int(estimate.index_last)
    past = np.flatnonzero(idx > idx[0])
    if past.size == 0:
        return 1.0
    j = int(past[0])
    i1 = int(idx[j])
    d_ref = float(ref[il] - ref[i1])
    obs_t = estimate.observation.t
    d_obs = float(obs_t[-1] - obs_t[j])
    if il <= i1 or d_ref <= 1e-9 or d_obs <= 0.0:
        return 1.0
    return d_obs / d_ref


def index_times(estimate: SUIIEstimate, reference_t: np.ndarray, t_obs_last: float) -> np.ndarray:
    """Time at which each grid index is (or was) reached, shape (n_points,).

    Parameters
    ----------
    estimate : SUIIEstimate
        From :meth:`pickassist.phase.suii.SUII.estimate`.
    reference_t : ndarray, shape (n_points,)
        Mean time (since each demo's start) of reaching each index (``SUII.reference_t``).
    t_obs_last : float
        Stamp of the last observed sample.

    Returns
    -------
    ndarray, shape (n_points,)
        :math:`\\hat t_k = t^{o}_L + r(\\bar t_k - \\bar t_{i_L})`, future indices delayed so
        none is before ``t_obs_last``; non-decreasing when ``reference_t`` is.
    """
    ref = np.asarray(reference_t, dtype=float)
    if ref.shape != (estimate.n_points,):
        raise ValueError(f"reference_t must have shape ({estimate.n_points},), got {ref.shape}")
    r = time_scale(estimate, ref)
    il = int(estimate.index_last)
    t_l = float(estimate.observation.t[-1])
    out = t_l + r * (ref - ref[il])
    if il + 1 < out.shape[0]:
        lag = float(t_obs_last) - out[il + 1]
        if lag > 0:
            out[il + 1:] += lag
    return out


def time_at_index(times: np.ndarray, index: float) -> float:
    """Time of a (fractional) index by linear interpolation in ``times`` (from :func:`index_times`)."""
    times = np.asarray(times, dtype=float)
    return float(np.interp(index, np.arange(times.shape[0]), times))


def index_at_time(times: np.ndarray, t: float) -> float:
    """Inverse of :func:`time_at_index`: fractional index reached at time ``t`` (clipped).

    ``times`` must be non-decreasing (as :func:`index_times` returns); where several
    indices share one time the result is any index among them, so pass strictly
    increasing times where exactness matters.
    """
    times = np.asarray(times, dtype=float)
    return float(np.interp(t, times, np.arange(times.shape[0], dtype=float)))
