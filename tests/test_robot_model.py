"""The merged UR5e + Robotiq 2F-85 model: loaded from airo-models, gripper on the flange."""

import numpy as np
import pybullet as pb

from pickassist.geometry import CELL, Box
from pickassist.robot import HOME_Q, box_body, down_quat, quat_angle, robot_model
from pickassist.robot.model import ARM_JOINT_NAMES, gripper_urdf_path


def test_urdf_comes_from_airo_models():
    import airo_models

    m = robot_model()
    text = open(m.urdf_path).read()
    root = airo_models.get_urdf_path("ur5e").rsplit("/arms/", 1)[0]
    # every mesh is airo-models' own file
    assert text.count(root) > 10
    assert 'name="tool0-gripper"' in text and 'name="tcp"' in text



def test_loading_the_models_prints_no_missing_inertia_warnings(capfd):
    # pybullet writes them to the process's stdout: nine lines in each service's log
    import airo_models

    capfd.readouterr()
    for path in (gripper_urdf_path(), robot_model().urdf_path, airo_models.get_urdf_path("robotiq_2f_85")):
        cid = pb.connect(pb.DIRECT)
        try:
            body = pb.loadURDF(path, useFixedBase=True, physicsClientId=cid)
            names = {pb.getJointInfo(body, j, physicsClientId=cid)[12].decode()
                     for j in range(pb.getNumJoints(body, physicsClientId=cid))}
        finally:
            pb.disconnect(cid)
        out = capfd.readouterr().out
        if path == airo_models.get_urdf_path("robotiq_2f_85"):
            assert "No inertial data" in out  # the check sees pybullet's warning
        else:
            assert "No inertial data" not in out, path
            assert all(any(n.endswith(pad) for n in names) for pad in ("left_inner_finger_pad",
                                                                       "right_inner_finger_pad"))


def test_joint_limits_from_urdf():
    lim = robot_model().limits
    assert lim.names == ARM_JOINT_NAMES
    np.testing.assert_allclose(lim.velocity, np.pi)  # UR: 3.14 rad/s
    np.testing.assert_allclose(lim.acceleration, 2.5)
    np.testing.assert_allclose(lim.upper[2], np.pi)  # elbow +-pi, the rest +-2 pi
    np.testing.assert_allclose(lim.upper[[0, 1, 3, 4, 5]], 2 * np.pi)


def test_gripper_mounted_on_flange_tcp_between_pads(arm):
    p_tool0, o_tool0 = arm.link_pose("tool0")
    p_g, o_g = arm.link_pose("gripper_base_link")
    np.testing.assert_allclose(p_g, p_tool0, atol=1e-6)
    assert quat_angle(o_g, o_tool0) < 1e-5
    m = arm.model
    # the 2F-85 opens 85 mm (pad faces); the TCP is ~14 cm out from the flange
    assert 0.080 < m.max_opening < 0.090
    assert 0.12 < m.tcp_offset[2] < 0.16
    arm.set_gripper(m.max_opening / 2)
    pl, _ = arm.link_pose("gripper_left_inner_finger_pad")
    pr, _ = arm.link_pose("gripper_right_inner_finger_pad")
    tcp, _ = arm.link_pose("tcp")
    np.testing.assert_allclose(tcp, (pl + pr) / 2, atol=1e-3)
    # opening width round trip and pad gap
    assert m.width_table[1].min() < 0.002  # closes (nearly) fully
    for w in (0.01, 0.02, 0.05, 0.08):
        arm.set_gripper(w)
        pl, _ = arm.link_pose("gripper_left_inner_finger_pad")
        pr, _ = arm.link_pose("gripper_right_inner_finger_pad")
        assert abs(np.linalg.norm(pl - pr) - 0.00635 - w) < 1e-3
    arm.set_gripper(m.max_opening)


def test_home_posture_points_down_towards_person(arm):
    p, o = arm.fk(HOME_Q)
    assert quat_angle(o, down_quat()) < 1e-3
    assert p[0] > CELL.robot_base[0] + 0.2  # in front of the base, towards +x
    assert p[2] > CELL.table_top_z + 0.2


def test_clearance_to_boxes(arm):
    arm.set_joints(HOME_Q)
    arm.set_gripper(arm.model.max_opening / 2)  # pad centres at the TCP
    tcp, _ = arm.fk()
    # a box whose top is 5 cm below the fingertips (pads are 37.5 mm long)
    top = tcp[2] - 0.0375 / 2 - 0.05
    b = box_body(arm.cid, Box(np.array([tcp[0], tcp[1], top - 0.05]), np.array([0.1, 0.1, 0.1])))
    try:
        d, link = arm.clearance({"b": b}, max_distance=0.2)["b"]
        assert 0.045 < d < 0.055
        assert link.startswith("gripper_")
        far = arm.clearance({"b": b}, max_distance=0.02)["b"]
        assert far == (0.02, None)
    finally:
        arm.set_gripper(arm.model.max_opening)
        pb.removeBody(b, physicsClientId=arm.cid)


def test_joint_reach_bounds_how_far_a_joint_change_moves_the_arm_towards_anything(arm):
    """clearance(q + dq) >= clearance(q) - sum_j r_j |dq_j| for the bound r of
    ``joint_reach``, over random postures, joint changes and gripper openings, against a
    box beside the arm; and the bound is that of the arm's size, not a loose one."""
    r = arm.joint_reach()
    assert r.shape == (6,) and np.all(np.diff(r) <= 0) and 1.0 < r[0] < 1.5 and 0.1 < r[5] < 0.3
    rng = np.random.default_rng(7)
    b = box_body(arm.cid, Box(np.array([0.1, 0.0, CELL.table_top_z + 0.15]), np.array([0.2, 0.3, 0.3])))
    q_was = arm.q
    try:
        tight = []
        for _ in range(300):
            q = HOME_Q + rng.uniform(-1.0, 1.0, 6)
            dq = rng.uniform(-0.05, 0.05, 6) * (rng.random(6) < 0.5)
            arm.set_gripper(rng.uniform(0.0, arm.model.max_opening))
            arm.set_joints(q)
            d0 = arm.clearance({"b": b}, max_distance=2.0)["b"][0]
            arm.set_joints(q + dq)
            d1 = arm.clearance({"b": b}, max_distance=2.0)["b"][0]
            moved = float(r @ np.abs(dq))
            assert d1 >= d0 - moved - 1e-6, (q, dq, d0, d1, moved)
            tight.append((d0 - d1) / moved if moved > 0 else 0.0)
        assert max(tight) > 0.3  # some changes come within a third of the bound
    finally:
        arm.set_gripper(arm.model.max_opening)
        arm.set_joints(q_was)
        pb.removeBody(b, physicsClientId=arm.cid)
