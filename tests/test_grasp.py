"""Task-constrained grasps on frames the world renders: the gripper model, antipodal
candidates, the task constraint (never the handle for a handover, clear of the hand for a
fetch), the message, and seeded physics lift trials."""

import numpy as np
import pybullet as pb
import pytest

from pickassist.bus.codec import check
from pickassist.geometry import CELL
from pickassist.perception.frames import decode_frame
from pickassist.perception.grasp import GraspConfig, GraspDetector
from pickassist.perception.lift import lift_trial, lift_trials, render_scene_frame, scene_boxes
from pickassist.world_core.scenario import scenario_from_dict
from pickassist.world_core.scene import SCREWDRIVER_HANDLE, WorldScene
from pickassist.world_core.sim import WorldSim, default_cameras

CAM = default_cameras()["scene"]


@pytest.fixture(scope="module")
def detector():
    return GraspDetector()


@pytest.fixture(scope="module")
def scene():
    s = WorldScene(renderer="tiny")
    yield s
    s.close()


@pytest.fixture(scope="module")
def frame(scene):
    return decode_frame(render_scene_frame(scene, CAM, stamp_ns=7, seq=2))


def _axis(orn):
    """World direction of a body's local z axis (the screwdriver's handle -> shaft axis)."""
    return np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)[:, 2]


def test_gripper_model_from_the_urdf(detector):
    g = detector.gripper
    assert 0.084 <= g.max_opening <= 0.087
    assert 0.010 <= g.pad_half_width <= 0.012
    assert g.pad_z[0] < 0 < g.pad_z[1]  # the TCP lies between the pads' ends
    # between the pads at a 5 cm opening: free; at the palm: inside; beside the fingers: free
    pts = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -0.11], [0.0, 0.06, 0.0], [0.0, 0.0, 0.03]])
    d = g.distance(pts, 0.05)
    assert d[0] > 0.01 and d[1] == 0.0 and d[2] > 0.02 and d[3] > 0.01
    # the pads themselves at that opening
    assert g.distance(np.array([[0.028, 0.0, -0.01]]), 0.05)[0] == 0.0


def test_handover_never_takes_the_handle(detector, scene, frame):
    p, o = scene.object_pose("screwdriver")
    u = _axis(o)
    handle_end = SCREWDRIVER_HANDLE[1] / 2.0  # along u from the handle's centre (the body's origin)
    free = detector.detect(frame)["screwdriver"]
    cands = detector.detect(frame, task="OHTH_screwdriver")["screwdriver"]
    assert cands, "no grasp left for a handover"
    for c in cands:
        assert c.part == "screw"
        s = float((c.position - p) @ u)
        # the pads (11 mm half width along the axis) stay clear of the handle's end
        assert s - detector.gripper.pad_half_width > handle_end + 0.005, s
        assert abs(float(c.closing @ u)) < np.sin(np.radians(25))  # closing across the shaft
    # without the task the handle is fair game: the constraint is what removed those grasps
    assert any(c.part == "grasp" for c in free)


def test_candidates_fit_the_gripper_and_the_object(detector, scene, frame):
    res = detector.detect(frame)
    assert set(res) == {"screwdriver", "screw_box", "cloth"}
    for name, cands in res.items():
        assert cands, name
        p, _ = scene.object_pose(name)
        scores = [c.score for c in cands]
        assert scores == sorted(scores, reverse=True)
        for c in cands:
            assert 0.0 < c.width <= detector.gripper.max_opening - 0.01
            assert np.linalg.norm((c.position - p)[:2]) < 0.16
            assert c.antipodal >= np.cos(np.arctan(detector.config.mu)) or c.width < detector.config.thin_width
            q = c.orientation
            assert abs(np.linalg.norm(q) - 1.0) < 1e-9
            # top-down: the TCP's z axis points down
            assert _axis(q)[2] < -0.999
    box = res["screw_box"][0]
    assert abs(box.width - 0.06) < 0.01 and abs(box.closing[1]) > 0.95  # across its 6 cm side


