"""The recognition's own log-sum-exp gives SciPy's floats exactly (bit for bit)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import logsumexp

from pickassist.primitives.recognition import _logsumexp, task_probabilities


def _cases():
    rng = np.random.default_rng(7)
    for n in range(1, 9):
        for _ in range(200):
            yield rng.normal(0.0, 10.0 ** rng.integers(0, 5), n)
    yield np.array([-np.inf, 3.0, -np.inf, -1.0])  # tasks that cannot be (-inf)
    yield np.array([2.0, 2.0, 2.0, 1.0])  # a shared maximum (m = 3)
    yield np.array([-1e300, -1e300 * 0.5, 5.0])
    yield np.array([-12345.678, -12345.679, -20000.0, -np.inf])  # long observations
    yield np.array([700.0, 710.0, -700.0])  # exp would overflow without the shift


@pytest.mark.parametrize("a", list(_cases())[::37] + list(_cases())[-5:])
def test_equals_scipy_bit_for_bit(a):
    ours, theirs = _logsumexp(a.copy()), float(logsumexp(a))
    assert np.float64(ours).tobytes() == np.float64(theirs).tobytes(), (a, ours, theirs)


def test_every_case_and_the_probabilities_equal_scipys():
    for a in _cases():
        assert np.float64(_logsumexp(a.copy())).tobytes() == np.float64(logsumexp(a)).tobytes(), a
    ll = {"A": -1200.5, "B": -1190.25, "C": -np.inf, "D": -1190.25}
    p = task_probabilities(ll)
    logp = np.array(list(ll.values()))
    ref = np.exp(logp - logsumexp(logp))
    ref /= ref.sum()
    assert [p[k] for k in ll] == ref.tolist() and p["C"] == 0.0


def test_all_minus_infinity_gives_minus_infinity_like_scipy():
    a = np.full(3, -np.inf)
    assert _logsumexp(a) == logsumexp(a) == -np.inf
