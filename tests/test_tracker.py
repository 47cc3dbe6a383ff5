"""Hand tracker on frames the world renders: accuracy along a demonstration, re-detection
after an occlusion, partial occlusion (a glove split in two, a glove mostly hidden), the
motion gate, the glove-model offset, the published message."""

import numpy as np
import pybullet as pb
import pytest

from pickassist.bus.codec import check
from pickassist.perception import TRUSTED_HAND_CONFIDENCE
from pickassist.perception.frames import decode_frame
from pickassist.perception.tracker import (DEFAULT_GLOVE_OFFSET, HandTracker, TrackerConfig, calibrate_offset,
                                           make_kcf)
from pickassist.world_core.scenario import scenario_from_dict
from pickassist.world_core.sim import WorldSim

N_FRAMES = 30


def _render(task, seed, index=0, occlude=(), half=(0.09, 0.09, 0.01), shift=0.0, upto=N_FRAMES):
    """Frames of the hand camera along a demonstration (and the truth), optionally with an
    occluder (a box of half extents ``half`` in the camera's axes, moved ``shift`` m along
    the camera's x) put between the camera and the hand on the frames in ``occlude``;
    only the first ``upto`` frames of the ``N_FRAMES`` grid."""
    sc = scenario_from_dict({"task": task, "demo": {"source": "synth", "seed": seed, "index": index},
                             "start_delay_s": 0.0})
    w = WorldSim(sc, 0, renderer="tiny")
    cam = w.cameras["hand"]
    vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=list(half), rgbaColor=[0.5, 0.5, 0.5, 1],
                               physicsClientId=w.scene.cid)
    blocker = pb.createMultiBody(0.0, -1, vis, [0, 0, -5], physicsClientId=w.scene.cid)
    msgs, truth = [], []
    try:
        for k, t in enumerate(np.linspace(0.0, sc.hand.duration, N_FRAMES)[:upto]):
            now = int(t * 1e9)
            w.step(now)
            hand = np.asarray(w.truth(now)["hand"])
            if k in occlude:
                # a grey plate a third of the way from the camera to the hand, facing the camera
                p = cam.position + (hand - cam.position) / 3.0 + cam.rotation @ np.array([shift, 0.0, 0.0])
                from scipy.spatial.transform import Rotation
                q = Rotation.from_matrix(cam.rotation).as_quat()
                pb.resetBasePositionAndOrientation(blocker, p.tolist(), q.tolist(), physicsClientId=w.scene.cid)
            else:
                pb.resetBasePositionAndOrientation(blocker, [0, 0, -5], [0, 0, 0, 1], physicsClientId=w.scene.cid)
            m = w.camera_message("hand", w.render("hand"), now + 1)
            m["seq"] = k
            msgs.append(m)
            truth.append(hand)
    finally:
        w.close()
    return msgs, np.array(truth)


@pytest.fixture(scope="module")
def handover():
    return _render("OHTH_screwdriver", seed=3)


@pytest.fixture(scope="module")
def occluded():
    return _render("OHTH_screw", seed=1, occlude=range(12, 16))


HIDDEN = range(12, 18)


@pytest.fixture(scope="module")
def split():
    """A thin bar (6 mm at a third of the way, about 2 cm at the hand) across the middle of
    the glove: two halves, as when the robot's gripper came to the hand (cell runs)."""
    return _render("OHTH_screwdriver", seed=3, occlude=HIDDEN, half=(0.003, 0.09, 0.005), upto=21)


@pytest.fixture(scope="module")
def mostly_hidden():
    """A plate whose edge covers about 40 % of the glove."""
    return _render("OHTH_screwdriver", seed=3, occlude=HIDDEN, shift=0.085, upto=21)


def _run(msgs, cfg=TrackerConfig()):
    tr = HandTracker(cfg)
    return tr, [tr.step(decode_frame(m)) for m in msgs]


