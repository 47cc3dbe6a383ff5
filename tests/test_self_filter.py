"""Robot self-filter: link capsules against the collision meshes, the robot's rendered points
removed (and little else), the held object's box, robot states picked by stamp."""

import numpy as np
import pytest

from pickassist.geometry import CELL
from pickassist.perception.frames import decode_frame
from pickassist.perception.self_filter import (
    RobotPose,
    RobotSelfFilter,
    RobotStateHistory,
    _capsule_distance,
    _link_surface_samples,
    held_box,
    link_capsules,
)
from pickassist.robot import down_quat
from pickassist.world_core.scene import SCREW_BOX_SIZE, WorldScene
from pickassist.world_core.sim import default_cameras

CAM = default_cameras()["scene"]
MARGIN = 0.025


def _state(stamp_ns, seq=0, q=(0, -1.9, 1.9, -1.571, -1.571, 0), width=0.085, held=None):
    return {"stamp_ns": int(stamp_ns), "seq": int(seq), "joints": {"positions": list(q)},
            "gripper": {"width": width}, "held_object": held}


@pytest.fixture(scope="module")
def filt():
    f = RobotSelfFilter(margin=MARGIN)
    yield f
    f.close()


def test_capsules_cover_every_links_surface(filt):
    """Fresh surface samples (another seed) of each link's collision geometry lie inside its capsules."""
    caps, over = link_capsules(filt.arm.model.urdf_path)
    samples = _link_surface_samples(filt.arm.model.urdf_path, 20000.0, seed=7)
    assert set(samples) == {c.link for c in caps}
    for link, pts in samples.items():
        d = np.min([_capsule_distance(pts, c.a, c.b, c.radius, c.rounded) for c in caps if c.link == link],
                   axis=0)
        # covered up to the gaps between the fit's samples (1-2 mm)
        assert np.quantile(d, 0.999) <= 0.002, (link, d.max())
    # the fingers and pads (what comes nearest the box) fit within about a centimetre; the
    # round housings with flat ends of the arm links and the gripper's base within ~3 cm
    fingers = [v for k, v in over.items() if k.startswith("gripper_") and ("finger" in k or "knuckle" in k)]
    assert len(fingers) == 10 and max(fingers) <= 0.012, over
    assert max(over.values()) <= 0.035, over


@pytest.fixture(scope="module")
def scene_over_box():
    """The arm over the box holding the screw box; the rendered cloud with body ids per point."""
    s = WorldScene((0.14, 0.185), renderer="tiny")
    try:
        top = s.obstacle.top_z
        r = s.arm.ik(np.array([0.16, 0.0, top + 0.09]), down_quat(0.0))
        assert r.ok
        width = SCREW_BOX_SIZE[1] - 0.004
        s.set_robot(r.q, width)
        tcp, _ = s.arm.link_pose("tcp")
        import pybullet as pb

        # grasped at mid-height (the grasp detector's first TCP height), across its 6 cm side
        pb.resetBasePositionAndOrientation(s.objects["screw_box"], tcp.tolist(), [0, 0, 0, 1],
                                           physicsClientId=s.cid)
        s.attach_to("screw_box", "gripper")
        s.set_robot(r.q, width)
        out = CAM.render(s.cid, segmentation=True, renderer=s.renderer)
        ids = {"robot": s.arm.body, "held": s.objects["screw_box"], "box": s.bodies["obstacle"]}
    finally:
        s.close()
    depth = out["depth"]
    from pickassist.bus.images import depth_to_mm, encode_jpeg, encode_png16

    k = CAM.intrinsics
    msg = {"schema_version": 1, "stamp_ns": 0, "seq": 0, "camera": "scene",
           "color": {"encoding": "jpeg", "width": k.width, "height": k.height, "data": encode_jpeg(out["rgb"])},
           "depth": {"encoding": "png16", "width": k.width, "height": k.height,
                     "data": encode_png16(depth_to_mm(depth))},
           "depth_unit_m": 0.001, "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
           "pose": {"position": [float(v) for v in CAM.position],
                    "orientation": [float(v) for v in CAM.pose_quaternion]}}
    frame = decode_frame(msg)
    pts, idx = frame.points()
    body = out["segmentation"].reshape(-1)[idx]
    return {"q": r.q, "width": width, "pts": pts, "body": body, "ids": ids}


