"""The simulated world: scene, cameras (projection within 2 px), playback, attachments."""

import json
from pathlib import Path

import numpy as np
import pybullet as pb
import pytest

from pickassist.bus.codec import check
from pickassist.bus.images import decode_jpeg, decode_png16
from pickassist.errors import UserError
from pickassist.geometry import CELL, OBSTACLE_GRID
from pickassist.robot import down_quat
from pickassist.world_core.camera import KINECT_320x240
from pickassist.world_core.scenario import load_scenario, scenario_from_dict
from pickassist.world_core import scene as scene_module
from pickassist.world_core.scene import GLOVE_BOXES, has_gpu_render_node, select_renderer
from pickassist.world_core.sim import WorldSim

ROOT = Path(__file__).resolve().parents[1]
T0 = 1_000_000_000_000


@pytest.fixture(scope="module")
def world():
    sc = load_scenario(ROOT / "scenarios" / "ohth_screwdriver.json")
    w = WorldSim(sc, T0)
    yield w
    w.close()


def _hand_corners(w):
    """World corners of the glove's three boxes (palm, fingers, thumb)."""
    s = w.scene
    (_, palm_half, _, _), *links = GLOVE_BOXES
    boxes = [(s.hand_position, s.hand_orientation, palm_half)]
    for link, (_, half, _, _) in enumerate(links):
        st = pb.getLinkState(s.hand_body, link, computeForwardKinematics=True, physicsClientId=s.cid)
        boxes.append((np.array(st[4]), np.array(st[5]), half))
    pts = []
    for p, o, h in boxes:
        r = np.array(pb.getMatrixFromQuaternion(o)).reshape(3, 3)
        for sx in (-1, 1):
            for sy in (-1, 1):
                for sz in (-1, 1):
                    pts.append(p + r @ (np.array([sx, sy, sz]) * h))
    return np.array(pts)


def test_scene_matches_scenario(world):
    s = world.scene
    w, h = OBSTACLE_GRID[4]
    np.testing.assert_allclose(s.obstacle.size, [CELL.obstacle_length, w, h])
    truth = world.truth()
    check("sim_truth", dict(truth, seq=0))
    assert set(truth["objects"]) >= {"screwdriver", "screw_box", "cloth"}
    sd = truth["objects"]["screwdriver"]["position"]
    np.testing.assert_allclose(sd[:2], CELL.screwdriver_xy, atol=1e-6)


@pytest.mark.parametrize("camera", ["hand", "scene"])
def test_hand_drawn_where_truth_says(world, camera):
    cam = world.cameras[camera]
    assert cam.intrinsics == KINECT_320x240
    for hand in ([0.40, -0.15, CELL.table_top_z + 0.12], [0.30, 0.10, CELL.table_top_z + 0.25]):
        world.scene.set_hand(hand)
        frame = world.render(camera, segmentation=True)
        mask = frame["segmentation"] == world.scene.hand_body
        assert mask.sum() > 30
        # the pixel the truth position projects to shows the hand
        uv, z = cam.project(np.array(world.truth()["hand"]))
        u, v = np.round(uv[0]).astype(int)
        assert mask[v, u]
        # the silhouette's extent matches the projected corners within 2 px on every side
        uvc, _ = cam.project(_hand_corners(world))
        vs, us = np.nonzero(mask)
        got = np.array([us.min(), vs.min(), us.max(), vs.max()], float)
        want = np.array([uvc[:, 0].min(), uvc[:, 1].min(), uvc[:, 0].max(), uvc[:, 1].max()])
        assert np.all(np.abs(got - want) <= 2.0), (camera, got, want)
        # depth at that pixel: the glove's surface, nearer than its centre by < its size
        d = frame["depth"][v, u]
        assert 0.0 < z[0] - d < 0.06


def test_depth_deprojects_onto_the_table(world):
    cam = world.cameras["scene"]
    frame = world.render("scene", segmentation=True)
    table = frame["segmentation"] == world.scene.bodies["table"]
    vs, us = np.nonzero(table)
    idx = np.linspace(0, len(vs) - 1, 25).astype(int)
    pts = cam.deproject(np.column_stack([us[idx], vs[idx]]), frame["depth"][vs[idx], us[idx]])
    # the software z-buffer is 24-bit-ish: a few mm at 1.5 m
    assert np.max(np.abs(pts[:, 2] - CELL.table_top_z)) < 0.01


