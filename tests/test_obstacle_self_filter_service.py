"""services/obstacle with the robot self-filter on a real router: robot/state in beside the
scene frames, the state nearest each frame's stamp used (and named in ``inputs``); before any
state the box is measured as it is."""

import copy
import threading

import numpy as np
import pybullet as pb
import pytest

from pickassist.bus.runtime import Service
from pickassist.bus.session import open_session
from pickassist.bus.testing import wait_until
from pickassist.perception.lift import render_scene_frame
from pickassist.robot import down_quat
from pickassist.world_core.scene import SCREW_BOX_SIZE, WorldScene
from pickassist.world_core.sim import default_cameras
from services.obstacle.service import ObstacleService

pytestmark = pytest.mark.router
NS = "t_selffilter"
MS = 1_000_000


@pytest.fixture(scope="module")
def handover_frame():
    """A scene frame with the arm over the box holding the screw box, its joints and the true box."""
    s = WorldScene((0.14, 0.185), renderer="tiny")
    try:
        r = s.arm.ik(np.array([0.16, 0.0, s.obstacle.top_z + 0.09]), down_quat(0.0))
        width = SCREW_BOX_SIZE[1] - 0.004
        s.set_robot(r.q, width)
        p, _ = s.arm.link_pose("tcp")
        pb.resetBasePositionAndOrientation(s.objects["screw_box"], p.tolist(), [0, 0, 0, 1], physicsClientId=s.cid)
        s.attach_to("screw_box", "gripper")
        s.set_robot(r.q, width)
        msg = render_scene_frame(s, default_cameras()["scene"])
        box = s.obstacle
    finally:
        s.close()
    return msg, r.q, width, box


def _state(stamp_ns, seq, q, width, held):
    return {"stamp_ns": int(stamp_ns), "seq": int(seq),
            "joints": {"positions": [float(v) for v in q]},
            "ee_pose": {"position": [0.0, 0.0, 1.0], "orientation": [0.0, 0.0, 0.0, 1.0]},
            "gripper": {"width": float(width), "closed": held is not None}, "held_object": held,
            "subtask": "HO", "mode": "following"}


def test_service_filters_with_the_state_nearest_the_frame(zenoh_router, handover_frame):
    frame, q, width, box = handover_frame
    cfg = zenoh_router.client_config()
    obstacle = ObstacleService(cfg, namespace=NS, period_s=0.0)
    tester = Service("tester", cfg, namespace=NS)
    lock, got = threading.Lock(), []

    def on_obstacle(msg, key):
        with lock:
            got.append(msg)

    def received():
        with lock:
            return list(got)

    tester.subscribe("obstacle", on_obstacle, latest=False)
    pub_scene = tester.publisher("camera_frame", name="scene", block=True)
    pub_state = tester.publisher("robot_state", block=True)
    for s in (obstacle.service, tester):
        s.start()
    try:
        session = open_session(cfg, wait_s=5)
        try:
            alive = f"{NS}/pickassist/alive/obstacle"
            assert wait_until(lambda: alive in {str(r.ok.key_expr) for r in
                                                session.liveliness().get(alive, timeout=2)}, 15)
        finally:
            session.close()
        # 1. no robot state yet: measured as it is, the arm merged into the box
        t0 = 10_000 * MS
        pub_scene.publish(dict(copy.deepcopy(frame), stamp_ns=t0, seq=1))
        assert wait_until(lambda: len(received()) >= 1, 30)
        first = received()[0]
        assert first["inputs"] == [{"key": f"{NS}/camera/scene/rgbd", "seq": 1}]
        assert max(abs(a - b) for a, b in zip(first["size"], box.size)) > 0.03, first["size"]

        # 2. states around the next frame: the arm turned away 20 ms before and 30 ms after,
        # the true joints 3 ms before: that one is used
        t1 = t0 + 2_000 * MS
        away = np.asarray(q) + np.array([1.2, 0, 0, 0, 0, 0])
        for seq, (dt, qq) in enumerate(((-20, away), (-3, q), (30, away)), start=40):
            pub_state.publish(_state(t1 + dt * MS, seq, qq, width, "screw_box"))
        assert wait_until(lambda: len(obstacle.robots) == 3, 10)
        pub_scene.publish(dict(copy.deepcopy(frame), stamp_ns=t1, seq=2))
        assert wait_until(lambda: len(received()) >= 2, 30)
        m = received()[-1]
        assert m["inputs"] == [{"key": f"{NS}/camera/scene/rgbd", "seq": 2}, {"key": f"{NS}/robot/state", "seq": 41}]
        np.testing.assert_allclose(m["size"], box.size, atol=0.01)
        assert np.linalg.norm(np.asarray(m["center"]) - box.center) <= 0.01
    finally:
        for s in (tester, obstacle.service):
            s.stop()
