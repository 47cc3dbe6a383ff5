"""The motion into a newer plan checked a share at a time (executor_core.blend_check)."""

import numpy as np
import pytest

from pickassist.executor_core.blend_check import BlendCheck
from pickassist.executor_core.follower import JointFollower, JointTrajectory
from pickassist.executor_core.safety import SafetyConfig, SafetyScene
from pickassist.geometry import obstacle_box
from pickassist.robot import HOME_Q, UR5eArm, down_quat

T0 = 1_000_000_000_000
STEP = 10_000_000


@pytest.fixture(scope="module")
def scene():
    arm = UR5eArm()
    yield SafetyScene(arm, obstacle_box(0.14, 0.185))
    arm.close()


def _line(q0, q1, t0, seconds, n=30):
    ts = t0 + np.round(np.linspace(0.0, seconds, n) * 1e9).astype(np.int64)
    return JointTrajectory(ts, q0 + np.linspace(0.0, 1.0, n)[:, None] * (np.asarray(q1) - q0))


def _moving_follower(scene):
    """A follower 0.3 s into a 2 s move of the shoulder pan."""
    f = JointFollower(HOME_Q, scene.arm.limits.velocity, scene.arm.limits.acceleration)
    f.step(T0)
    f.follow(_line(HOME_Q, HOME_Q + [0.6, 0, 0, 0, 0, 0], T0, 2.0), T0, from_rest=True)
    t = T0
    for _ in range(30):
        t += STEP
        f.step(t)
    return f, t


def _check(scene, f, newer, adopt):
    return BlendCheck(f, newer, adopt, scene, SafetyConfig(), 0.015, STEP, 20_000_000, 3_000_000_000)


def test_the_work_is_shared_over_the_steps_and_gives_the_verdict_of_doing_it_at_once(scene):
    f, t = _moving_follower(scene)
    newer = _line(f.q, HOME_Q + [0.9, -0.2, 0.2, 0, 0, 0], t, 1.5)
    adopt = t + 5 * STEP
    sliced, whole = _check(scene, f, newer, adopt), _check(scene, f, newer, adopt)
    scene.memory.clear()  # (each measures the same; the memory would spare the second)
    done = []
    for k in range(5):  # the control steps before adoption; the last one finishes the work
        assert not sliced.finished
        sliced.advance(t + k * STEP)
        done.append(sliced._units_done)
    assert sliced.finished
    total = done[-1]
    assert all(b > a for a, b in zip(done, done[1:])) and done[0] < total / 3, done
    scene.memory.clear()
    assert whole.advance(adopt) and whole._units_done == total
    assert (whole.verdict is None) == (sliced.verdict is None)
    assert np.array_equal(whole.predicted_q, sliced.predicted_q)
    assert f.last_t_ns == t  # the follower itself was not stepped


def test_the_prediction_is_the_follower_stepped_at_the_control_step(scene):
    f, t = _moving_follower(scene)
    newer = _line(f.q, HOME_Q + [0.9, 0, 0, 0, 0, 0], t, 1.5)
    check = _check(scene, f, newer, t + 6 * STEP)
    check.advance(check.adopt_ns)
    for k in range(1, 7):
        f.step(t + k * STEP)
    assert check.holds(f, 1e-9) is None
    assert np.array_equal(f.q, check.predicted_q)


def test_a_check_does_not_hold_once_the_follower_was_commanded_or_has_drifted(scene):
    f, t = _moving_follower(scene)
    newer = _line(f.q, HOME_Q + [0.9, 0, 0, 0, 0, 0], t, 1.5)
    check = _check(scene, f, newer, t + 3 * STEP)
    assert check.holds(f, 1.0) == "its check was not finished"
    check.advance(check.adopt_ns)
    for k in range(1, 4):
        f.step(t + k * STEP)
    assert check.holds(f, 2e-3) is None
    f.q = f.q + 0.01
    assert "mrad from where its check put it" in check.holds(f, 2e-3)
    f.stop()
    assert check.holds(f, 1.0) == "another plan was taken or the arm stopped meanwhile"


def test_a_blend_through_the_box_is_refused(scene):
    """From beside the box into a plan on its far side, 4 cm below its top."""
    box = scene.obstacle
    arm = scene.arm
    near = arm.ik([box.center[0], box.center[1] - 0.25, box.top_z], down_quat(), seed=HOME_Q)
    far = arm.ik([box.center[0], box.center[1] + 0.25, box.top_z - 0.04], down_quat(), seed=near.q)
    assert near.ok and far.ok
    f = JointFollower(near.q, arm.limits.velocity, arm.limits.acceleration)
    f.step(T0)
    f.follow(_line(near.q, near.q, T0, 2.0, n=2), T0, from_rest=True)
    f.step(T0 + STEP)
    check = _check(scene, f, _line(far.q, far.q, T0 + STEP, 1.5, n=2), T0 + 6 * STEP)
    check.advance(check.adopt_ns)
    assert check.verdict is not None and check.verdict.reason == "clearance", check.verdict
    assert check.verdict.details["against"] == "obstacle"