def test_camera_message_schema_and_roundtrip(world):
    frame = world.render("hand")
    msg = world.camera_message("hand", frame, T0)
    check("camera_frame", dict(msg, seq=0))
    rgb = decode_jpeg(msg["color"]["data"])
    depth = decode_png16(msg["depth"]["data"])
    assert rgb.shape == (240, 320, 3) and depth.shape == (240, 320)
    ok = frame["depth"] > 0
    assert np.max(np.abs(depth[ok] * 1e-3 - frame["depth"][ok])) <= 0.0006


def test_a_frame_names_the_robot_state_it_shows_not_the_newest_received(world):
    """The obstacle's self filter removes the arm as it was rendered (the state applied at
    the last step), even when a newer state has come in since."""
    world.step(T0)
    assert "inputs" not in world.camera_message("scene", world.render("scene"), T0)  # no state yet
    q = [0.0, -1.9, 1.9, -1.571, -1.571, 0.0]
    world.on_robot_state(dict(_state(q, 0.085, None), seq=41))
    world.step(T0 + 10_000_000)
    world.on_robot_state(dict(_state(q, 0.05, None), seq=42))  # arrives after the step
    msg = world.camera_message("scene", world.render("scene"), T0 + 10_000_000)
    check("camera_frame", dict(msg, seq=1))
    assert msg["inputs"] == [{"key": "robot/state", "seq": 41}]


def test_playback_at_recorded_timing(world):
    sc = world.scenario
    traj = sc.hand
    start = world.motion_start_ns
    assert start == T0 + int(sc.start_delay_s * 1e9)
    world.step(T0)
    np.testing.assert_allclose(world.scene.hand_position, traj.positions[0])
    assert world.truth()["phase"] == 0.0
    k = len(traj.t) // 2
    world.step(start + int(round((traj.t[k] - traj.t[0]) * 1e9)))
    np.testing.assert_allclose(world.scene.hand_position, traj.positions[k], atol=1e-9)
    world.step(world.motion_end_ns + 1)
    np.testing.assert_allclose(world.scene.hand_position, traj.positions[-1])
    assert world.truth()["phase"] == 1.0


def _state(q, width, held):
    return {"joints": {"positions": [float(v) for v in q]}, "gripper": {"width": width}, "held_object": held}


def test_grasp_then_handover_then_release(world):
    s = world.scene
    arm = s.arm
    grasp = np.array(world.truth()["objects"]["screwdriver"]["position"])
    r = arm.ik(grasp, down_quat())
    assert r.ok
    world.on_robot_state(_state(r.q, 0.05, None))
    world.step(T0)
    world.on_robot_state(_state(r.q, 0.028, "screwdriver"))
    world.step(T0 + 10)
    assert s.attach["screwdriver"].parent == "gripper"
    assert world.truth()["held_by_robot"] == "screwdriver"  # sim/truth says so (the report's object_outcome)
    check("sim_truth", dict(world.truth(), seq=0))
    # carried: lifting the TCP 20 cm lifts the screwdriver with it
    r2 = arm.ik(grasp + [0.1, 0.0, 0.2], down_quat(), seed=r.q)
    world.on_robot_state(_state(r2.q, 0.028, "screwdriver"))
    world.step(T0 + 20)
    p = np.array(world.truth()["objects"]["screwdriver"]["position"])
    np.testing.assert_allclose(p, grasp + [0.1, 0.0, 0.2], atol=2e-3)
    # released with the hand at hand: it goes to the hand, and moves with it
    world.scenario  # hand playback is overridden by placing the hand explicitly
    hand_at = p + [0.02, 0.0, 0.03]
    world.hand_at = lambda now: hand_at  # the person holds their hand there
    world.on_robot_state(_state(r2.q, 0.08, None))
    world.step(T0 + 30)
    assert s.attach["screwdriver"].parent == "hand" and world.truth()["held_by_robot"] is None
    hand_at = hand_at + [0.1, 0.0, 0.0]
    world.hand_at = lambda now: hand_at
    world.step(T0 + 40)
    np.testing.assert_allclose(world.truth()["objects"]["screwdriver"]["position"], p + [0.1, 0, 0], atol=1e-6)
    del world.hand_at