def _patch_frame(x, y, size=24, shape=(120, 160)):
    """A grey frame with a textured patch (the same random blocks every time: nothing
    periodic for the tracker to slip along) whose top-left corner is at (x, y)."""
    frame = np.full((*shape, 3), 90, np.uint8)
    blocks = np.random.default_rng(0).integers(0, 256, (size // 4, size // 4, 3), dtype=np.uint8)
    frame[y:y + size, x:x + size] = np.kron(blocks, np.ones((4, 4, 1), np.uint8))
    return frame


def test_kcf_follows_a_moved_patch():
    """make_kcf gives a working KCF tracker: started on a patch, it follows the patch as
    it moves a few pixels a frame, and its box stays the patch's size."""
    kcf = make_kcf()
    x, y = 40, 30
    kcf.init(_patch_frame(x, y), (x, y, 24, 24))
    # OpenCV 5.1's KCF learns its model from the first update's frame (at the init box),
    # not from init's: that frame is the one init saw, the patch not moved yet.
    assert kcf.update(_patch_frame(x, y)) == (True, (x, y, 24, 24))
    for _ in range(8):
        x, y = x + 4, y + 2
        ok, (bx, by, bw, bh) = kcf.update(_patch_frame(x, y))
        assert ok
        assert abs(bx - x) <= 1 and abs(by - y) <= 1, ((bx, by), (x, y))
        assert (bw, bh) == (24, 24)
    assert (x, y) == (72, 46)  # (the patch did move: 32 and 16 pixels from where it started)


def test_tracks_the_hand_along_a_demonstration(handover):
    msgs, truth = handover
    tr, est = _run(msgs)
    assert all(e.detected for e in est)
    # KCF carries the track: detection only at the start (and on rare re-detections)
    modes = [e.mode for e in est]
    assert modes[0] == "detect" and modes.count("track") >= N_FRAMES - 3, modes
    pos = np.array([e.position for e in est])
    err = np.linalg.norm(pos - truth, axis=1)
    moving = np.r_[False, np.linalg.norm(np.diff(truth, axis=0), axis=1) > 1e-3]
    assert moving.sum() >= N_FRAMES // 2
    med = float(np.median(err[moving]))
    print(f"tracker median error while moving: {med * 100:.2f} cm (max {err[moving].max() * 100:.2f} cm)")
    assert med <= 0.015
    assert err.max() <= 0.03
    # the box is where the hand is drawn
    for e, p in zip(est, truth):
        from pickassist.world_core.sim import default_cameras
        uv, _ = default_cameras()["hand"].project(p)
        u, v = uv[0]
        x0, y0, x1, y1 = e.box
        assert x0 - 3 <= u <= x1 + 3 and y0 - 3 <= v <= y1 + 3


def test_redetects_after_an_occlusion(occluded):
    msgs, truth = occluded
    tr, est = _run(msgs)
    for k in range(12, 16):
        assert not est[k].detected, k  # the plate hides the glove: no made-up position
    assert est[16].detected and est[16].mode == "detect"
    assert tr.lost_count >= 1 and tr.redetections >= 1
    after = np.array([e.position for e in est[16:]])
    err = np.linalg.norm(after - truth[16:], axis=1)
    assert np.median(err) <= 0.015, err
    assert all(e.detected for e in est[:12])


def test_glove_offset_constant_matches_a_fresh_calibration(handover):
    msgs, truth = handover
    _, est = _run(msgs, TrackerConfig(offset=(0.0, 0.0, 0.0)))
    raw = np.array([e.raw for e in est])
    fresh = calibrate_offset(raw, truth)
    # DEFAULT_GLOVE_OFFSET was measured on another demonstration (fetch, seed 7)
    assert np.linalg.norm(fresh - np.asarray(DEFAULT_GLOVE_OFFSET)) < 0.006, fresh
    # and without it the position is off by more than the target: the offset matters
    assert np.median(np.linalg.norm(raw - truth, axis=1)) > 0.015


def test_message_is_valid_and_names_its_frame(handover):
    msgs, _ = handover
    tr = HandTracker()
    f = decode_frame(msgs[0])
    msg = tr.message(tr.step(f), f, "camera/hand/rgbd")
    check("hand_observation", dict(msg, seq=0, schema_version=1))
    assert msg["inputs"] == [{"key": "camera/hand/rgbd", "seq": 0}] and msg["stamp_ns"] == msgs[0]["stamp_ns"]
    assert 0.0 < msg["confidence"] <= 1.0


def test_same_frames_same_output(handover):
    msgs, _ = handover
    a = [e.position for e in _run(msgs[:8])[1]]
    b = [e.position for e in _run(msgs[:8])[1]]
    np.testing.assert_array_equal(np.array(a), np.array(b))


def test_a_glove_split_by_an_occluder_is_one_glove(split):
    """Cell runs: the gripper split the glove's image and its larger half alone moved the
    position 4-6 cm.  Both halves together keep it within 1 cm (the largest half alone:
    2.5 cm on these frames)."""
    msgs, truth = split
    _, est = _run(msgs)
    for k in HIDDEN:
        e = est[k]
        assert e.detected and not e.gated, k
        assert np.linalg.norm(e.position - truth[k]) <= 0.01, (k, e.position, truth[k])
        assert e.confidence >= TRUSTED_HAND_CONFIDENCE, k


def test_a_mostly_hidden_glove_is_reported_with_low_confidence(mostly_hidden):
    """The visible part's centroid is 2-3 cm off the palm: the tracker says so with a
    confidence under TRUSTED_HAND_CONFIDENCE instead of publishing it as a good position."""
    msgs, truth = mostly_hidden
    _, est = _run(msgs)
    err = np.array([np.linalg.norm(e.position - t) for e, t in zip(est, truth)])
    conf = np.array([e.confidence for e in est])
    hidden = np.array(list(HIDDEN))
    assert err[hidden].max() > 0.02  # the occlusion does bias the visible centroid
    bad = err > 0.02
    assert np.all(conf[bad] < TRUSTED_HAND_CONFIDENCE), list(zip(err[bad], conf[bad]))
    assert all(est[k].visible < 0.8 for k in HIDDEN[:2])
    # before and after, the hand is tracked as usual
    assert np.all(conf[:12] >= TRUSTED_HAND_CONFIDENCE) and np.all(err[:12] <= 0.015)
    assert conf[19] >= TRUSTED_HAND_CONFIDENCE and err[19] <= 0.015


def test_a_jump_no_hand_can_make_is_gated(handover):
    """One frame showing the hand where it will be 0.4 s later, stamped 40 ms after the
    previous one: the filter's prediction is published with a low confidence, and the
    next real frames are tracked again."""
    msgs, truth = handover
    tr = HandTracker()
    est = [tr.step(decode_frame(m)) for m in msgs[:15]]
    fake = dict(msgs[25], stamp_ns=msgs[15]["stamp_ns"], seq=15)
    assert np.linalg.norm(truth[25] - truth[15]) > 0.1
    e = tr.step(decode_frame(fake))
    assert e.detected and e.gated and e.confidence <= TrackerConfig().gated_confidence
    assert np.linalg.norm(e.position - truth[15]) <= 0.02  # the prediction, not the jump
    assert np.linalg.norm(e.measured - truth[25]) <= 0.03  # what the frame showed
    after = [tr.step(decode_frame(m)) for m in msgs[16:]]
    assert all(a.detected and not a.gated and a.confidence >= TRUSTED_HAND_CONFIDENCE for a in after)
    err = np.linalg.norm(np.array([a.position for a in after]) - truth[16:], axis=1)
    assert np.median(err) <= 0.015, err
    assert tr.gated_count == 1 and not any(x.gated for x in est)
