"""pickassist/executor_core/timing.py: time-optimal straight TCP moves (TOPP-RA)."""

import numpy as np
import pytest

from pickassist.executor_core.safety import SafetyConfig, dynamics_check
from pickassist.executor_core.timing import joint_segment, straight_leg
from pickassist.robot import HOME_Q, down_quat

V, A = 3.14, 5.0  # the cell's joint limits (rad/s, rad/s^2)


def _start(arm):
    arm.set_joints(HOME_Q)
    return arm.fk(HOME_Q)


def _joints(arm, q0, pos, orn):
    qs = [q0]
    for p, o in zip(pos[1:], orn[1:]):
        r = arm.ik(p, o, seed=qs[-1])
        assert r.ok
        qs.append(r.q)
    return np.array(qs)


def test_a_leg_is_on_the_line_rests_at_both_ends_and_keeps_the_limits(arm):
    p0, o0 = _start(arm)
    p1 = p0 + np.array([0.15, -0.20, -0.10])
    f = 0.85
    t, pos, orn = straight_leg(arm, HOME_Q, p0, p1, o0, down_quat(), 1_000, f * V, f * A, 0.75)
    assert t[0] == 1_000 and np.all(np.diff(t) > 0)
    np.testing.assert_allclose(pos[0], p0) and np.testing.assert_allclose(pos[-1], p1)
    # every waypoint on the segment p0-p1
    u = (pos - p0) @ (p1 - p0) / np.dot(p1 - p0, p1 - p0)
    np.testing.assert_allclose(pos, p0 + u[:, None] * (p1 - p0), atol=1e-9)
    assert np.all(np.diff(u) >= 0)
    np.testing.assert_allclose(orn[-1], down_quat(), atol=1e-9)
    dt = np.diff(t) * 1e-9
    tcp_v = np.linalg.norm(np.diff(pos, axis=0), axis=1) / dt
    assert tcp_v[0] < 0.1 and tcp_v[-1] < 0.1  # from rest, to rest
    assert tcp_v.max() <= 0.75 * 1.02
    # the re-solved joints (what the plan check sees) within the full limits, and the
    # accelerations near the timing's own bound: it is time-optimal, not just slow
    qs = _joints(arm, HOME_Q, pos, orn)
    lim = arm.limits
    assert dynamics_check(t, qs, lim, SafetyConfig(acceleration_margin=A / lim.acceleration.min())) is None
    v = np.diff(qs, axis=0) / dt[:, None]
    a = 2.0 * np.diff(v, axis=0) / (dt[1:] + dt[:-1])[:, None]
    assert np.abs(a).max() > 0.7 * f * A or tcp_v.max() > 0.7 * 0.75


def test_a_leg_is_faster_than_the_minimum_jerk_timing_it_replaced(arm):
    """The old timing: T = max(0.5, D / 0.4, 1.875 dq / (0.7 V), sqrt(5.77 dq / (0.7 A)))."""
    p0, o0 = _start(arm)
    for delta in ([0.0, 0.0, -0.10], [0.2, -0.2, -0.1], [-0.3, 0.1, 0.0]):
        p1 = p0 + np.array(delta)
        t, pos, orn = straight_leg(arm, HOME_Q, p0, p1, o0, o0, 0, 0.85 * V, 0.85 * A, 0.75)
        q1 = arm.ik(p1, o0, seed=HOME_Q).q
        dq = float(np.max(np.abs(q1 - HOME_Q)))
        d = float(np.linalg.norm(p1 - p0))
        old = max(0.5, d / 0.4, 1.875 * dq / (0.7 * V), np.sqrt(5.77 * dq / (0.7 * A)))
        assert t[-1] * 1e-9 < 0.9 * old, (delta, t[-1] * 1e-9, old)


def test_the_tcp_speed_limit_binds_on_a_long_easy_move(arm):
    p0, o0 = _start(arm)
    p1 = p0 + np.array([0.0, -0.45, 0.0])
    slow = straight_leg(arm, HOME_Q, p0, p1, o0, o0, 0, V, A, 0.25)
    fast = straight_leg(arm, HOME_Q, p0, p1, o0, o0, 0, V, A, 0.75)
    t, pos, _ = slow
    tcp_v = np.linalg.norm(np.diff(pos, axis=0), axis=1) / (np.diff(t) * 1e-9)
    assert 0.23 < tcp_v.max() <= 0.25 * 1.02
    assert slow[0][-1] > 1.5 * fast[0][-1]


def test_no_leg_through_an_unreachable_point(arm):
    p0, o0 = _start(arm)
    assert straight_leg(arm, HOME_Q, p0, p0 + np.array([0.0, 0.0, 2.0]), o0, o0, 0, V, A, 0.75) is None


