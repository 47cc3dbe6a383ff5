"""Obstacle measurement on frames the world renders: the nine sizes of Table 1 and an unseen
one, a turned box, a hand on the box, no box, the publish gate."""

import numpy as np
import pybullet as pb
import pytest
from scipy.spatial.transform import Rotation

from pickassist.bus.codec import check
from pickassist.geometry import CELL, OBSTACLE_GRID
from pickassist.perception.frames import decode_frame
from pickassist.perception.lift import render_scene_frame
from pickassist.perception.obstacle import ObstacleConfig, ObstacleEstimator, ObstacleMeasurement, PublishGate
from pickassist.world_core.scene import WorldScene
from pickassist.world_core.sim import default_cameras

UNSEEN = (0.10, 0.22)
SIZES = list(OBSTACLE_GRID) + [UNSEEN]
CAM = default_cameras()["scene"]


@pytest.fixture(scope="module")
def frames():
    """One scene-camera frame per box size (the world's default scene otherwise)."""
    out = {}
    for size in SIZES:
        s = WorldScene(size, renderer="tiny")
        try:
            out[size] = (decode_frame(render_scene_frame(s, CAM)), s.obstacle)
        finally:
            s.close()
    return out


@pytest.fixture(scope="module")
def estimator():
    return ObstacleEstimator()


def test_sizes_of_table_1_and_an_unseen_one(frames, estimator):
    rows = []
    for size in SIZES:
        frame, box = frames[size]
        m = estimator.measure(frame)
        assert m.detected, size
        dw, dh = m.size[1] - box.size[1], m.size[2] - box.size[2]
        rows.append((size, dw, dh))
        assert abs(dw) <= 0.01 and abs(dh) <= 0.01, (size, m.size)
        assert abs(m.size[0] - box.size[0]) <= 0.015, (size, m.size)
        assert np.linalg.norm(m.center - box.center) <= 0.01, (size, m.center, box.center)
        assert abs(m.yaw) < 0.02 and 0.5 < m.confidence <= 1.0
    for size, dw, dh in rows:
        print(f"w={size[0]:.3f} h={size[1]:.3f}: dw={dw * 1000:+.1f} mm dh={dh * 1000:+.1f} mm")


def test_turned_box_yaw_and_size():
    s = WorldScene((0.14, 0.185), renderer="tiny")
    try:
        body = s.bodies["obstacle"]
        p, _ = pb.getBasePositionAndOrientation(body, physicsClientId=s.cid)
        q = Rotation.from_euler("z", 0.35).as_quat()
        pb.resetBasePositionAndOrientation(body, p, q.tolist(), physicsClientId=s.cid)
        m = ObstacleEstimator().measure(decode_frame(render_scene_frame(s, CAM)))
    finally:
        s.close()
    assert m.detected and abs(m.yaw - 0.35) < 0.03, m.yaw
    assert abs(m.size[1] - 0.14) <= 0.01 and abs(m.size[2] - 0.185) <= 0.01 and abs(m.size[0] - 0.30) <= 0.015


def test_hand_on_the_box_is_not_measured():
    s = WorldScene((0.07, 0.117), renderer="tiny")
    try:
        top = s.obstacle.top_z
        s.set_hand([0.12, 0.0, top + 0.03])  # the glove resting on the box top
        m = ObstacleEstimator().measure(decode_frame(render_scene_frame(s, CAM)))
    finally:
        s.close()
    assert m.detected and abs(m.size[2] - 0.117) <= 0.01 and abs(m.size[1] - 0.07) <= 0.01, m.size


def test_no_box_no_detection():
    s = WorldScene((0.14, 0.185), renderer="tiny")
    try:
        pb.resetBasePositionAndOrientation(s.bodies["obstacle"], [3.0, 3.0, -2.0], [0, 0, 0, 1],
                                           physicsClientId=s.cid)
        m = ObstacleEstimator().measure(decode_frame(render_scene_frame(s, CAM)))
    finally:
        s.close()
    # the tools and the robot are elsewhere: nothing stands where the box would be
    assert not m.detected or np.linalg.norm(m.center[:2] - np.asarray(CELL.obstacle_xy)) > 0.1


def test_seeded_and_deterministic(frames):
    frame, _ = frames[OBSTACLE_GRID[4]]
    a = ObstacleEstimator(ObstacleConfig(seed=3)).measure(frame)
    b = ObstacleEstimator(ObstacleConfig(seed=3)).measure(frame)
    np.testing.assert_array_equal(a.size, b.size)
    np.testing.assert_array_equal(a.center, b.center)


def test_message_is_valid(frames, estimator):
    frame, _ = frames[OBSTACLE_GRID[0]]
    msg = estimator.message(estimator.measure(frame), frame, "camera/scene/rgbd")
    check("obstacle", dict(msg, seq=0, schema_version=1))
    assert msg["inputs"] == [{"key": "camera/scene/rgbd", "seq": frame.seq}]


def test_publish_gate_on_change_and_every_second():
    gate = PublishGate()
    m = ObstacleMeasurement(True, np.array([0.1, 0.0, 0.83]), np.array([0.3, 0.14, 0.185]), 0.0, 0.9)
    same = ObstacleMeasurement(True, m.center + 0.001, m.size + 0.001, 0.0, 0.9)
    moved = ObstacleMeasurement(True, m.center, m.size + np.array([0.0, 0.02, 0.0]), 0.0, 0.9)
    gone = ObstacleMeasurement(False, np.zeros(3), np.zeros(3), 0.0, 0.0)
    ms = 1_000_000
    assert gate.should_publish(m, 0)
    assert not gate.should_publish(same, 200 * ms)        # unchanged within a second
    assert gate.should_publish(moved, 400 * ms)           # changed: at once
    assert not gate.should_publish(moved, 900 * ms)
    assert gate.should_publish(moved, 1400 * ms)          # a second after the last one
    assert gate.should_publish(gone, 1500 * ms)           # detection lost: at once


