"""SUII (Qian et al., Algorithm 1): resampling invariants, warp recovery, DTW backends."""

from __future__ import annotations


import numpy as np
import pytest

from pickassist.errors import UserError
from pickassist.phase.suii import SUII, SUIITracker, open_end_dtw, resample_uniform_axis


def _curve(s: np.ndarray) -> np.ndarray:
    """A covering-like hand path as a function of the progress s in [0, 1]."""
    y = -0.36 + 0.72 * s
    z = 0.79 + 0.25 * np.sin(np.pi * s) ** 2
    x = 0.20 + 0.01 * np.sin(2 * np.pi * s)
    return np.column_stack([x, y, z])


def _demo(T: float, warp: float, n: int):
    t = np.linspace(0.0, T, n)
    tau = t / T
    tau = tau + warp / np.pi * np.sin(np.pi * tau)
    s = tau ** 3 * (10 - 15 * tau + 6 * tau ** 2)
    h = _curve(s)
    return t, h, h + np.array([-0.26, 0.0, 0.0])


@pytest.fixture(scope="module")
def fitted():
    rng = np.random.default_rng(0)
    demos = [_demo(2.0 + 0.3 * rng.standard_normal(), 0.3 * rng.uniform(-1, 1), 50 + 3 * i)
             for i in range(20)]
    return SUII(axis=1, n_points=100).fit(demos), demos


def test_resample_full_uniform_spacing_endpoints_alignment():
    t, h, r = _demo(2.0, 0.2, 73)
    res = resample_uniform_axis(t, h, axis=1, n_points=100, robot=r)
    assert res.human.shape == (100, 3) and res.robot.shape == (100, 3) and res.t.shape == (100,)
    np.testing.assert_allclose(np.diff(res.axis_values), 0.72 / 99, rtol=1e-12)
    np.testing.assert_array_equal(res.human[:, 1], res.axis_values)
    assert res.axis_values[0] == h[0, 1] and res.axis_values[-1] == h[-1, 1]
    assert res.t[0] == t[0] and res.t[-1] == pytest.approx(t[-1])
    np.testing.assert_allclose(res.human[[0, -1]], h[[0, -1]], atol=1e-12)
    # The other axes are the curve's values at those axis positions (linear interpolation
    # error of a smooth curve sampled at 73 points: < 1 mm here).
    s_grid = (res.axis_values + 0.36) / 0.72
    np.testing.assert_allclose(res.human, _curve(s_grid), atol=1e-3)
    # robot aligned to the same index sequence: same positions shifted by the offset
    np.testing.assert_allclose(res.robot - res.human, np.tile([-0.26, 0, 0], (100, 1)), atol=1e-12)
    # time is increasing and matches the demo's own time at those positions
    assert np.all(np.diff(res.t) > 0)


def test_resample_exact_for_linear_data():
    t = np.array([0.0, 0.5, 1.5, 2.0])
    a = np.array([0.0, 1.0, 2.0, 4.0])
    h = np.column_stack([a, 3 * a + 1])
    res = resample_uniform_axis(t, h, axis=0, n_points=5)
    np.testing.assert_allclose(res.axis_values, [0, 1, 2, 3, 4])
    np.testing.assert_allclose(res.human[:, 1], 3 * res.axis_values + 1)
    np.testing.assert_allclose(res.t, [0.0, 0.5, 1.5, 1.75, 2.0])


def test_resample_partial_mode():
    t = np.linspace(0, 1, 11)
    h = np.column_stack([t * 2.0, np.sin(t)])
    res = resample_uniform_axis(t, h, axis=0, start=0.3, step=0.25)
    np.testing.assert_allclose(res.axis_values, 0.3 + 0.25 * np.arange(7))
    assert res.axis_values[-1] <= 2.0
    np.testing.assert_allclose(res.t, res.axis_values / 2.0)
    assert res.robot is None


def test_resample_decreasing_axis():
    t = np.linspace(0, 1, 21)
    h = np.column_stack([0.42 - 0.12 * t, 0.1 * t])
    full = resample_uniform_axis(t, h, axis=0, n_points=13)
    np.testing.assert_allclose(full.axis_values, np.linspace(0.42, 0.30, 13))
    np.testing.assert_allclose(full.t, np.linspace(0, 1, 13), atol=1e-12)
    part = resample_uniform_axis(t[:10], h[:10], axis=0, start=0.42, step=-0.01)
    assert np.all(np.diff(part.axis_values) < 0)


def test_non_monotone_axis_rejected():
    t = np.linspace(0, 1, 10)
    h = np.column_stack([np.sin(3 * t), t])
    with pytest.raises(ValueError, match="not monotone") as info:
        resample_uniform_axis(t, h, axis=0, n_points=10)
    assert isinstance(info.value, UserError)


def test_tolerance_drops_small_reversals():
    t = np.linspace(0, 1, 6)
    a = np.array([0.0, 0.2, 0.199, 0.5, 0.8, 1.0])
    h = np.column_stack([a, t])
    with pytest.raises(ValueError):
        resample_uniform_axis(t, h, axis=0, n_points=5)
    res = resample_uniform_axis(t, h, axis=0, n_points=5, tolerance=0.005)
    assert np.all(np.diff(res.t) > 0)


