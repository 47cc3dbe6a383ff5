"""Inverse kinematics accuracy over the cell's workspace (issue 4: reach within 5 mm)."""

import numpy as np

from pickassist.geometry import CELL
from pickassist.robot import HOME_Q, down_quat


def _grid():
    """The task workspace: over the table from the tool places to the hand-over point."""
    top = CELL.table_top_z
    xs = np.linspace(-0.20, 0.30, 4)
    ys = np.linspace(-0.45, 0.45, 5)
    zs = top + np.array([0.04, 0.15, 0.26, 0.36])
    pts = np.array([(x, y, z) for x in xs for y in ys for z in zs])
    # keep what a UR5e can reach pointing down: wrist within ~0.80 m of the base axis
    r = np.hypot(pts[:, 0] - CELL.robot_base[0], pts[:, 1] - CELL.robot_base[1])
    return pts[r < 0.78]


def test_ik_accuracy_over_workspace_grid(arm):
    errs, rot = [], []
    assert len(_grid()) >= 60
    for p in _grid():
        r = arm.ik(p, down_quat(), seed=HOME_Q)
        assert r.ok, (p, r)
        p_fk, o_fk = arm.fk(r.q)
        # the reported error is the true FK error
        assert abs(np.linalg.norm(p_fk - p) - r.position_error) < 1e-9
        errs.append(r.position_error)
        rot.append(r.orientation_error)
        assert np.all(r.q >= arm.limits.lower) and np.all(r.q <= arm.limits.upper)
    assert max(errs) < 1e-3  # well inside the 5 mm reach criterion
    assert np.degrees(max(rot)) < 0.5


def test_ik_position_only_and_seeded_continuity(arm):
    r0 = arm.ik([0.1, 0.0, CELL.table_top_z + 0.2], down_quat(), seed=HOME_Q)
    r1 = arm.ik([0.1, 0.01, CELL.table_top_z + 0.2], down_quat(), seed=r0.q)
    assert r1.ok and np.max(np.abs(r1.q - r0.q)) < 0.1  # stays on its branch
    r2 = arm.ik([0.0, 0.2, CELL.table_top_z + 0.3], None, seed=HOME_Q)
    assert r2.ok and r2.position_error < 1e-3


def test_ik_reports_out_of_reach(arm):
    # 1.3 m from the shoulder: beyond the UR5e's 0.85 m reach
    r = arm.ik([0.85, 0.0, CELL.table_top_z + 0.2], down_quat(), seed=HOME_Q)
    assert not r.ok and r.position_error > 0.2


def test_a_pose_is_solved_in_closed_form_back_to_its_posture(arm):
    """The analytic solution nearest the seed is the posture the pose came from."""
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = HOME_Q + rng.uniform(-0.6, 0.6, 6)
        p, o = arm.fk(q)
        r = arm.ik(p, o, seed=q + rng.uniform(-0.05, 0.05, 6))
        assert r.ok and r.position_error < 1e-6 and r.orientation_error < 1e-5
        assert np.max(np.abs(r.q - q)) < 1e-5, (q, r.q)


def test_the_nearest_of_the_closed_form_solutions_follows_the_seed(arm):
    """Elbow up and elbow down reach the same pose: each seed keeps its own."""
    up = np.array([0.2, -1.6, 1.5, -1.5, -1.571, 0.0])
    p, o = arm.fk(up)
    down = arm._ik_analytic(p, o, up + np.array([0, 1.2, -2.8, 1.6, 0, 0]))
    assert down is not None and down[2] < 0 < up[2]
    np.testing.assert_allclose(arm.fk(down)[0], p, atol=1e-6)
    assert np.max(np.abs(arm.ik(p, o, seed=up).q - up)) < 1e-5
    assert np.max(np.abs(arm.ik(p, o, seed=down).q - down)) < 1e-5