def test_a_leg_to_where_the_tcp_is_holds_one_step(arm):
    p0, o0 = _start(arm)
    t, pos, orn = straight_leg(arm, HOME_Q, p0, p0, o0, o0, 5, V, A, 0.75)
    assert list(t) == [5, 5 + 20_000_000]
    np.testing.assert_allclose(pos, [p0, p0])


def test_the_executor_core_loads_the_timing_library_when_it_is_imported():
    """Not on its first move: importing toppra takes 1.2-1.5 s, and a cell run whose first
    move imported it there published no robot/state for 1.7 s."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", "import sys, pickassist.executor_core.core; "
                          "print('toppra' in sys.modules)"], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"


@pytest.mark.parametrize("dq,trapezoid", [([0.6, -0.3, 0.2, 0.1, 0.0, 0.05], False),
                                          ([3.0, 1.0, 0.0, 0.0, 0.0, -0.5], True)])
def test_a_joint_segment_is_the_time_optimal_trapezoid_on_its_line(dq, trapezoid):
    q0 = np.array(HOME_Q, float)
    q1 = q0 + np.array(dq)
    v, a = 2.5, 4.0
    t, q = joint_segment(q0, q1, 7, v, a)
    span = float(np.max(np.abs(q1 - q0)))
    expected = span / v + v / a if trapezoid else 2.0 * np.sqrt(span / a)  # the closed forms
    assert t[0] == 7 and abs((t[-1] - 7) * 1e-9 - expected) < 1e-6
    np.testing.assert_allclose(q[0], q0) and np.testing.assert_allclose(q[-1], q1)
    s = (q - q0) @ (q1 - q0) / np.dot(q1 - q0, q1 - q0)  # on the line, forwards
    np.testing.assert_allclose(q, q0 + s[:, None] * (q1 - q0), atol=1e-12)
    assert np.all(np.diff(s) >= 0)
    dt = np.diff(t) * 1e-9
    vel = np.diff(q, axis=0) / dt[:, None]
    acc = np.diff(vel, axis=0) / dt[1:, None]
    assert np.abs(vel).max() <= v * (1 + 1e-6) and np.abs(acc).max() <= a * 1.01  # (ns rounding)
    assert (np.abs(vel).max() > 0.99 * v) == trapezoid  # the top speed is reached or not
    assert np.abs(vel[0]).max() < 0.1 and np.abs(vel[-1]).max() < 0.1  # rest to rest


def test_a_joint_segment_that_goes_nowhere_holds_one_step():
    t, q = joint_segment(HOME_Q, HOME_Q, 0, 2.5, 4.0)
    assert list(t) == [0, 20_000_000] and np.allclose(q, [HOME_Q, HOME_Q])


def test_a_paths_tail_is_solved_backwards_from_its_end(arm):
    """path_tail_joints: the last tail_m of a rounded route every step_m, from the end's IK
    solution backwards, each posture putting the TCP on the path; the whole of a path
    shorter than the tail; None for a path of no length."""
    from pickassist.executor_core.tcp_path import TcpPath
    from pickassist.executor_core.timing import path_joints, path_tail_joints

    p0, _ = arm.fk(HOME_Q)
    pts = [p0, p0 + [0.25, 0.0, -0.05], p0 + [0.30, -0.20, -0.15]]
    path = TcpPath(pts, [down_quat()] * 3, 0.05)
    end = arm.ik(path.position(1.0), path.orientation(1.0), seed=HOME_Q)
    assert end.ok
    tcp, qs = path_tail_joints(arm, path, end.q, 0.10)
    assert np.array_equal(qs[0], end.q) and len(qs) == 11  # the end, then every 1 cm back
    np.testing.assert_allclose(arm.tcp_positions(qs), tcp, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(np.diff(tcp, axis=0), axis=1), 0.01, atol=2e-3)
    # the same postures the whole path's forward solution reaches there (one branch)
    ss, full = path_joints(arm, HOME_Q, path)
    assert np.max(np.abs(full[-1] - end.q)) < 1e-6
    short = TcpPath([p0, p0 + [0.04, 0.0, 0.0]], [down_quat()] * 2, 0.05)
    end_s = arm.ik(short.position(1.0), short.orientation(1.0), seed=HOME_Q)
    tcp_s, qs_s = path_tail_joints(arm, short, end_s.q, 0.10)
    np.testing.assert_allclose(tcp_s[-1], p0, atol=1e-6)  # back to the start
    np.testing.assert_allclose(qs_s[-1], HOME_Q, atol=1e-3)
    still = TcpPath([p0, p0], [down_quat()] * 2, 0.05)
    assert path_tail_joints(arm, still, HOME_Q, 0.10) is None