def test_box_under_the_cloth_keeps_its_size():
    from pickassist.world_core.scenario import scenario_from_dict
    from pickassist.world_core.sim import WorldSim

    sc = scenario_from_dict({"task": "OCWC", "obstacle": {"env": 9}, "demo": {"source": "synth", "seed": 0},
                             "start_delay_s": 0.0})
    w = WorldSim(sc, 0, renderer="tiny")
    try:
        t = int(0.8 * sc.hand.duration * 1e9)  # the cloth drawn over most of the box
        w.step(t)
        frame = decode_frame(dict(w.camera_message("scene", w.render("scene"), t), seq=0))
        m = ObstacleEstimator().measure(frame)
        # and without leaving the cloth out, it would be measured as part of the box
        m_cloth = ObstacleEstimator(ObstacleConfig(exclude_hsv=())).measure(frame)
    finally:
        w.close()
    assert m.detected and abs(m.size[1] - 0.21) <= 0.01 and abs(m.size[2] - 0.259) <= 0.01, m.size
    assert abs(m_cloth.size[1] - 0.21) > 0.01


# ----------------------------------------------------------------- robot self-filter
def _arm_scene(tcp, held: bool, size=(0.14, 0.185)):
    """The scene with the TCP at ``tcp`` (gripper down), holding the screw box if ``held``;
    returns the frame, the true box and the robot pose the filter gets."""
    from pickassist.perception.self_filter import RobotPose
    from pickassist.robot import down_quat
    from pickassist.world_core.scene import SCREW_BOX_SIZE

    s = WorldScene(size, renderer="tiny")
    try:
        r = s.arm.ik(np.asarray(tcp, float), down_quat(0.0))
        assert r.ok, r
        width = SCREW_BOX_SIZE[1] - 0.004 if held else 0.085
        s.set_robot(r.q, width)
        if held:
            p, _ = s.arm.link_pose("tcp")
            # grasped across its 6 cm side at mid-height, as the grasp detector's first TCP height
            pb.resetBasePositionAndOrientation(s.objects["screw_box"], p.tolist(), [0, 0, 0, 1],
                                               physicsClientId=s.cid)
            s.attach_to("screw_box", "gripper")
            s.set_robot(r.q, width)
        frame = decode_frame(render_scene_frame(s, CAM, stamp_ns=5, seq=7))
        box = s.obstacle
    finally:
        s.close()
    return frame, box, RobotPose(5, 11, r.q, width, "screw_box" if held else None, "robot/state")


@pytest.mark.parametrize("where", ["over", "beside"])
def test_arm_near_the_box_filtered_out(estimator, where):
    """The arm over the box (a hand-over of the screw box) or beside it: merged into the box
    without the self-filter, the true box with it."""
    top = CELL.table_top_z + 0.185
    tcp = {"over": [0.16, 0.0, top + 0.09], "beside": [0.10, 0.13, top - 0.03]}[where]
    frame, box, robot = _arm_scene(tcp, held=True)
    raw = estimator.measure(frame)
    m = estimator.measure(frame, robot)
    err_raw = max(np.max(np.abs(raw.size - box.size)), np.linalg.norm(raw.center - box.center))
    print(f"{where}: without {np.round(raw.size, 3)} conf {raw.confidence:.2f}; "
          f"with {np.round(m.size, 4)} conf {m.confidence:.2f}, {m.robot_points} robot points")
    assert not raw.detected or err_raw > 0.03, (raw.size, raw.center)  # the problem
    assert m.detected and m.robot is robot and m.robot_points > 500
    np.testing.assert_allclose(m.size, box.size, atol=0.01)
    assert np.linalg.norm(m.center - box.center) <= 0.01, (m.center, box.center)
    assert abs(m.yaw) < 0.03 and m.confidence > 0.5


def test_arm_far_away_measurement_unchanged(estimator):
    """The arm over the screw box's place, far from the box: the filter changes nothing."""
    frame, box, robot = _arm_scene([-0.12, -0.32, CELL.table_top_z + 0.15], held=False)
    raw = estimator.measure(frame)
    m = estimator.measure(frame, robot)
    assert raw.detected and m.detected and m.robot_points > 500
    np.testing.assert_allclose(m.size, raw.size, atol=0.001)
    np.testing.assert_allclose(m.center, raw.center, atol=0.001)
    assert abs(m.confidence - raw.confidence) < 0.02 and abs(m.yaw - raw.yaw) < 0.005
    np.testing.assert_allclose(m.size, box.size, atol=0.015)


def test_message_names_the_robot_state_it_used(estimator):
    frame, _, robot = _arm_scene([-0.12, -0.32, CELL.table_top_z + 0.15], held=False)
    with_robot = estimator.message(estimator.measure(frame, robot), frame, "camera/scene/rgbd")
    without = estimator.message(estimator.measure(frame), frame, "camera/scene/rgbd")
    check("obstacle", dict(with_robot, seq=0, schema_version=1))
    assert with_robot["inputs"] == [{"key": "camera/scene/rgbd", "seq": 7}, {"key": "robot/state", "seq": 11}]
    assert without["inputs"] == [{"key": "camera/scene/rgbd", "seq": 7}]  # measured without a self-filter
