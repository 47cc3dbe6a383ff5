"""Index-to-time mapping (pickassist.phase.timing) on constant-rate cases."""

from __future__ import annotations

import numpy as np
import pytest

from pickassist.phase.suii import SUII
from pickassist.phase.timing import index_at_time, index_times, time_at_index, time_scale


def _linear_demo(T: float, n: int = 61):
    """Constant speed along the axis: index k is reached at k/(n_points-1) * T."""
    t = np.linspace(0.0, T, n)
    y = -0.36 + 0.72 * t / T
    h = np.column_stack([np.full(n, 0.2), y, 0.8 + 0.1 * np.sin(np.pi * t / T)])
    return t, h, h.copy()


@pytest.fixture(scope="module")
def suii():
    return SUII(axis=1, n_points=100).fit([_linear_demo(2.0), _linear_demo(2.0, 75)])


def test_reference_t_constant_rate(suii):
    np.testing.assert_allclose(suii.reference_t, np.linspace(0, 2.0, 100), atol=1e-9)


@pytest.mark.parametrize("T", [1.0, 2.0, 3.0])
def test_constant_rate_observation_maps_to_its_own_times(suii, T):
    """A person going at a constant rate T/2 of the demos': every index at k/99 * T + t0."""
    t, h, _ = _linear_demo(T, 181)
    t = t + 5.0  # any time origin
    cut = 90
    est = suii.estimate(t[:cut], h[:cut])
    assert time_scale(est, suii.reference_t) == pytest.approx(T / 2.0, rel=1e-6)
    times = index_times(est, suii.reference_t, t_obs_last=t[cut - 1])
    np.testing.assert_allclose(times, 5.0 + np.linspace(0, T, 100), atol=1e-6)
    assert np.all(np.diff(times) > 0)


def test_future_never_before_last_observation(suii):
    t, h, _ = _linear_demo(2.0, 181)
    est = suii.estimate(t[:50], h[:50])
    # Pretend the last sample came much later than the last grid crossing (the hand
    # stopped): no future index may be scheduled before it.
    late = t[49] + 1.0
    times = index_times(est, suii.reference_t, t_obs_last=late)
    assert times[est.index_last + 1] == pytest.approx(late)
    assert np.all(times[est.index_last + 1:] >= late)
    assert np.all(np.diff(times) >= 0)


def test_no_progress_uses_demo_rate(suii):
    t = np.array([0.0, 0.1])
    h = np.array([[0.2, -0.36, 0.8], [0.2, -0.3599, 0.8]])
    est = suii.estimate(t, h)
    assert est.index_last == 0
    assert time_scale(est, suii.reference_t) == 1.0
    times = index_times(est, suii.reference_t, t_obs_last=0.1)
    assert times[1] >= 0.1
    np.testing.assert_allclose(np.diff(times[1:]), np.diff(suii.reference_t[1:]), atol=1e-12)


def test_time_index_inverse():
    times = np.linspace(1.0, 3.0, 11)
    assert time_at_index(times, 2.5) == pytest.approx(1.5)
    assert index_at_time(times, 1.5) == pytest.approx(2.5)
    for k in (0.0, 3.3, 10.0):
        assert index_at_time(times, time_at_index(times, k)) == pytest.approx(k)


def test_reference_shape_checked(suii):
    t, h, _ = _linear_demo(2.0)
    est = suii.estimate(t[:20], h[:20])
    with pytest.raises(ValueError, match="shape"):
        index_times(est, np.zeros(50), t_obs_last=t[19])


def _min_jerk_demo(T: float, rate_hz: float = 30.0):
    """A reach along the axis with the minimum-jerk profile: slow first and last parts."""
    t = np.arange(int(round(T * rate_hz)) + 1) / rate_hz
    tau = t / T
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    h = np.column_stack([np.full_like(t, 0.2), -0.36 + 0.72 * s, 0.8 + 0.1 * np.sin(np.pi * s)])
    return t, h, h.copy()


@pytest.mark.parametrize("cut_tau", [0.2, 0.3, 0.45])
def test_observation_from_a_detected_start_keeps_the_persons_pace(cut_tau):
    """The cell sees a motion start only once the hand has moved (the predictor's 2 cm):
    its observation's first point is reached late in the reach's slow first part.  The
    person goes at the demos' pace, so the motion's end is predicted at its true end."""
    T = 2.0
    suii = SUII(axis=1, n_points=100).fit([_min_jerk_demo(T), _min_jerk_demo(T, 40.0)])
    t, h, _ = _min_jerk_demo(T)
    first = int(np.argmax(np.linalg.norm(h - h[0], axis=1) >= 0.005))  # start seen at 5 mm
    last = int(cut_tau * T * 30)
    est = suii.estimate(t[first:last + 1], h[first:last + 1])
    assert time_scale(est, suii.reference_t) == pytest.approx(1.0, abs=0.1)
    times = index_times(est, suii.reference_t, t_obs_last=t[last])
    assert times[-1] == pytest.approx(T, abs=0.15)