def test_mask_removes_the_robot_and_what_it_holds(filt, scene_over_box):
    sc = scene_over_box
    pts, body, ids = sc["pts"], sc["body"], sc["ids"]
    robot, held, box = body == ids["robot"], body == ids["held"], body == ids["box"]
    m = filt.mask(pts, sc["q"], sc["width"], "screw_box")
    assert robot.sum() > 2000 and held.sum() > 100  # the arm and the screw box are in view
    assert m[robot].mean() >= 0.999, m[robot].mean()
    assert m[held].all()
    # of the box only its top just under the held object and the fingers goes (< 15 %)
    assert m[box].mean() < 0.15, m[box].mean()
    # nothing removed that is not the robot's lies further from what the camera sees of it
    # than the margin + the capsules' overshoot (3.5 cm), but the table around the robot's
    # base (the base's collision spheres dip into the table top)
    from scipy.spatial import cKDTree

    other = ~(robot | held)
    base = np.linalg.norm(sc["pts"][:, :2] - np.asarray(CELL.robot_base_xy), axis=1) < 0.12
    d, _ = cKDTree(pts[robot | held]).query(pts[other & m & ~base], k=1)
    assert d.max() < MARGIN + 0.035 + 0.005, d.max()
    # without the held object its points stay (but the fingers' neighbourhood goes)
    m2 = filt.mask(pts, sc["q"], sc["width"], None)
    assert m2[robot].mean() >= 0.999 and m2[held].mean() < 0.8


def test_mask_follows_the_joints(filt, scene_over_box):
    """At other joints the same cloud's robot points are not removed: the filter uses the state."""
    sc = scene_over_box
    q = np.array(sc["q"]) + np.array([1.2, 0.0, 0.0, 0.0, 0.0, 0.0])  # arm turned away
    m = filt.mask(sc["pts"], q, sc["width"], None)
    assert m[sc["body"] == sc["ids"]["robot"]].mean() < 0.5


def test_held_box_in_the_tcp_frame():
    hb = held_box("screw_box", 0.056)
    # 6 cm across the fingers (the side nearer the opening), 12 cm along the jaws, 6 cm tall:
    # from 3 cm above the TCP (grasped at mid-height) to 5.6 cm below (grasped 4 mm under the top)
    np.testing.assert_allclose(hb.half[:2], [0.03, 0.06])
    np.testing.assert_allclose([hb.center[2] - hb.half[2], hb.center[2] + hb.half[2]], [-0.03, 0.056])
    rod = held_box("screwdriver", 0.03)
    assert rod.half[1] >= 0.2  # held anywhere along its 20 cm
    with pytest.raises(KeyError):
        held_box("teapot", 0.05)


def test_history_picks_the_nearest_stamp():
    ms = 1_000_000
    h = RobotStateHistory(horizon_ns=1000 * ms, max_gap_ns=100 * ms)
    assert h.nearest(0) is None  # no state: no filtering
    for k, t in enumerate((0, 10, 30, 20)):  # one arrives late
        h.add(_state(t * ms, seq=k, q=[t, 0, 0, 0, 0, 0]))
    assert [h.nearest(t * ms).stamp_ns // ms for t in (-5, 4, 6, 14, 16, 26, 31, 120)] == \
        [0, 0, 10, 10, 20, 30, 30, 30]
    assert h.nearest(15 * ms).stamp_ns == 10 * ms  # a tie: the earlier one
    assert h.nearest(20 * ms).joints[0] == 20.0 and h.nearest(20 * ms).seq == 3
    assert h.nearest(131 * ms) is None and h.nearest(-101 * ms) is None  # too far from any state
    h.add(_state(1020 * ms, seq=9))
    # older than the horizon (1 s behind the newest, 1020 ms): 0 and 10 ms dropped
    assert len(h) == 3 and h.nearest(0).stamp_ns == 20 * ms


def test_a_frame_gets_the_state_it_names_else_the_nearest():
    ms = 1_000_000
    h = RobotStateHistory(horizon_ns=1000 * ms, max_gap_ns=100 * ms)
    for k, t in enumerate((0, 10, 130)):
        h.add(_state(t * ms, seq=k, q=[t, 0, 0, 0, 0, 0]))
    # a simulated frame stamped at 128 ms that shows the state of 10 ms (the newest the
    # world had), not the one nearest its stamp
    frame = {"stamp_ns": 128 * ms, "inputs": [{"key": "ns/robot/state", "seq": 1}]}
    assert h.for_frame(frame).stamp_ns == 10 * ms
    assert h.for_frame({"stamp_ns": 128 * ms}).stamp_ns == 130 * ms  # a real camera: nearest
    assert h.for_frame({"stamp_ns": 128 * ms, "inputs": []}).stamp_ns == 130 * ms
    with pytest.raises(KeyError, match="robot/state seq 7"):
        h.for_frame({"stamp_ns": 128 * ms, "inputs": [{"key": "robot/state", "seq": 7}]})


def test_robot_pose_from_message():
    p = RobotPose.from_message(_state(5, seq=3, width=0.05, held="screw_box"), "ns/robot/state")
    assert (p.stamp_ns, p.seq, p.gripper_width, p.held_object, p.key) == (5, 3, 0.05, "screw_box", "ns/robot/state")
    assert p.joints.shape == (6,)
