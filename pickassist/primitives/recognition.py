"""Task recognition from IProMP likelihoods (Maeda et al. 2017, §5; Qian et al. §4).

The probability of task ``k`` given the observed human points is

    p(k | y) = p(y | k) p(k) / sum_j p(y | j) p(j),

with ``p(y | k)`` the marginal likelihood of the points under task ``k``'s IProMP
(:meth:`IProMP.log_likelihood`).  It is computed from log-likelihoods with log-sum-exp,
so very negative log-likelihoods (long observations) never underflow.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from pickassist.errors import UserError

from .interaction import IProMP


def _logsumexp(a: np.ndarray) -> float:
    """``log(sum(exp(a)))`` of a 1-D float array, the same floats as
    ``scipy.special.logsumexp(a)`` (SciPy 1.15+) without its array-API dispatch.

    SciPy's algorithm (Blanchard, Higham and Higham 2021): with ``a* = max(a)`` taken by
    the ``m`` entries equal to it and the others' shifted sum
    ``s = sum_{a_i < a*} exp(a_i - a*) / m``,

        logsumexp(a) = log1p(s) + log(m) + a*,

    falling back to ``log(sum(exp(a)))`` when that is not finite (every entry ``-inf``).
    The same numpy ufuncs on the same shapes and in the same order as SciPy's code, so
    every result is bit-identical (``tests/test_recognition_fast.py``); SciPy's generic
    path cost ~0.1 ms per call, a noticeable share of the predictor's per-sample budget.
    """
    a = a.reshape(-1)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        out_inf = np.log(np.sum(np.exp(a), keepdims=True))
        a_max = np.max(a, keepdims=True)
        i_max = a == a_max
        m = np.sum(i_max.astype(a.dtype), keepdims=True, dtype=a.dtype)
        rest = a.copy()
        rest[i_max] = -np.inf
        s = np.sum(np.exp(rest - a_max), keepdims=True, dtype=a.dtype)
        s = np.where(s == 0, s, s / m)
        out = np.log1p(s) + np.log(m) + a_max
    return float(out[0] if np.isfinite(out[0]) else out_inf[0])


def _log_priors(names: list[str], priors: Mapping[str, float] | None) -> np.ndarray:
    if priors is None:
        return np.zeros(len(names))
    missing = [n for n in names if n not in priors]
    if missing:
        raise UserError(f"priors: no prior for task(s) {missing}")
    extra = [n for n in priors if n not in names]
    if extra:
        raise UserError(f"priors: prior given for unknown task(s) {extra}")
    out = np.empty(len(names))
    for i, n in enumerate(names):
        try:
            p = float(priors[n])
        except (TypeError, ValueError):
            raise UserError(f"priors[{n!r}]: not a number ({priors[n]!r})") from None
        if not (math.isfinite(p) and p > 0.0):
            raise UserError(f"priors[{n!r}]: must be a positive finite number, got {p!r}")
        out[i] = math.log(p)
    return out  # unnormalised: normalisation cancels below


def task_probabilities(
    log_likelihoods: Mapping[str, float], priors: Mapping[str, float] | None = None
) -> dict[str, float]:
    """Posterior task probabilities ``p(k | y) ∝ exp(log p(y | k)) p(k)``.

    Parameters
    ----------
    log_likelihoods : mapping task -> float
        ``log p(y | k)``; ``-inf`` is allowed (probability 0) but not for every task.
    priors : mapping task -> float, optional
        Positive prior weights (normalised here); default uniform.

    Returns
    -------
    dict task -> float
        Sums to 1 (log-sum-exp normalisation).

    Raises
    ------
    UserError
        Empty input, NaN or ``+inf`` log-likelihood, all ``-inf``, or a prior that is
        missing, extra, non-positive or not finite.
    """
    names = list(log_likelihoods)
    if not names:
        raise UserError("task_probabilities: no tasks given")
    ll = np.empty(len(names))
    for i, n in enumerate(names):
        try:
            v = float(log_likelihoods[n])
        except (TypeError, ValueError):
            raise UserError(f"log_likelihoods[{n!r}]: not a number") from None
        if math.isnan(v) or v == math.inf:
            raise UserError(f"log_likelihoods[{n!r}]: must be finite or -inf, got {v!r}")
        ll[i] = v
    if np.all(np.isneginf(ll)):
        raise UserError("task_probabilities: every task has log-likelihood -inf")
    logp = ll + _log_priors(names, priors)
    logp = logp - _logsumexp(logp)
    p = np.exp(logp)
    p /= p.sum()
    return {n: float(v) for n, v in zip(names, p)}


class TaskRecognizer:
    """Recognise the task from its IProMPs' likelihoods (Maeda et al. 2017, §5).

    Parameters
    ----------
    models : mapping task -> IProMP
    priors : mapping task -> float, optional
        Positive prior weights; default uniform.
    """

    def __init__(self, models: Mapping[str, IProMP], priors: Mapping[str, float] | None = None):
        if not models:
            raise UserError("TaskRecognizer: no task models given")
        for name, m in models.items():
            if not isinstance(m, IProMP):
                raise UserError(f"TaskRecognizer: model {name!r} is not an IProMP ({type(m).__name__})")
        self.models = dict(models)
        _log_priors(list(self.models), priors)  # validate now
        self.priors = None if priors is None else dict(priors)

    def log_likelihoods(self, observations: Mapping[str, tuple], noise=1e-4) -> dict[str, float]:
        """``log p(y | k)`` per task, each under its own phase estimate."""
        missing = [n for n in self.models if n not in observations]
        if missing:
            raise UserError(f"TaskRecognizer: no observations for task(s) {missing}")
        out = {}
        for name, model in self.models.items():
            z_obs, human_obs = observations[name]
            out[name] = model.log_likelihood(z_obs, human_obs, noise)
        return out

    def probabilities(self, observations: Mapping[str, tuple], noise=1e-4) -> dict[str, float]:
        """Posterior task probabilities.

        Parameters
        ----------
        observations : mapping task -> (z_obs (M,), human_obs (M, Dh))
            The same human points with each task's own phases (each task may have its
            own phase estimate).
        noise : float or ndarray
            Observation variance, see :meth:`ProMP.condition`.
        """
        return task_probabilities(self.log_likelihoods(observations, noise), self.priors)