def test_fetch_keeps_clear_of_the_hand(detector):
    """A fetch's candidates keep ``hand_clearance`` from the glove; so do those of a tool
    the person holds when no task is decided (``held_gap``: seen held, the message says
    ``clear_of_hand``), while a detector that never takes an object as held grasps it
    next to the glove."""
    sc = scenario_from_dict({"task": "OHTR_screwdriver", "demo": {"source": "synth", "seed": 0, "index": 0},
                             "start_delay_s": 0.0})
    w = WorldSim(sc, 0, renderer="tiny")
    try:
        t = int(sc.hand.duration * 1e9)  # the person holds the screwdriver out
        w.step(t)
        hand = np.asarray(w.truth(t)["hand"])
        f = decode_frame(dict(w.camera_message("scene", w.render("scene"), t), seq=0))
    finally:
        w.close()
    never_held = GraspDetector(GraspConfig(held_gap=0.0))
    free = never_held.detect_objects(f, hand=hand)["screwdriver"]
    fetch = detector.detect_objects(f, task="OHTR_screwdriver", hand=hand)["screwdriver"]
    held = detector.detect_objects(f, hand=hand)["screwdriver"]
    assert free.candidates and fetch.candidates and held.candidates
    assert not free.clear_of_hand and fetch.clear_of_hand and held.clear_of_hand
    near = min(np.linalg.norm(c.position - hand) for c in free.candidates)
    assert near < 0.10  # unconstrained, the robot would grasp next to the glove
    for c in fetch.candidates + held.candidates:
        assert np.linalg.norm(c.position - hand) >= 0.10, c.position
    assert len(fetch.candidates) < len(free.candidates)
    msg = detector.message({"screwdriver": held}, f, [{"key": "camera/scene/rgbd", "seq": 0}])
    check("grasp_set", dict(msg, seq=0, schema_version=1))
    assert msg["task"] is None and msg["objects"][0]["clear_of_hand"] is True


def test_a_tool_on_the_table_is_not_held(detector, frame):
    """No glove near the tools on the table: their grasps are not said to be kept clear of a hand."""
    res = detector.detect_objects(frame)
    assert res and not any(d.clear_of_hand for d in res.values())


def test_message_is_valid_and_deterministic(detector, frame):
    inputs = [{"key": "camera/scene/rgbd", "seq": frame.seq}]
    a = detector.message(detector.detect(frame, task="OHTH_screwdriver"), frame, inputs)
    b = detector.message(detector.detect(frame, task="OHTH_screwdriver"), frame, inputs)
    check("grasp_set", dict(a, seq=0, schema_version=1))
    assert a == b and a["task"] is None  # (not said: the message was made without it)
    c = detector.message(detector.detect(frame, task="OHTR_screwdriver"), frame, inputs, task="OHTR_screwdriver")
    check("grasp_set", dict(c, seq=0, schema_version=1))
    assert c["task"] == "OHTR_screwdriver"
    assert {o["object"] for o in a["objects"]} == {"screwdriver", "screw_box", "cloth"}


def test_each_object_comes_with_the_box_it_was_seen_to_fill(detector, scene, frame):
    """``grasp/pose`` gives each object's extent (what the executor checks it as, held):
    from the completed cloud, within 1 cm of the world's screw box (12 x 6 x 6 cm) and
    screwdriver (20 cm long, 3.2 cm across), both lying along world x."""
    msg = detector.message(detector.detect_objects(frame), frame, [{"key": "camera/scene/rgbd", "seq": frame.seq}])
    check("grasp_set", dict(msg, seq=0, schema_version=1))
    ext = {o["object"]: o["extent"] for o in msg["objects"]}
    assert set(ext) == {"screwdriver", "screw_box", "cloth"}
    for name, true_size in (("screw_box", (0.12, 0.06, 0.06)), ("screwdriver", (0.20, 0.032, 0.032))):
        e = ext[name]
        p, o = scene.object_pose(name)
        centre = p if name == "screw_box" else p + _axis(o) * 0.05  # (the handle's centre, then the shaft)
        assert np.linalg.norm(np.asarray(e["center"]) - centre) < 0.01, (name, e, centre)
        # the long side along the object's: world x for both
        c, s_ = np.cos(e["yaw"]), np.sin(e["yaw"])
        long_axis = np.array([c, s_]) if e["size"][0] > e["size"][1] else np.array([-s_, c])
        assert abs(long_axis[0]) > 0.99, (name, e)
        assert np.allclose(sorted(e["size"][:2])[::-1] + [e["size"][2]], true_size, atol=0.01), (name, e)
    # the box stands on the table: its extent reaches down to it (the camera sees no bottom)
    assert ext["screw_box"]["center"][2] - ext["screw_box"]["size"][2] / 2 == pytest.approx(CELL.table_top_z)
    assert ext["screw_box"]["size"][2] == pytest.approx(0.06, abs=0.003)