def test_release_away_from_hand_rests_on_table():
    sc = scenario_from_dict({"task": "OHTH_screw", "obstacle": {"env": 1}})
    w = WorldSim(sc, T0, renderer="tiny")
    try:
        arm = w.scene.arm
        box = np.array(w.truth()["objects"]["screw_box"]["position"])
        grasp = box + [0, 0, 0.015]
        r = arm.ik(grasp, down_quat())
        w.on_robot_state(_state(r.q, 0.056, "screw_box"))
        w.step(T0)
        r2 = arm.ik(grasp + [0.15, 0.1, 0.1], down_quat(), seed=r.q)
        w.on_robot_state(_state(r2.q, 0.056, "screw_box"))
        w.step(T0 + 10)
        w.on_robot_state(_state(r2.q, 0.08, None))
        w.step(T0 + 20)
        p = np.array(w.truth()["objects"]["screw_box"]["position"])
        np.testing.assert_allclose(p, box + [0.15, 0.1, 0.0], atol=2e-3)  # back on the table
        assert [e[1] for e in w.events] == ["grasped", "released"]
        # tiny renderer draws the hand where truth says too
        w.scene.set_hand([0.40, -0.15, CELL.table_top_z + 0.12])
        f = w.render("hand", segmentation=True)
        uv, _ = w.cameras["hand"].project(w.scene.hand_position)
        u, v = np.round(uv[0]).astype(int)
        assert f["segmentation"][v, u] == w.scene.hand_body
    finally:
        w.close()


def test_covering_cloth_follows_handles():
    sc = load_scenario(ROOT / "scenarios" / "ocwc_env5.json")
    w = WorldSim(sc, T0, renderer="tiny")
    try:
        assert w.scene.attach["cloth_person"].parent == "hand"
        w.step(w.motion_end_ns)
        s = w.scene
        hand = s.hand_position
        np.testing.assert_allclose(hand, sc.hand.positions[-1])
        # the person's edge moved with the hand to the end of the sweep; the rows lie behind
        # it and rest on the box top where they are over the box
        ys = [r[1] for r in s.cloth_layout]
        assert ys == sorted(ys, reverse=True)
        over = [r for r in s.cloth_layout if abs(r[1] - s.obstacle.center[1]) < s.obstacle.size[1] / 2]
        assert over and all(r[2] >= s.obstacle.top_z for r in over)
    finally:
        w.close()


def test_scenario_files_load_and_errors_name_the_field(tmp_path):
    files = sorted((ROOT / "scenarios").glob("*.json"))
    assert len(files) >= 4
    tasks = {load_scenario(f).task for f in files}
    assert tasks == {"OHTH_screwdriver", "OHTH_screw", "OHTR_screwdriver", "OCWC"}
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"task": "OCWC", "obstacle": {"env": 12}}))
    with pytest.raises(UserError, match=r"bad.json.*obstacle.env"):
        load_scenario(bad)
    bad.write_text('{"task": "OCWC",\n "obstacle": }')
    with pytest.raises(UserError, match=r"bad.json: line 2"):
        load_scenario(bad)
    bad.write_text(json.dumps({"task": "cook"}))
    with pytest.raises(UserError, match="task 'cook'"):
        load_scenario(bad)


def test_a_binary_scenario_or_a_missing_demo_folder_names_the_scenario_and_field(tmp_path, capsys):
    """A binary file ended in a UnicodeDecodeError traceback; a missing ``demo.source``
    folder was named alone, without the scenario file or the field."""
    from pickassist.cli import main as cli
    from services.world.service import main

    bad = tmp_path / "bin.json"
    bad.write_bytes(b"\x83\x17\xa8\xf8b+")
    assert cli(["up", "--services", "world", "--scenario", str(bad)]) == 2
    assert main(["--scenario", str(bad)]) == 2
    err = capsys.readouterr().err
    assert f"pickassist up: error: {bad}: not a scenario: not UTF-8 text" in err
    assert f"world: error: {bad}: not a scenario: not UTF-8 text" in err and "Traceback" not in err
    bad.write_text(json.dumps({"task": "OCWC", "demo": {"source": "no_demos"}}))
    with pytest.raises(UserError, match=rf"^{bad}: demo.source: {tmp_path / 'no_demos'}: no such folder"):
        load_scenario(bad)
    for source in (5, None):
        bad.write_text(json.dumps({"task": "OCWC", "demo": {"source": source}}))
        with pytest.raises(UserError, match=rf"^{bad}: demo.source must be \"synth\" or the path"):
            load_scenario(bad)
    bad.write_text(json.dumps({"task": ["OCWC"]}))
    with pytest.raises(UserError, match=rf"^{bad}: task \['OCWC'\] is not one of"):
        load_scenario(bad)