def test_a_solution_is_reused_only_for_the_very_same_pose(arm):
    """The IK cache once keyed poses to 0.1 mm: a pose 0.05 mm off got the other pose's
    joints, and the plan check's finite differences turned that into ~1 rad/s^2."""
    p = np.array(CELL.handover_xyz, float)
    o = down_quat()
    a = arm.ik(p, o, seed=HOME_Q)
    assert arm.ik(p.copy(), o.copy(), seed=a.q) is a  # the same pose, on its branch: cached
    near = p + np.array([4e-5, 0.0, 0.0])  # the same 0.1 mm cell
    b = arm.ik(near, o, seed=a.q)
    assert b is not a and b.ok
    pb, _ = arm.fk(b.q)
    assert np.linalg.norm(pb - near) < 1e-6  # its own pose, not the cached neighbour's


def test_closed_form_tcp_positions_match_pybullet_and_leave_the_arm_where_it_was(arm):
    rng = np.random.default_rng(3)
    qs = HOME_Q + rng.normal(0.0, 0.6, (40, 6))
    arm.set_joints(HOME_Q)
    got = arm.tcp_positions(qs)
    assert np.array_equal(arm.q, HOME_Q)
    want = np.array([arm.fk(q)[0] for q in qs])
    assert got.shape == (40, 3) and np.max(np.abs(got - want)) < 1e-6
    assert arm.tcp_positions(HOME_Q).shape == (1, 3)


def _chain_poses():
    """A seeded path over the workspace (as the plan check and the moves' joint paths ask):
    up and across the table, the gripper turning about its axis."""
    top = CELL.table_top_z
    s = np.linspace(0.0, 1.0, 120)
    ps = np.stack([-0.15 + 0.45 * s, -0.35 + 0.6 * s, top + 0.05 + 0.3 * np.sin(np.pi * s)], axis=1)
    os_ = np.array([down_quat(0.5 * np.sin(3 * v)) for v in s])
    return ps, os_


def test_a_chain_of_poses_is_solved_as_pose_by_pose(arm):
    """ik_chain gives exactly the solutions of ik() called in turn, each seeded by the one
    before; the errors it reports are the forward kinematics' own."""
    ps, os_ = _chain_poses()
    arm._ik_cache.clear()
    qs, failed = arm.ik_chain(ps, os_, HOME_Q)
    assert failed is None and qs.shape == (len(ps), 6)
    arm._ik_cache.clear()
    seed, one_by_one = HOME_Q, []
    for p, o in zip(ps, os_):
        r = arm.ik(p, o, seed=seed)
        assert r.ok
        one_by_one.append(r.q)
        seed = r.q
    assert np.array_equal(qs, np.array(one_by_one))
    assert np.allclose(arm.q, qs[-1])
    # the cache it filled holds the closed form's true errors
    arm._ik_cache.clear()
    arm.ik_chain(ps, os_, HOME_Q)
    for p, o, q in zip(ps[::20], os_[::20], qs[::20]):
        hit = arm._ik_cache[(p.tobytes(), o.tobytes(), 5e-3, np.radians(2.0), True)]
        p_fk, o_fk = arm.fk(q)
        assert abs(np.linalg.norm(p_fk - p) - hit.position_error) < 1e-6
        assert hit.orientation_error < 1e-5 and hit.ok


def test_a_chain_stops_at_its_first_pose_out_of_reach(arm):
    """The index and result of the first pose not solved, the solutions before it."""
    ps, os_ = _chain_poses()
    ps = ps.copy()
    ps[70:75] = [2.0, 0.0, CELL.table_top_z + 0.2]  # 2 m out
    qs, failed = arm.ik_chain(ps, os_, HOME_Q)
    assert failed is not None and failed[0] == 70 and not failed[1].ok
    assert failed[1].position_error > 0.5
    assert len(qs) == 70
    ref, _ = arm.ik_chain(ps[:70], os_[:70], HOME_Q)
    assert np.array_equal(qs, ref)
    # without the numerical solver the pose with no closed-form solution fails at once
    qs_fast, failed_fast = arm.ik_chain(ps, os_, HOME_Q, numeric=False)
    assert failed_fast[0] == 70 and failed_fast[1].position_error == np.inf
    assert np.array_equal(qs_fast, qs)