def test_an_objects_extent_holds_its_points():
    """The least upright box of points: a turned 10 x 4 cm rectangle's corners give it back."""
    from pickassist.perception.grasp import object_extent
    yaw = 0.4
    R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    xy = np.array([[sx * 0.05, sy * 0.02] for sx in (-1, 1) for sy in (-1, 1)]) @ R.T + [0.3, -0.1]
    pts = np.vstack([np.c_[xy, np.full(4, 0.80)], np.c_[xy, np.full(4, 0.83)]])
    e = object_extent(pts)
    assert np.allclose(e.center, [0.3, -0.1, 0.815], atol=1e-6)
    assert np.allclose(sorted(e.size[:2]), [0.04, 0.10], atol=1e-6) and e.size[2] == pytest.approx(0.03)
    c, s_ = np.cos(e.yaw), np.sin(e.yaw)
    local = (pts[:, :2] - e.center[:2]) @ np.array([[c, -s_], [s_, c]])
    assert np.all(np.abs(local) <= e.size[:2] / 2 + 1e-6)


def test_a_bad_grasp_fails_the_lift_trial(scene):
    p, o = scene.object_pose("screw_box")
    from pickassist.perception.grasp import grasp_quaternion
    q = grasp_quaternion(np.array([0.0, -1.0, 0.0]))
    good = lift_trial("screw_box", p, o, p + [0.0, 0.0, 0.005], q, 0.06, scene_boxes(scene))
    beside = lift_trial("screw_box", p, o, p + [0.0, 0.0, 0.05], q, 0.06, scene_boxes(scene))  # above it
    assert good.success and not beside.success


@pytest.mark.slow
@pytest.mark.parametrize("name, task", [("screwdriver", "OHTH_screwdriver"), ("screw_box", "OHTH_screw"),
                                        ("cloth", "OCWC")])
def test_best_grasp_lifts_the_object(detector, scene, name, task):
    recs = lift_trials(name, 10, seed=0, detector=detector, task=task, scene=scene)
    ok = sum(bool(r.result is not None and r.result.success) for r in recs)
    print(f"{name} ({task}): {ok}/10 lifted")
    assert ok >= 9, [(r.trial, r.result) for r in recs]
    if task == "OHTH_screwdriver":
        assert all(r.grasp.part == "screw" for r in recs if r.grasp is not None)


def test_grasp_orientation_convention_matches_the_robot():
    from pickassist.perception.grasp import HOME_CLOSING, grasp_quaternion
    from pickassist.robot import down_quat, quat_angle

    # closing along the home direction is the robot's home TCP orientation
    assert quat_angle(grasp_quaternion(HOME_CLOSING), down_quat(0.0)) < 1e-6
    # and a grasp closing along world x is the home orientation turned by 90 degrees
    assert quat_angle(grasp_quaternion(np.array([1.0, 0.0, 0.0])), down_quat(np.pi / 2)) < 1e-6


def test_clearance_is_the_capped_distance(detector):
    """The survivors' collision check (``clearance``) agrees with the full ``distance`` under its cap."""
    g = detector.gripper
    rng = np.random.default_rng(3)
    for opening in (0.0, 0.03, 0.07, 0.09):
        # points around the fingers and the palm, and far ones
        pts = rng.uniform([-0.09, -0.06, -0.15], [0.09, 0.06, 0.04], (600, 3))
        full = g.distance(pts, opening)
        for cap in (0.005, 0.01, 0.04):
            for sub in (pts, pts[full > 0.0], pts[full > 0.012], pts[:0]):
                want = min(cap, float(g.distance(sub, opening).min())) if len(sub) else cap
                assert g.clearance(sub, opening, cap) == pytest.approx(want, abs=1e-12)
    assert g.reach < 0.10  # the fingers at full opening and the wrist column