def test_world_cli_reports_a_bad_scenario(tmp_path, capsys):
    from services.world.service import main

    bad = tmp_path / "s.json"
    bad.write_text(json.dumps({"task": "OCWC", "obstacle": {"width": -1, "height": 0.1}}))
    assert main(["--scenario", str(bad)]) == 2
    assert "s.json" in capsys.readouterr().err


def test_top_down_grasp_closes_across_the_tools():
    sc = scenario_from_dict({"task": "OHTH_screw", "obstacle": {"env": 1}})
    w = WorldSim(sc, T0, renderer="tiny")
    try:
        arm = w.scene.arm
        for name, width in (("screwdriver", 0.032), ("screw_box", 0.06)):
            p = np.array(w.truth()["objects"][name]["position"])
            r = arm.ik(p, down_quat())
            assert r.ok
            arm.set_gripper(width + 0.004)
            pl, _ = arm.link_pose("gripper_left_inner_finger_pad")
            pr, _ = arm.link_pose("gripper_right_inner_finger_pad")
            # the pads face each other across the object, on either side of its centre
            assert abs(pl[0] - pr[0]) < 0.005 and abs(pl[1] - pr[1]) > width
            assert (pl[1] - p[1]) * (pr[1] - p[1]) < 0
        # the screwdriver's axis (handle -> shaft) lies along world x
        pos, orn = w.scene.object_pose("screwdriver")
        axis = np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)[:, 2]
        np.testing.assert_allclose(np.abs(axis), [1, 0, 0], atol=1e-6)
    finally:
        w.close()


def test_a_gpu_render_node_is_found_only_where_there_is_one(tmp_path):
    assert not has_gpu_render_node(tmp_path / "no-dri")
    (tmp_path / "card0").touch()
    assert not has_gpu_render_node(tmp_path)  # a display node, not a render node
    (tmp_path / "renderD128").touch()
    assert has_gpu_render_node(tmp_path)


def test_auto_renders_with_tinyrenderer_where_there_is_no_gpu(monkeypatch):
    cid = pb.connect(pb.DIRECT)
    try:
        monkeypatch.setattr(scene_module, "has_gpu_render_node", lambda: False)
        assert select_renderer(cid, "auto") == pb.ER_TINY_RENDERER
        assert select_renderer(cid, "tiny") == pb.ER_TINY_RENDERER
        monkeypatch.setattr(scene_module, "has_gpu_render_node", lambda: True)
        assert select_renderer(cid, "auto") == pb.ER_BULLET_HARDWARE_OPENGL  # pybullet ships the EGL plugin
        with pytest.raises(ValueError, match="auto, egl or tiny"):
            select_renderer(cid, "opengl")
    finally:
        pb.disconnect(cid)



def test_a_fetchs_person_holds_the_screwdriver_out_handle_first():
    """OHTR: the screwdriver starts in the hand, the fist round its shaft under the palm and
    the handle out beyond the palm's edge on the little finger's side (world +y, the thumb
    being on -y): the whole handle clear of the palm, moving with the hand."""
    from pickassist.world_core.scene import HAND_PALM_SIZE, SCREWDRIVER_HANDLE

    sc = scenario_from_dict({"task": "OHTR_screwdriver", "demo": {"source": "synth", "seed": 0, "index": 0},
                             "start_delay_s": 0.0})
    w = WorldSim(sc, 0, renderer="tiny")
    try:
        for t in (0, int(sc.hand.duration * 1e9)):
            w.step(t)
            truth = w.truth(t)
            hand = np.asarray(truth["hand"])
            tool = truth["objects"]["screwdriver"]
            axis = np.array(pb.getMatrixFromQuaternion(tool["orientation"])).reshape(3, 3)[:, 2]
            np.testing.assert_allclose(axis, [0.0, -1.0, 0.0], atol=1e-6)  # handle -> shaft: towards the palm
            rel = np.asarray(tool["position"]) - hand
            np.testing.assert_allclose(rel, [0.0, 0.11, -0.02], atol=1e-6)  # (pybullet keeps poses in float32)
            near_end = rel[1] - SCREWDRIVER_HANDLE[1] / 2
            assert near_end - HAND_PALM_SIZE[1] / 2 == pytest.approx(0.0175, abs=1e-6)
            thumb = next(at for name, _, at, _ in GLOVE_BOXES if name == "thumb")
            assert thumb[1] > 0  # in the hand's frame; turned by HAND_YAW it lies on world -y
    finally:
        w.close()