def test_fit_shapes_and_reference(fitted):
    suii, demos = fitted
    assert suii.resampled_human.shape == (20, 100, 3)
    assert suii.resampled_robot.shape == (20, 100, 3)
    assert suii.resampled_t.shape == (20, 100)
    np.testing.assert_allclose(suii.reference, suii.resampled_human.mean(axis=0))
    assert suii.start == pytest.approx(-0.36) and suii.step == pytest.approx(0.72 / 99)
    assert suii.reference_t[0] == 0.0 and np.all(np.diff(suii.reference_t) > 0)


@pytest.mark.parametrize("warp", [-0.6, -0.3, 0.0, 0.3, 0.6])
@pytest.mark.parametrize("frac", [0.25, 0.5, 0.8])
def test_recovers_warp_of_mean(fitted, warp, frac):
    """A time-warped copy of the mean, cut at some time: the phase is its true index ±2."""
    suii, _ = fitted
    # The reference as a function of the axis, traversed with a new time law.
    T = 3.1
    t = np.linspace(0, T, 140)
    tau = t / T + warp / np.pi * np.sin(np.pi * t / T)
    s = tau ** 3 * (10 - 15 * tau + 6 * tau ** 2)
    y = -0.36 + 0.72 * s
    ref = suii.reference
    h = np.column_stack([np.interp(y, ref[:, 1], ref[:, k]) for k in range(3)])
    cut = int(frac * 140)
    est = suii.estimate(t[:cut], h[:cut])
    true = suii.true_index(t, h, t[cut - 1])
    assert abs(est.index_last - true) <= 2, (est.index_last, true)
    assert est.phase_last == pytest.approx(est.index_last / 99)
    assert est.indices[0] == 0 and np.all(np.diff(est.indices) >= 0)
    assert est.indices.shape == (est.observation.t.shape[0],)


def test_estimate_on_a_training_demo(fitted):
    suii, demos = fitted
    t, h, _ = demos[3]
    for cut in (5, 20, 35, len(t)):
        est = suii.estimate(t[:cut], h[:cut])
        assert abs(est.index_last - suii.true_index(t, h, t[cut - 1])) <= 2


def test_true_index_bounds(fitted):
    suii, demos = fitted
    t, h, _ = demos[0]
    assert suii.true_index(t, h, t[0] - 1.0) == 0
    assert suii.true_index(t, h, t[-1]) == 99
    mid = suii.true_index(t, h, 0.5 * (t[0] + t[-1]))
    assert 20 < mid < 80


def test_numpy_dtw_matches_dtw_python():
    import dtw as dtw_python

    rng = np.random.default_rng(1)
    for M, N in [(2, 5), (17, 40), (60, 100), (100, 100)]:
        ref = np.cumsum(rng.random((N, 3)), axis=0)
        q = ref[: min(M, N)][np.sort(rng.integers(0, min(M, N), size=M))] + 0.05 * rng.standard_normal((M, 3))
        path, dist = open_end_dtw(q, ref)
        cost = np.linalg.norm(q[:, None, :] - ref[None, :, :], axis=2)
        al = dtw_python.dtw(cost, step_pattern="asymmetric", open_end=True)
        assert dist == pytest.approx(al.distance, rel=1e-12)
        assert path[-1] == al.jmin
        np.testing.assert_array_equal(path, al.index2)
        assert np.all(np.diff(al.index1) == 1)


def test_dtw_python_backend_symmetric2(fitted):
    suii, demos = fitted
    t, h, _ = demos[5]
    s2 = SUII(axis=1, step_pattern="symmetric2").fit(demos)
    a = s2.estimate(t[:35], h[:35])
    b = suii.estimate(t[:35], h[:35])
    assert abs(a.index_last - b.index_last) <= 2


def test_partial_first_index_matches_full_grid():
    t = np.linspace(0, 1, 31)
    h = np.column_stack([np.sin(t), t ** 1.5 * 2.0])
    whole = resample_uniform_axis(t, h, axis=1, start=0.0, step=0.07)
    tail = resample_uniform_axis(t, h, axis=1, start=0.0, step=0.07, first_index=10)
    np.testing.assert_array_equal(tail.axis_values, whole.axis_values[10:])
    np.testing.assert_array_equal(tail.human, whole.human[10:])
    none = resample_uniform_axis(t, h, axis=1, start=0.0, step=0.07, first_index=len(whole.t))
    assert none.t.shape == (0,) and none.human.shape == (0, 2)


def test_tracker_equals_stateless_estimate(fitted):
    suii, _ = fitted
    t, h, _ = _demo(2.7, -0.4, 90)
    tracker = SUIITracker(suii)
    for cut in range(1, len(t) + 1):
        a = tracker.update(t[:cut], h[:cut])
        b = suii.estimate(t[:cut], h[:cut])
        assert a.index_last == b.index_last
        np.testing.assert_array_equal(a.indices, b.indices)
        np.testing.assert_array_equal(a.observation.human, b.observation.human)
        np.testing.assert_array_equal(a.observation.t, b.observation.t)
        assert a.distance == b.distance
    # A different observation (a new motion) starts over instead of extending the cache.
    t2, h2, _ = _demo(1.9, 0.4, 70)
    a = tracker.update(t2[:40], h2[:40])
    b = suii.estimate(t2[:40], h2[:40])
    assert a.index_last == b.index_last and a.observation.t.shape == b.observation.t.shape