def test_masked_quantile_matches_numpy():
    from pickassist.perception.grasp import _masked_quantile

    rng = np.random.default_rng(4)
    vals = rng.normal(size=(40, 30))
    mask = rng.random((40, 30)) < rng.uniform(0.02, 0.9, (40, 1))
    mask[0] = False
    mask[1] = False
    mask[1, 7] = True  # one value
    got = _masked_quantile(vals, mask, 0.75)
    assert np.isnan(got[0]) and got[1] == vals[1, 7]
    for r in range(2, 40):
        if mask[r].any():
            assert got[r] == pytest.approx(np.quantile(vals[r][mask[r]], 0.75), abs=1e-12)


def _moved(scene, name, dxy):
    body = scene.objects[name]
    p, o = scene.object_pose(name)
    pb.resetBasePositionAndOrientation(body, (p + [dxy[0], dxy[1], 0.0]).tolist(), o.tolist(),
                                       physicsClientId=scene.cid)
    return p, o


def test_scene_gate_detects_only_on_change(scene):
    from pickassist.perception.grasp import OBJECTS
    from pickassist.perception.scene_gate import SceneGate

    gate = SceneGate(refresh_s=5.0)
    s = 1_000_000_000
    rng = np.random.default_rng(5)
    f0 = decode_frame(render_scene_frame(scene, CAM, stamp_ns=s, seq=0))
    assert gate(f0, "OHTH_screwdriver") == "first"
    # the same scene, with depth noise (1.5 mm, as the lift trials): nothing to do
    for k in range(1, 4):
        f = decode_frame(render_scene_frame(scene, CAM, stamp_ns=s + k * 400_000_000, seq=k, depth_noise_m=0.0015,
                                            rng=rng))
        assert gate(f, "OHTH_screwdriver") is None
    # 1 cm of the screw box
    p, o = _moved(scene, "screw_box", (0.0, 0.01))
    try:
        f = decode_frame(render_scene_frame(scene, CAM, stamp_ns=s + 2_000_000_000, seq=5))
    finally:
        pb.resetBasePositionAndOrientation(scene.objects["screw_box"], p.tolist(), o.tolist(),
                                           physicsClientId=scene.cid)
    moved = f
    assert gate(f, "OHTH_screwdriver") == "moved:screw_box"
    assert gate(f, "OHTH_screwdriver") is None  # that frame is the reference now
    f = decode_frame(render_scene_frame(scene, CAM, stamp_ns=s + 2_500_000_000, seq=6))
    # the box's move shows in the cloth's region too, so a gate watching the box alone:
    box_gate = SceneGate(objects=tuple(o for o in OBJECTS if o.name == "screw_box"))
    assert box_gate(f0) == "first"
    assert box_gate(moved, held=("screw_box",)) is None  # moved, but in the robot's gripper
    over = np.asarray(p) + [0.02, 0.0, 0.15]
    assert box_gate(moved, tcp=over) is None  # or with the arm coming down over it
    assert box_gate(moved, tcp=over + [0.0, 0.0, 0.2]) == "moved:screw_box"  # high above it: no excuse
    assert box_gate(f0) == "moved:screw_box"
    assert box_gate(moved) == "moved:screw_box"  # released: compared with before the pick
    assert gate(f, "OHTH_screwdriver") == "moved:screw_box"  # and back
    assert gate(f, "OHTR_screwdriver") == "task"
    assert gate(f, "OHTR_screwdriver", hand=[0.3, 0.1, 0.9]) == "hand"  # a fetch minds the hand
    assert gate(f, "OHTR_screwdriver", hand=[0.31, 0.1, 0.9]) is None  # 1 cm
    late = decode_frame(render_scene_frame(scene, CAM, stamp_ns=s + 8_000_000_000, seq=7))
    assert gate(late, "OHTR_screwdriver", hand=[0.31, 0.1, 0.9]) == "refresh"


def test_service_publishes_at_once_then_only_on_change(scene, detector, monkeypatch):
    """The grasp service's frame path (no router: the publisher is replaced by a list)."""
    import pickassist.perception.grasp as grasp_mod
    from services.grasp.service import GraspService

    monkeypatch.setattr(grasp_mod.GraspDetector, "__post_init__", lambda self: setattr(self, "gripper",
                                                                                      detector.gripper))
    svc = GraspService(period_s=0.2, min_interval_s=0.5, refresh_s=5.0)
    sent = []
    monkeypatch.setattr(svc.pub, "publish", lambda msg: sent.append(msg))
    key = "camera/scene/rgbd"
    s = 1_000_000_000
    msg = render_scene_frame(scene, CAM, stamp_ns=s, seq=0)
    svc._on_frame(msg, key)
    assert len(sent) == 1 and sent[0]["stamp_ns"] == s  # the first frame at once
    check("grasp_set", dict(sent[0], seq=0, schema_version=1))
    # 25 frames/s of an unchanged scene for 3 s: looked at 5 times a second, never detected on
    for k in range(1, 75):
        svc._on_frame(dict(msg, stamp_ns=s + k * 40_000_000, seq=k), key)
    assert len(sent) == 1
    # the screw box moves: the next frame looked at is detected on
    p, o = _moved(scene, "screw_box", (0.01, 0.0))
    try:
        moved = render_scene_frame(scene, CAM, stamp_ns=s + 3_200_000_000, seq=75)
    finally:
        pb.resetBasePositionAndOrientation(scene.objects["screw_box"], p.tolist(), o.tolist(),
                                           physicsClientId=scene.cid)
    svc._on_frame(moved, key)
    assert len(sent) == 2 and svc.reasons == {"first": 1, "moved": 1}
    def box(m):
        return [o_ for o_ in m["objects"] if o_["object"] == "screw_box"][0]["candidates"]

    assert sent[1]["stamp_ns"] == moved["stamp_ns"] and box(sent[1]) != box(sent[0])
    # back at once, but within min_interval_s of the last detection: waits for it
    svc._on_frame(dict(msg, stamp_ns=s + 3_500_000_000, seq=76), key)
    assert len(sent) == 2
    svc._on_frame(dict(msg, stamp_ns=s + 3_800_000_000, seq=77), key)
    assert len(sent) == 3
    # a decided task is a new constraint
    svc._on_intent({"seq": 1, "decided": "OHTH_screwdriver"}, "task/intent")
    svc._on_frame(dict(msg, stamp_ns=s + 4_400_000_000, seq=78), key)
    assert len(sent) == 4 and all(c["part"] == "screw" for o_ in sent[3]["objects"] if o_["object"] == "screwdriver"
                                  for c in o_["candidates"])
    assert sent[3]["task"] == "OHTH_screwdriver" and sent[2]["task"] is None  # what constrained them
    # a fetch: only the tool it takes from the hand, as often as fetch_interval_s (0.2 s)
    svc._on_intent({"seq": 2, "decided": "OHTR_screwdriver"}, "task/intent")
    svc._on_frame(dict(msg, stamp_ns=s + 4_500_000_000, seq=79), key)  # (0.1 s after the last)
    assert len(sent) == 4
    svc._on_frame(dict(msg, stamp_ns=s + 4_600_000_000, seq=80), key)
    assert len(sent) == 5 and sent[4]["task"] == "OHTR_screwdriver"
    assert {o_["object"] for o_ in sent[4]["objects"]} <= {"screwdriver"}


def test_gripper_model_cache_round_trip(detector, tmp_path, monkeypatch):
    """The on-disk gripper model is the built one; a broken cache file is rebuilt."""
    from pickassist.perception import gripper_model as gm

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    path = gm._gripper_cache_path(detector.config.approach_height)
    assert path.parent == tmp_path / "pickassist" and not path.exists()
    built = gm.gripper_model.__wrapped__(detector.config.approach_height)
    assert path.exists()
    path_size = path.stat().st_size
    loaded = gm.gripper_model.__wrapped__(detector.config.approach_height)
    ref = detector.gripper
    for g in (built, loaded):
        assert np.array_equal(g.openings, ref.openings) and np.array_equal(g.lowest, ref.lowest)
        assert (g.pad_half_width, g.pad_z, g.max_opening, g.approach) == \
            (ref.pad_half_width, ref.pad_z, ref.max_opening, ref.approach)
        for ha, hb in zip(g.hulls, ref.hulls, strict=True):
            for (pa, la, ua), (pb_, lb, ub) in zip(ha, hb, strict=True):
                assert np.array_equal(pa, pb_) and np.array_equal(la, lb) and np.array_equal(ua, ub)
    path.write_bytes(b"not an npz")
    again = gm.gripper_model.__wrapped__(detector.config.approach_height)
    assert np.array_equal(again.lowest, ref.lowest) and path.stat().st_size == path_size
