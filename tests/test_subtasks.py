"""Each subtask sequence of DESIGN section 5 completes in simulation with scripted inputs.

The scripted "predictor" publishes a time-stamped plan every 100 ms towards a goal
(re-stamped, the past trimmed); the scripted "tracker" moves the hand to where the
task needs it.  The executor core is stepped at 100 Hz of simulated time.
"""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pickassist.bus.codec import check
from pickassist.executor_core.config import ExecutorConfig
from pickassist.executor_core.core import ExecutorCore
from pickassist.executor_core.plans import plan_message, segment
from pickassist.executor_core.safety import check_plan
from pickassist.executor_core.stages import _Lift
from pickassist.geometry import CELL, Box, obstacle_box
from pickassist.perception.grasp import grasp_quaternion
from pickassist.robot import down_quat, quat_angle

T0 = 1_000_000_000_000
DT = 10_000_000
TOP = CELL.table_top_z
HO_POINT = np.array(CELL.handover_xyz)
PRESENTED = np.array(CELL.handover_robot_offset)
"""A hand-over takes the tool here from the hand: over the palm."""
PLAIN_FO = ExecutorConfig(fetch_approach_height=0.0)
"""FO's plans followed as they come, not raised over the hand to take the tool from above:
the tests of plan following that use FO (its arm holds nothing)."""


@pytest.fixture
def lift_stops(monkeypatch):
    """HO's own ways to the hand: the pick-up's lift goes all the way up, as when it
    cannot go on to the hand from its course (``_Lift.meets_on_course``)."""
    monkeypatch.setattr(_Lift, "meets_on_course", False)


def _grasp_msg(obj, position, width, orientation=None, extent=None):
    """One object's grasp/pose; ``extent``: (centre, size, yaw) of the box it was seen to fill."""
    o = down_quat() if orientation is None else np.asarray(orientation, float)
    entry = {"object": obj, "candidates": [
        {"pose": {"position": list(map(float, position)), "orientation": o.tolist()},
         "width": width, "score": 0.9},
        {"pose": {"position": [0.0, 0.0, 2.0], "orientation": down_quat().tolist()},
         "width": width, "score": 0.1}]}
    if extent is not None:
        c, size, yaw = extent
        entry["extent"] = {"center": list(map(float, c)), "size": list(map(float, size)), "yaw": float(yaw)}
    return {"schema_version": 1, "stamp_ns": T0, "seq": 0,
            "inputs": [{"key": "camera/scene/rgbd", "seq": 0}], "objects": [entry]}


SCREW_BOX_SEEN = (CELL.on_table(CELL.screw_box_xy, 0.03), (0.12, 0.06, 0.06), 0.0)
"""The world's screw box at its place, as grasp/pose gives its extent."""


def _hand_msg(t, p, confidence=0.9):
    return {"schema_version": 1, "stamp_ns": int(t), "seq": 0,
            "inputs": [{"key": "camera/hand/rgbd", "seq": 0}], "side": "right",
            "detected": True, "position": [float(v) for v in p], "confidence": confidence}


def _waypoint_plan(points, t0, durations):
    """Min-jerk through a list of points, each leg with its duration."""
    segs = []
    t = t0
    for a, b, d in zip(points[:-1], points[1:], durations):
        segs.append(segment(a, b, down_quat(), down_quat(), t, d, dt_s=0.08))
        t = segs[-1][0][-1]
    from pickassist.executor_core.plans import concat_segments

    return concat_segments(*segs)


def run(core, task, plan_subtask, plan_fn, hand_fn, t_max_s=40.0):
    """Step the core until the task completes; returns (log of status events, diags, sim s)."""
    core.on_intent({"decided": task}, T0)
    t = T0
    seq = 0
    plan0 = None
    events, diags = [], []
    while t < T0 + int(t_max_s * 1e9):
        core.step(t)
        if core.subtask == plan_subtask and (t // DT) % 10 == 0:
            if plan0 is None:
                plan0 = (t, core.tcp_position)
            tt, pp, oo, _ = plan_fn(*plan0)
            keep = tt >= t - 100_000_000
            if keep.sum() >= 2:
                seq += 1
                core.on_plan(plan_message(tt[keep], pp[keep], oo[keep], stamp_ns=t, seq=seq, task=task,
                                          subtask=plan_subtask), t)
        if (t // DT) % 3 == 0:
            h = hand_fn(t, core)
            if h is not None:
                core.on_hand(_hand_msg(t, h), t)
        for kind, msg in core.drain():
            check(kind, dict(msg, seq=0))
            (events if kind == "task_status" else diags).append(msg)
        sm = core.state_message(t)
        check("robot_state", dict(sm, seq=0))
        t += DT
        if core.completed and core.task is None and core.follower.at_rest:
            break
    return events, diags, (t - T0) / 1e9


def _sequence(events):
    out = []
    for e in events:
        if e["state"] == "done":
            out.append(e["subtask"])
    return out


def _hand_towards(goal, start, t_start_s, dur_s):
    def fn(t, core):
        u = np.clip(((t - T0) / 1e9 - t_start_s) / dur_s, 0.0, 1.0)
        return start + (goal - start) * u
    return fn


HANDOVERS = pytest.mark.parametrize("task,obj,grasp_h,width", [
    ("OHTH_screwdriver", "screwdriver", 0.055, 0.030),
    ("OHTH_screw", "screw_box", 0.045, 0.060),
])


def _scripted_handover(arm, task, obj, grasp_h, width):
    """The tool from its place over the box to the hand-over point, the hand there at 9 s:
    (core, events, diags)."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    place = CELL.screwdriver_xy if obj == "screwdriver" else CELL.screw_box_xy
    core.on_grasp(_grasp_msg(obj, CELL.on_table(place, grasp_h), width), T0)
    via = np.array([0.0, -0.05 if obj == "screw_box" else 0.1, obstacle_box(0.14, 0.185).top_z + 0.2])
    # over the box, not through its 2 cm margin: a straight line from the screw box's place
    # to the hand-over point passes 19 mm from its top edge (the check rejects it)
    plan_fn = lambda t0, p0: _waypoint_plan([p0, via, HO_POINT], t0, [1.6, 1.6])  # noqa: E731
    hand = _hand_towards(HO_POINT, CELL.on_table(CELL.hand_rest_xy, 0.03), 5.0, 4.0)
    events, diags, _ = run(core, task, "HO", plan_fn, hand)
    return core, events, diags


@HANDOVERS
def test_handover_PUO_HO_COR(arm, task, obj, grasp_h, width):
    core, events, diags = _scripted_handover(arm, task, obj, grasp_h, width)
    assert _sequence(events) == ["PUO", "HO", "CO-R"], (events, diags)
    names = [e["event"] for e in events]
    assert names.index("grasped") < names.index("released")
    # released only once the hand had been within 5 cm for 0.3 s
    rel = next(e for e in events if e["event"] == "released")
    assert (rel["stamp_ns"] - T0) / 1e9 > 9.0 + 0.3 - 0.6  # hand arrives at 9 s (minus 5 cm lead)
    assert core.held_object is None and core.mode == "idle"
    # back home after the retreat
    assert np.linalg.norm(core.tcp_position - core.home_pose[0]) < 0.01
    assert not [d for d in diags if d["level"] == "error"], diags


@HANDOVERS
def test_a_handover_keeps_the_fingers_out_of_the_glove_and_lets_go_over_the_palm(arm, monkeypatch, task, obj,
                                                                                 grasp_h, width):
    """Measured against the world's glove at the hand (pickassist.evaluation.glove), the
    gripper keeps 1 cm or more from it through the hand-over (at the hand itself, the pads
    went 9-37 mm into it in every hand-over of a live series), and lets go with the TCP
    over the palm."""
    from pickassist.evaluation.glove import robot_to_glove

    states, truths, released = [], [], []
    real_step, real_on_hand = ExecutorCore.step, ExecutorCore.on_hand

    def step(self, now):
        held = self.held_object
        real_step(self, now)
        states.append({"stamp_ns": now, "joints": {"positions": list(self.follower.q)},
                       "gripper": {"width": self.gripper_width}})
        if held is not None and self.held_object is None:
            released.append(self.tcp_position.copy())

    def on_hand(self, msg, now):
        truths.append({"stamp_ns": msg["stamp_ns"], "hand": msg["position"]})  # (the scripted hand is the truth)
        return real_on_hand(self, msg, now)

    monkeypatch.setattr(ExecutorCore, "step", step)
    monkeypatch.setattr(ExecutorCore, "on_hand", on_hand)
    core, events, diags = _scripted_handover(arm, task, obj, grasp_h, width)
    assert _sequence(events) == ["PUO", "HO", "CO-R"], diags
    glove = robot_to_glove(states[::2], truths)
    assert glove.least_m >= 0.01 and glove.inside_s == 0.0, glove
    (tcp,) = released
    assert np.linalg.norm(tcp - (HO_POINT + PRESENTED)) < core.cfg.present_release_distance


def test_the_handover_plans_take_the_presentation_in_from_HOs_start(arm):
    """HO's plans (ending at the hand, as the demonstrations did) are shifted over the palm
    by w(t) offset, w rising smoothly from 0 at HO's start to 1 ``handover_offset_ramp_ns``
    later, the same for every plan; nothing is shifted for a fetch, or with nothing held."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    ramp = core.cfg.handover_offset_ramp_ns
    t = T0 + np.arange(0, 1_000_000_001, 100_000_000)
    p = np.tile(HO_POINT, (len(t), 1))
    plan = plan_message(t, p, np.tile(down_quat(), (len(t), 1)), stamp_ns=T0, seq=1, task="OHTH_screwdriver",
                        subtask="HO")
    core.task, core.subtask, core.held_object = "OHTH_screwdriver", "HO", "screwdriver"
    core._offset_from_ns = T0 + 100_000_000
    shifted = np.asarray(core._presented(plan)["positions"]) - p
    w = shifted[:, 2] / PRESENTED[2]
    assert np.allclose(shifted[:, :2], 0.0) and np.allclose(w[:2], 0.0) and np.allclose(w[t >= T0 + 100_000_000 + ramp], 1.0)
    assert np.all(np.diff(w) >= 0.0) and 0.0 < w[3] < 1.0
    assert w[3] == pytest.approx(0.5, abs=1e-9)  # (halfway up the ramp: 0.2 s of 0.4)
    core.held_object = None
    assert core._presented(plan) is plan and not core.presentation().any()
    core.task, core.subtask, core.held_object = "OHTR_screwdriver", "FO", "screwdriver"
    assert core._presented(plan) is plan and not core.presentation().any()


def test_an_occluded_hand_is_taken_where_it_was_last_seen_clearly(arm):
    """Cell run OHTH_screw seed 3: with the tool at the resting hand the tracker's samples
    had confidence 0-0.5 and were 2.6-6.7 cm off, and CO-R met that "hand" over and over
    until a protective stop (the glove's confidence fell once it was 3.8-5.8 cm from the
    tool).  Here every sample of a hand within 2 cm of the point under the tool (5 mm
    inside CO-R's release distance there; 4.5 cm of the tool when the tool went to the hand
    itself) is 7 cm off with confidence 0: the hand is kept where it was last seen clearly,
    by the tool, and the tool is released to it."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    core.on_grasp(_grasp_msg("screwdriver", CELL.on_table(CELL.screwdriver_xy, 0.055), 0.030), T0)
    via = np.array([0.0, 0.1, obstacle_box(0.14, 0.185).top_z + 0.2])
    plan_fn = lambda t0, p0: _waypoint_plan([p0, via, HO_POINT], t0, [1.6, 1.6])  # noqa: E731
    reach = _hand_towards(HO_POINT, CELL.on_table(CELL.hand_rest_xy, 0.03), 5.0, 4.0)
    occluded = []

    def hand(t, core):
        true = reach(t, core)
        if np.linalg.norm(true + PRESENTED - core.tcp_position) > core.cfg.present_release_distance - 0.005:
            return true
        occluded.append(t)
        core.on_hand(_hand_msg(t, HO_POINT + [0.07, 0.0, 0.0], confidence=0.0), t)
        return None

    events, diags, _ = run(core, "OHTH_screwdriver", "HO", plan_fn, hand)
    assert _sequence(events) == ["PUO", "HO", "CO-R"], (events, diags)
    assert occluded
    cor = [e for e in events if e["subtask"] == "CO-R"]
    assert not [e for e in cor if e["event"] == "meet_hand"], cor
    opening = next(e for e in cor if e["event"] == "release")  # the gripper starts to open
    assert (opening["stamp_ns"] - occluded[0]) / 1e9 < 0.5  # the 0.3 s hold, not a chase
    assert any(e["event"] == "released" for e in cor)


FETCH_OFFSET = np.array([0.0, 0.115, -0.01])
"""Where grasp/pose finds the screwdriver's handle held out in the hand (the world's
``HELD_SCREWDRIVER``): 11.5 cm beside the palm's centre, closing across it along x."""
FETCH_ORIENTATION = grasp_quaternion(np.array([1.0, 0.0, 0.0]))


def _fetch_grasp_msg(stamp, position, task="OHTR_screwdriver", orientation=FETCH_ORIENTATION, width=0.028,
                     clear_of_hand=None):
    """grasp/pose of the screwdriver at ``position``, constrained for ``task`` (None: none),
    kept clear of the hand as the grasp service keeps a fetch's unless ``clear_of_hand``
    says otherwise (True: the tool seen held by the person)."""
    msg = _grasp_msg("screwdriver", position, width, orientation=orientation)
    clear = task == "OHTR_screwdriver" if clear_of_hand is None else clear_of_hand
    return dict(msg, stamp_ns=int(stamp), task=task, objects=[dict(msg["objects"][0], clear_of_hand=clear)])


def _seen_in_hand(hand_fn, period_ns=200_000_000, offset=FETCH_OFFSET, after_ns=0):
    """``hand_fn`` with the grasp service looking on: every ``period_ns`` (from ``after_ns``
    on) a fetch's grasp of the tool ``offset`` from the hand, stamped with the hand's sample."""
    def fn(t, core):
        h = hand_fn(t, core)
        if h is not None and (t - T0) >= after_ns and (t - T0) % period_ns < 3 * DT:
            core.on_hand(_hand_msg(t, h), t)
            check("grasp_set", dict(_fetch_grasp_msg(t, h + offset), seq=0))
            core.on_grasp(_fetch_grasp_msg(t, h + offset), t)
        return h
    return fn


def _recording_tcp(hand_fn, log):
    """``hand_fn`` that also logs (t, TCP, hand, subtask, gripper width, TCP orientation) at
    each sample."""
    def fn(t, core):
        h = hand_fn(t, core)
        if h is not None:
            log.append((t, core.tcp_position.copy(), np.asarray(h, float).copy(), core.subtask, core.gripper_width,
                        core._tcp_o.copy()))
        return h
    return fn


def _over_the_palm(log, reach=0.07):
    """The TCP's least height (m) over the hand while within ``reach`` of it horizontally in
    FO (inf if never): the open pads reach 4.3 cm either side of the TCP and 1 cm below it."""
    dz = [p[2] - h[2] for _, p, h, sub, *_ in log if sub == "FO" and np.hypot(*(p - h)[:2]) < reach]
    return min(dz, default=np.inf)


def test_fetch_takes_the_tool_by_its_seen_grasp_from_above(arm):
    """FO follows the plans (which end at the hand, as the demonstrations did) raised over
    the hand and shifted to above the handle grasp/pose finds beside the glove, then goes
    down onto that grasp and closes; PD and CO-R follow.  The pads never come down over
    the palm: followed to the hand, the cell's fetches closed them 28-40 mm inside it."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    target = HO_POINT + [-0.02, 0.08, 0.02]
    plan_fn = lambda t0, p0: _waypoint_plan([p0, target], t0, [3.0])  # noqa: E731
    log = []
    hand = _recording_tcp(_seen_in_hand(_hand_towards(target, target + [0.25, 0, -0.1], 0.0, 2.0)), log)
    events, diags, _ = run(core, "OHTR_screwdriver", "FO", plan_fn, hand)
    assert _sequence(events) == ["FO", "PD", "CO-R"], (events, diags)
    grasped = next(e for e in events if e["event"] == "grasped")
    assert grasped["subtask"] == "FO" and core.held_object is None
    assert any(e["event"] == "fetch_grasp" and "11.5 cm from the palm" in e["detail"] for e in events)
    closing = next(e["stamp_ns"] for e in events if e["subtask"] == "FO" and e["event"] == "close")
    tcp = next(p for t, p, *_ in log if t >= closing)
    assert np.linalg.norm(tcp - (target + FETCH_OFFSET)) < 0.005, tcp - target
    assert _over_the_palm(log) > 0.06, _over_the_palm(log)
    # the gripper closes across the handle (along x), as the grasp does, not along the hand
    o = next(o for t, _, _, _, _, o in log if t >= closing)
    assert abs(Rotation.from_quat(o).as_matrix()[0, 0]) > 0.99, Rotation.from_quat(o).as_matrix()


def test_fetch_turns_the_wrist_to_the_grasp_on_the_way(arm):
    """Seen during the reach, the grasp's quarter turn comes into the plans
    (``fetch_turn_ramp_ns``) and its offset too (``fetch_offset_ramp_ns``), from when it
    came: the arm is turned before the take, the plans within the joint limits."""
    _fetch_turn_test(arm, ExecutorConfig())


def test_a_fetchs_take_turns_what_is_left_on_its_way_down(arm):
    """A turn left for the take is made on the way down (wrist 3 on its own timing), done
    ``fetch_turn_until`` above the grasp, and the take comes down without crawling: the
    way down waits only as long as the turn needs (turned by the point above the grasp,
    4 mm from the TCP, a cell run's take of 0.25 rad and 11 cm was timed at 2.5 s; this
    one's 0.77 rad at 24 s)."""
    cfg = ExecutorConfig(fetch_turn_ramp_ns=6_000_000_000)
    _fetch_turn_test(arm, cfg, left_for_the_take=True)


def _fetch_turn_test(arm, cfg, left_for_the_take=False):
    core = ExecutorCore(arm=arm, config=cfg, obstacle=obstacle_box(0.14, 0.185))
    target = HO_POINT + [-0.02, 0.08, 0.02]
    plan_fn = lambda t0, p0: _waypoint_plan([p0, target], t0, [3.0])  # noqa: E731
    turns = []

    def hand(t, core):
        if core.subtask == "FO" and core.follower.traj is not None:
            o = core.arm.fk(core.follower.q)[1]
            core.arm.set_joints(core.follower.q)
            height = None if core._pick is None else core.tcp_position[2] - core._pick["pose"]["position"][2]
            turns.append((t, quat_angle(o, FETCH_ORIENTATION), core._stage().label, height))
        return _seen_in_hand(_hand_towards(target, target + [0.25, 0, -0.1], 0.0, 3.0))(t, core)

    events, diags, _ = run(core, "OHTR_screwdriver", "FO", plan_fn, hand)
    assert _sequence(events) == ["FO", "PD", "CO-R"], (events, diags)
    assert not [d for d in diags if d["code"] == "plan_rejected"], diags
    take = next(e["stamp_ns"] for e in events if e["event"] == "fetch_grasp")
    start = turns[0][1]
    at_take = min(turns, key=lambda x: abs(x[0] - take))[1]
    twin = min(start, np.pi - start)  # (either way round: the gripper turned half is the same)
    assert twin > 1.2  # a quarter turn away when FO began
    if not left_for_the_take:
        assert min(at_take, np.pi - at_take) < 0.2, (start, at_take)
        return
    assert 0.5 < min(at_take, np.pi - at_take) < 1.2, (start, at_take)
    assert not any(e["event"] == "turn" for e in events)  # (not in place: on the way down)
    low = [min(a, np.pi - a) for t, a, _, h in turns if t > take and h is not None
           and h < core.cfg.fetch_turn_until - 0.002]
    assert low and max(low) < 0.01, low  # turned before the last of the way down
    close = next(e["stamp_ns"] for e in events if e["event"] == "close")
    # (the turn, 0.85 s rest to rest within the limits, the last 4 cm, the close: 1.57 s;
    # turned as the route's orientation by 4 cm above, 2.04 s)
    assert (close - take) * 1e-9 < 1.8, ((close - take) * 1e-9, at_take)


def test_the_fetch_grasp_is_the_seen_one_moved_with_the_hand(arm):
    """A grasp seen with the hand at A (its stamp between two hand samples: the hand there
    interpolated), taken once the hand rests at B, the plans over: at B + (grasp - A); turned half if that
    is nearer the TCP's orientation.  Not before the hand rests, nor a grasp not kept
    clear of the hand, nor one too far from the hand to be of the tool it holds."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    core.task, core.subtask = "OHTR_screwdriver", "FO"
    a = HO_POINT + [0.1, 0.0, 0.0]
    core.on_hand(_hand_msg(T0, a), T0)
    core.on_hand(_hand_msg(T0 + 40_000_000, a + [0.04, 0.0, 0.0]), T0 + 40_000_000)
    seen_at = a + [0.01, 0.0, 0.0]  # the hand at T0 + 10 ms
    grasp = seen_at + FETCH_OFFSET
    for bad in (_fetch_grasp_msg(T0 + 10_000_000, grasp, task=None),
                _fetch_grasp_msg(T0 + 10_000_000, grasp, task="OHTH_screwdriver"),
                _fetch_grasp_msg(T0 + 10_000_000, seen_at + [0.0, 0.30, 0.0])):
        core.on_grasp(bad, T0 + 50_000_000)
        assert "screwdriver" not in core._fetch_seen
    turned = (Rotation.from_quat(FETCH_ORIENTATION) * Rotation.from_euler("z", np.pi)).as_quat()
    core.on_grasp(_fetch_grasp_msg(T0 + 10_000_000, grasp, orientation=turned), T0 + 50_000_000)
    b = HO_POINT
    t = T0 + 60_000_000
    core.on_hand(_hand_msg(t, b), t)
    core._newest_plan_path = (np.array([T0]), None)  # the predictor's plans ended at T0
    core._newest_plan_ns, core._newest_plan_task = T0, "OHTR_screwdriver"
    assert core._fetch_grasp("screwdriver", t) is None  # the hand has not rested
    while t < T0 + 60_000_000 + core.cfg.release_hold_ns + 50_000_000:
        t += 30_000_000
        core.on_hand(_hand_msg(t, b), t)
    g = core._fetch_grasp("screwdriver", t)
    np.testing.assert_allclose(g["pose"]["position"], b + FETCH_OFFSET, atol=1e-9)
    assert quat_angle(g["pose"]["orientation"], core._tcp_o) <= quat_angle(turned, core._tcp_o) + 1e-9
    assert core._fetch_grasp("screwdriver", t + DT) is g  # latched


def test_a_tool_seen_held_before_the_fetch_is_decided_is_the_fetchs_grasp(arm):
    """The grasp service keeps the grasps of a tool the person holds clear of the hand
    whatever the task (``clear_of_hand``, the fetch not yet decided): the idle executor
    keeps that grasp, FO takes it in from its own start (not from when it came), and an
    entry of the tool seen not held (on the table) forgets it."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    a = HO_POINT + [0.1, 0.0, 0.0]
    core.on_hand(_hand_msg(T0, a), T0)
    core.on_grasp(_fetch_grasp_msg(T0, a + FETCH_OFFSET, task=None, clear_of_hand=True), T0 + 20_000_000)
    assert core._seen_fetch() is None  # (no fetch yet)
    np.testing.assert_allclose(core._fetch_seen["screwdriver"][1], FETCH_OFFSET)
    fo = T0 + 1_000_000_000
    core.task, core.subtask, core._offset_from_ns = "OHTR_screwdriver", "FO", fo
    g, offset, ramp_from = core._seen_fetch()
    np.testing.assert_allclose(offset, FETCH_OFFSET)
    assert ramp_from == fo
    plan = plan_message([fo, fo + 2_000_000_000], [a, a], [down_quat()] * 2, stamp_ns=fo, seq=1,
                        task="OHTR_screwdriver")
    presented = core._presented(plan)
    shifted = np.asarray(presented["positions"])
    np.testing.assert_allclose(shifted[0], a)  # nothing added at FO's start ...
    np.testing.assert_allclose(shifted[1], a + FETCH_OFFSET + [0, 0, core.cfg.fetch_approach_height])  # ... all later
    assert quat_angle(presented["orientations"][0], down_quat()) < 1e-9  # turned from FO's start on
    assert quat_angle(presented["orientations"][1], g["pose"]["orientation"]) < 1e-6
    core.on_grasp(_fetch_grasp_msg(T0 + 1_100_000_000, CELL.on_table(CELL.screwdriver_xy, 0.055), task=None,
                                   clear_of_hand=False), fo + 100_000_000)
    assert core._seen_fetch() is None and "screwdriver" not in core._fetch_seen


def test_a_fetchs_take_keeps_off_the_palm_and_leaves_the_grasp_free(arm):
    """The take is checked against the hand-over's disc at the resting hand narrowed to
    ``fetch_hand_room`` inside the grasp (8.5 cm for the handle 11.5 cm from the palm's
    centre): the gripper at the grasp is clear of it, pads over the palm are not."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    core.task, core.subtask = "OHTR_screwdriver", "FO"
    assert core._fetch_hand() is None  # no hand, no take
    core.on_hand(_hand_msg(T0, HO_POINT), T0)
    assert core._fetch_hand() is None  # no grasp latched
    core._pick = _fetch_grasp_msg(T0, HO_POINT + FETCH_OFFSET)["objects"][0]["candidates"][0]
    hand = core._fetch_hand()
    assert hand.radius == pytest.approx(0.115 - core.cfg.fetch_hand_room)
    np.testing.assert_allclose(hand.position, HO_POINT)
    safety = core.cfg.safety
    with core.scene.person_hand(hand):
        at_grasp = arm.ik(HO_POINT + FETCH_OFFSET, FETCH_ORIENTATION, seed=core.follower.q)
        assert at_grasp.ok
        assert core.scene.clearances(at_grasp.q, safety)["hand"][0] > safety.min_hand_clearance
        over_palm = arm.ik(HO_POINT + [0.0, 0.0, 0.012], down_quat(), seed=core.follower.q)
        assert core.scene.clearances(over_palm.q, safety)["hand"][0] < 0.0
    assert core.scene.hand is None
    arm.set_joints(core.follower.q)


def test_the_put_down_turns_the_gripper_the_way_that_is_clear(arm, monkeypatch):
    """After a fetch the gripper is a quarter turn from both of the put-down's twin
    orientations: the nearer is taken unless its pose at the carry's end is refused and the
    other's is not (cell run OHTR seed 3: the nearer's IK put the upper arm into the table)."""
    import pickassist.executor_core.own_moves as own_moves

    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    at = CELL.on_table(CELL.tool_return_xy, core.cfg.put_down_height + core.cfg.approach_height)
    near = core._clear_turn(at, down_quat())
    assert quat_angle(near, down_quat()) < 1e-6  # at home: the home orientation itself
    twin = (Rotation.from_quat(near) * Rotation.from_euler("z", np.pi)).as_quat()
    real = own_moves.pose_clearance

    def refuse_near(scene, q, cfg):
        turned = quat_angle(core.arm.fk(q)[1], near) > 1.0
        core.arm.set_joints(core.follower.q)
        return None if turned else real(scene, q, replace(cfg, min_clearance=10.0))

    monkeypatch.setattr(own_moves, "pose_clearance", refuse_near)
    assert quat_angle(core._clear_turn(at, down_quat()), twin) < 1e-6
    np.testing.assert_allclose(core.arm.q, core.follower.q)  # the model arm put back


def test_the_move_home_goes_to_the_home_joints_however_the_wrist_was_turned(arm):
    """CO-R's move home is a checked move in joint space to the home joints themselves: a
    fetch leaves the wrist turned a quarter or half (its grasp across the hand, the
    put-down's turn), and an arm left at pi on wrist 3 failed the next pick-up's approach
    (into the table), or wound the wrist on to 2 pi over two more tasks."""
    from pickassist.robot.arm import HOME_Q

    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    turned = HOME_Q + np.array([0.05, 0.1, -0.1, 0.0, 0.0, np.pi])
    core.follower.q = turned.copy()
    core.step(T0)
    t = T0 + DT
    traj = core._move_joints(core.home_q, t, "home")
    assert np.max(np.abs(np.diff(traj.q, axis=0))) < 0.2  # a straight line, sampled
    while not core.follower.done(t):
        core.step(t)
        t += DT
    np.testing.assert_allclose(core.follower.q, HOME_Q, atol=0.01)  # (settled within the follower's tolerance)
    assert (t - T0) / 1e9 < 3.0


def test_a_fetch_without_a_grasp_of_the_tool_in_the_hand_waits_then_says_so(arm):
    """No grasp of the held tool kept clear of the hand (the grasp service's are for no
    task, the tool not seen held): FO raises the arm over the resting hand and waits; after ``grasp_timeout_ns``
    it fails, saying why, and never closes the gripper on the hand."""
    cfg = ExecutorConfig(grasp_timeout_ns=2_000_000_000)
    core = ExecutorCore(arm=arm, config=cfg, obstacle=obstacle_box(0.14, 0.185))
    target = HO_POINT + [-0.02, 0.08, 0.02]
    plan_fn = lambda t0, p0: _waypoint_plan([p0, target], t0, [2.0])  # noqa: E731
    reach = _hand_towards(target, target + [0.25, 0, -0.1], 0.0, 1.5)
    log = []

    def hand(t, core):
        h = reach(t, core)
        if (t - T0) % 200_000_000 < 3 * DT:
            core.on_hand(_hand_msg(t, h), t)
            core.on_grasp(_fetch_grasp_msg(t, h + FETCH_OFFSET, task=None), t)
        return h

    events, diags, _ = run(core, "OHTR_screwdriver", "FO", plan_fn, _recording_tcp(hand, log), t_max_s=12)
    failed = [e for e in events if e["state"] == "failed"]
    assert failed and failed[0]["subtask"] == "FO", events
    assert "no grasp of what it holds came" in failed[0]["detail"], failed[0]
    assert not any(e["event"] == "close" for e in events)
    assert _over_the_palm(log) > 0.08


def test_another_tasks_plans_do_not_make_the_person_done(arm):
    """The person is done by the running task's plans only: a fetch's plan, ended, and the
    hand resting do not make a hand-over's person done before its own plans come (a
    scripted hand-over right after a fetch on one core took its pick-up's lift on to a
    hand resting 91 cm away)."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    p, o = HO_POINT, down_quat()
    core.on_plan(plan_message([T0 - 2_000_000_000, T0 - 1_000_000_000], [p, p], [o, o],
                              stamp_ns=T0 - 2_000_000_000, seq=1, task="OHTR_screwdriver"), T0)
    core.task = "OHTH_screwdriver"
    t = T0
    while t < T0 + core.cfg.release_hold_ns + 100_000_000:
        core.on_hand(_hand_msg(t, p), t)
        t += 30_000_000
    assert core.hand_resting(t) and not core.plans_stopped(t + core.cfg.plans_gone_ns)
    assert not core.person_done(t) and core.plan_left(t) == np.inf
    core.on_plan(plan_message([t - 1_000_000_000, t - 500_000_000], [p, p], [o, o],
                              stamp_ns=t - 1_000_000_000, seq=2, task="OHTH_screwdriver"), t)
    assert core.person_done(t)  # its own plan has ended, the hand rests


def test_fetch_whose_plans_stopped_coming_meets_the_resting_hand(arm):
    """Cell run OHTR_screwdriver seed 1: the plans stopped while the arm was on its way to
    the person's hand, the watchdog stopped it smoothly, and FO waited for a plan that never
    came.  Once the hand rests, holding the tool out, the arm goes over it on its own
    checked move, and takes the tool once its grasp is seen (here only then)."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    target = HO_POINT + [-0.02, 0.08, 0.02]
    calls = []

    def plan_fn(t0, p0):  # one plan, then none
        tt, pp, oo, g = _waypoint_plan([p0, target], t0, [3.0])
        calls.append(t0)
        return (tt, pp, oo, g) if len(calls) == 1 else (tt[:0], pp[:0], oo[:0], g)

    log = []
    hand = _recording_tcp(_seen_in_hand(_hand_towards(target, target + [0.25, 0, -0.1], 0.0, 2.0),
                                        after_ns=8_000_000_000), log)
    events, diags, _ = run(core, "OHTR_screwdriver", "FO", plan_fn, hand, t_max_s=25)
    assert any(d["code"] == "watchdog" for d in diags), diags
    assert _sequence(events) == ["FO", "PD", "CO-R"], ([(e["subtask"], e["event"]) for e in events], diags)
    met = next(e for e in events if e["event"] == "meet_hand" and e["subtask"] == "FO")
    take = next(e for e in events if e["event"] == "fetch_grasp")
    assert met["stamp_ns"] < T0 + 8_000_000_000 <= take["stamp_ns"]
    at_met = [p - h for t, p, h, *_ in log if met["stamp_ns"] + 1_000_000_000 <= t < take["stamp_ns"]]
    assert at_met and np.allclose(at_met[-1], [0.0, 0.0, core.cfg.fetch_approach_height], atol=0.02), at_met[-1]
    grasped = next(e for e in events if e["event"] == "grasped")
    assert grasped["subtask"] == "FO"
    assert _over_the_palm(log) > 0.06


def test_covering_PUO_OC_COR(arm):
    w, h = 0.14, 0.185
    box = obstacle_box(w, h)
    core = ExecutorCore(arm=arm, obstacle=box)
    off = np.asarray(CELL.covering_robot_offset)
    handle = CELL.covering_start + off
    core.on_grasp(_grasp_msg("cloth", handle, 0.024), T0)
    z_over = box.top_z + 0.09
    end = CELL.covering_end + off

    def plan_fn(t0, p0):
        pts = [p0, [end[0], -0.16, z_over], [end[0], 0.16, z_over], end]
        return _waypoint_plan(pts, t0, [2.0, 2.0, 2.0])

    def hand(t, core):  # the person's edge follows ours (tcp - offset), and ends at its end
        if core.subtask in ("OC", "CO-R"):
            return core.tcp_position - off
        return CELL.covering_start

    events, diags, _ = run(core, "OCWC", "OC", plan_fn, hand)
    assert _sequence(events) == ["PUO", "OC", "CO-R"], (events, diags)
    assert core.completed == ["OCWC"]


@pytest.mark.parametrize("hold", [True, False])
def test_a_held_cloth_keeps_the_orientation_it_was_grasped_with(arm, hold):
    """``hold_grasp_orientation``: the cloth's handle, grasped 45 deg from home (as the cell's
    grasp service finds it), is carried through the covering at that orientation although
    every plan point asks for the home one; without it the wrist turns to the plan's."""
    box = obstacle_box(0.14, 0.185)
    core = ExecutorCore(arm=arm, obstacle=box, config=replace(ExecutorConfig(), hold_grasp_orientation=hold))
    off = np.asarray(CELL.covering_robot_offset)
    grasped = down_quat(-np.pi / 4)
    core.on_grasp(_grasp_msg("cloth", CELL.covering_start + off, 0.024, grasped), T0)
    z_over = box.top_z + 0.09
    end = CELL.covering_end + off
    turned = []  # the TCP's angle from the grasp's orientation, during OC

    def plan_fn(t0, p0):  # every point at the home orientation (the predictor's GRIPPER_DOWN)
        return _waypoint_plan([p0, [end[0], -0.16, z_over], [end[0], 0.16, z_over], end], t0, [2.0, 2.0, 2.0])

    def hand(t, core):
        if core.subtask == "OC":
            turned.append(np.degrees(quat_angle(core._tcp_o, grasped)))
        if core.subtask in ("OC", "CO-R"):
            return core.tcp_position - off
        return CELL.covering_start

    events, diags, _ = run(core, "OCWC", "OC", plan_fn, hand)
    assert _sequence(events) == ["PUO", "OC", "CO-R"], (events, diags)
    assert len(turned) > 100 and turned[0] < 1.0
    if hold:
        assert max(turned) < 1.0, max(turned)
    else:
        assert abs(turned[-1] - 45.0) < 1.0, turned[-1]


def test_rejected_plan_nothing_moves_and_reported(arm):
    core = ExecutorCore(arm=arm, config=PLAIN_FO, obstacle=obstacle_box(0.14, 0.185))
    core.on_intent({"decided": "OHTR_screwdriver"}, T0)
    t = T0
    for _ in range(30):  # open the gripper, enter FO
        core.step(t)
        t += DT
    assert core.subtask == "FO"
    q0 = core.follower.q.copy()
    box = core.scene.obstacle
    # a plan straight through the obstacle box
    tt, pp, oo, _ = segment(core.tcp_position, [box.center[0], box.center[1], box.top_z - 0.05],
                            down_quat(), down_quat(), t, 3.0)
    v = core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=7, task="OHTR_screwdriver"), t)
    assert v is not None and not v.ok
    for k in range(100):
        if k % 10 == 9:  # the predictor goes on sending it (a plan every 100 ms), re-stamped
            dt = t - int(tt[0])
            again = core.on_plan(plan_message(tt + dt, pp, oo, stamp_ns=t, seq=8 + k, task="OHTR_screwdriver"), t)
            assert again is not None and again.reason == v.reason
        core.on_hand(_hand_msg(t, HO_POINT), t)
        core.step(t)
        t += DT
    np.testing.assert_allclose(core.follower.q, q0, atol=1e-9)
    diags = [m for k, m in core.drain() if k == "diagnostic"]
    assert any(d["code"] == "plan_rejected" and v.reason in d["message"] for d in diags)


def test_watchdog_stops_smoothly_and_resumes(arm):
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    core.on_intent({"decided": "OHTR_screwdriver"}, T0)
    t = T0
    for _ in range(30):
        core.step(t)
        t += DT
    target = HO_POINT
    tt, pp, oo, _ = segment(core.tcp_position, target, down_quat(), down_quat(), t, 3.0)
    assert core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=1, task="OHTR_screwdriver"), t).ok
    speeds = []
    for k in range(150):  # 1.5 s: one plan only, hand kept fresh -> plan goes stale at 0.5 s
        # the hand moves on (a resting one is the person done, the test after this one)
        core.on_hand(_hand_msg(t, target + [0.3, 0.05 * np.sin(0.3 * k), 0]), t)
        core.step(t)
        speeds.append(np.abs(core.follower.qd).max())
        t += DT
    assert core.mode == "paused" and core.follower.at_rest
    # smooth: speed changes by at most a_max * dt per step
    acc = np.abs(np.diff(speeds)) / (DT * 1e-9)
    assert acc.max() <= core.arm.limits.acceleration.max() + 1e-6
    diags = [m for k, m in core.drain() if k == "diagnostic"]
    assert any(d["code"] == "watchdog" and "plan" in d["message"] for d in diags)
    # a fresh plan resumes
    tt, pp, oo, _ = segment(core.tcp_position, target, down_quat(), down_quat(), t, 2.0)
    assert core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=2, task="OHTR_screwdriver"), t).ok
    core.step(t + DT)
    assert core.mode == "following"


def test_plans_that_stop_with_the_hand_at_rest_are_met_on_from_the_arms_course(arm):
    """Cell run OHTH_screw seed 1: HO took the last plan, whose timing ran on after the
    predictor had seen the motion end (it publishes nothing more then); the watchdog took
    the missing plans for a lost predictor, stopped the arm, and HO met the resting hand
    from rest 0.36 s later.  A fresh resting hand is the person done: the arm goes on to
    it from its course at its speed, without stopping, and stays on its reference."""
    core = ExecutorCore(arm=arm, config=PLAIN_FO, obstacle=obstacle_box(0.14, 0.185))
    core.on_intent({"decided": "OHTR_screwdriver"}, T0)  # FO follows the plans first
    t = T0
    for _ in range(30):
        core.step(t)
        t += DT
    hand = HO_POINT + [0.0, 0.05, 0.0]
    tt, pp, oo, _ = segment(core.tcp_position, HO_POINT + [0.0, -0.15, 0.05], down_quat(), down_quat(), t, 1.2)
    assert core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=1, task="OHTR_screwdriver"), t).ok
    events, diags, lags, moving, t_plan = [], [], [], [], t
    for _ in range(400):
        core.on_hand(_hand_msg(t, hand), t)
        if any(e["event"] == "meet_hand" for e in events):  # then the tool's grasp is seen
            core.on_grasp(_fetch_grasp_msg(t, hand + [0.0, 0.0, -0.01], orientation=down_quat()), t)
        core.step(t)
        if core.follower.traj is not None:
            ref, _ = core.follower.reference(t)
            lags.append((t, float(np.max(np.abs(ref - core.follower.q)))))
        moving.append((t, core.follower.at_rest, core.mode, core.tcp_position.copy()))
        for kind, m in core.drain():
            (events if kind == "task_status" else diags).append(m)
        t += DT
    assert not any(d["code"] == "watchdog" for d in diags), diags
    met = [e for e in events if e["event"] == "meet_hand"]
    assert len(met) == 1 and "plans stopped" in met[0]["detail"], [(e["event"], e.get("detail")) for e in events]
    at = met[0]["stamp_ns"]
    assert t_plan + core.cfg.plan_timeout_ns <= at < t_plan + core.cfg.plan_timeout_ns + 2 * DT
    close = next(e["stamp_ns"] for e in events if e["subtask"] == "FO" and e["event"] == "close")
    assert not any(rest or mode == "paused" for tt_, rest, mode, _ in moving
                   if t_plan + 100_000_000 < tt_ < close - 100_000_000)
    assert max(lag for tt_, lag in lags if at <= tt_ <= close) < 0.02
    tcp_close = next(p for tt_, _, _, p in moving if tt_ >= close)
    assert np.linalg.norm(tcp_close - hand) < core.cfg.release_distance


def test_a_handover_meeting_on_from_the_arms_course_tries_two_routes_in_its_step(arm, monkeypatch):
    """Replayed OHTH_screw seed 13 (seeds 10-19 on 9541df4): the plans stopped with the
    hand at rest, and the meeting on from the arm's course tried all 12 routes in one
    control step, none passing (295 ms; 347 ms live).  Every route refused here: the step
    that goes on from the course plans two, and the arm is moving then; the rest come
    from rest, one a step."""
    per_step = _own_moves_per_step(monkeypatch, refuse_meetings=True)
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    start = HO_POINT + [-0.10, -0.30, 0.10]
    core.follower.q = arm.ik(start, down_quat(), seed=core.follower.q).q.copy()
    core.step(T0 - DT)
    core.held_object = "screwdriver"
    core.task, core.subtask, core.subtask_index = "OHTH_screwdriver", "HO", 1
    core._begin_subtask(T0)
    hand = HO_POINT + [0.0, 0.05, 0.0]
    t = T0
    tt, pp, oo, _ = segment(core.tcp_position, HO_POINT + [0.0, -0.05, 0.08], down_quat(), down_quat(), t, 1.2)
    assert core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=1, task="OHTH_screwdriver", subtask="HO"), t).ok
    for _ in range(150):
        core.on_hand(_hand_msg(t, hand), t)
        core.step(t)
        core.drain()
        t += DT
    meetings = [(n, rest) for _, labels, rest in per_step if (n := labels.count("meet_hand"))]
    assert meetings and max(n for n, _ in meetings) == core.ON_COURSE_PRESENT_ROUTES == 2, meetings
    assert not next(rest for n, rest in meetings if n == 2)  # (on from the course: moving)
    assert all(n == 1 for n, _ in meetings[1:]), meetings


def test_protective_stop_latches(arm):
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    core.on_intent({"decided": "OHTH_screwdriver"}, T0)
    core.on_grasp(_grasp_msg("screwdriver", CELL.on_table(CELL.screwdriver_xy, 0.055), 0.03), T0)
    t = T0
    for _ in range(80):
        core.step(t)
        t += DT
    assert not core.follower.at_rest
    # the obstacle "moves" onto the arm: the live check latches a protective stop
    p = core.tcp_position
    core.on_obstacle({"detected": True, "center": [p[0], p[1], p[2] - 0.03], "size": [0.1, 0.1, 0.05]}, t)
    core.step(t)
    t += DT
    assert core.mode == "stopped"
    for _ in range(300):
        core.step(t)
        t += DT
    assert core.mode == "stopped" and core.follower.at_rest and core.task is None
    events = [m for k, m in core.drain() if k == "task_status"]
    assert events[-1]["state"] == "aborted"
    # never resumes by itself: an intent is refused until an operator reset
    core.on_intent({"decided": None}, t)
    core.on_intent({"decided": "OHTH_screw"}, t)
    assert core.task is None
    assert core.reset(t)
    assert core.mode == "idle"


def test_stale_plan_dropped_unsafe_plan_stops(arm):
    core = ExecutorCore(arm=arm, config=PLAIN_FO, obstacle=obstacle_box(0.14, 0.185))
    core.on_intent({"decided": "OHTR_screwdriver"}, T0)
    t = T0
    for _ in range(30):
        core.step(t)
        t += DT
    tt, pp, oo, _ = segment(core.tcp_position, HO_POINT, down_quat(), down_quat(), t, 3.0)
    assert core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=1, task="OHTR_screwdriver"), t).ok
    for _ in range(20):
        core.on_hand(_hand_msg(t, HO_POINT + [0.3, 0, 0]), t)
        core.step(t)
        t += DT
    # an outdated plan (stamped 2 s ago) is dropped; the accepted one goes on
    old = plan_message(tt, pp, oo, stamp_ns=t - 2_000_000_000, seq=2, task="OHTR_screwdriver")
    assert core.on_plan(old, t).reason == "stale"
    core.step(t)
    assert core.mode == "following" and not core.follower.stopping
    # a plan into the box stops the motion smoothly
    box = core.scene.obstacle
    tt2, pp2, oo2, _ = segment(core.tcp_position, [box.center[0], 0.0, box.top_z - 0.04],
                               down_quat(), down_quat(), t, 3.0)
    v = core.on_plan(plan_message(tt2, pp2, oo2, stamp_ns=t, seq=3, task="OHTR_screwdriver"), t)
    assert not v.ok and v.reason != "stale"
    assert core.mode == "paused" and core.follower.stopping


def test_a_plan_that_comes_while_the_arm_stops_for_the_watchdog_waits_until_it_is_at_rest(arm):
    """The plans went stale at speed (the watchdog's smooth stop); a plan that comes while
    the arm still decelerates is checked and started once it is at rest, on a move onto it
    from there: taken at once, the move from the moving arm (a joint path from rest) was
    not what the arm did, which ran on and came back up to 42 mm from the path checked."""
    from pickassist.executor_core.safety import sweep_samples

    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    t = _enter(core, "OHTR_screwdriver", "FO", T0)
    here = core.tcp_position
    tt, pp, oo, _ = segment(here, here + [0.25, 0.0, -0.05], down_quat(), down_quat(), t + 20_000_000, 1.0)
    assert core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=1, task="OHTR_screwdriver"), t).ok
    while not core.paused:  # no plan after it: stale after plan_timeout_ns, mid-way
        core.on_hand(_hand_msg(t, HO_POINT + [0.3, 0, 0]), t)
        core.step(t)
        t += DT
    assert core.follower.stopping and float(np.max(np.abs(core.follower.qd))) > 0.3
    here = core.tcp_position
    tt, pp, oo, _ = segment(here, here + [-0.30, 0.20, 0.10], down_quat(), down_quat(), t + 20_000_000, 1.5)
    assert core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=2, task="OHTR_screwdriver"), t) is None
    assert core.paused and core.follower.traj is None  # not taken while the arm moves
    for _ in range(100):
        core.on_hand(_hand_msg(t, HO_POINT + [0.3, 0, 0]), t)
        at_rest = core.follower.at_rest
        core.step(t)
        t += DT
        if not core.paused:
            break
    assert not core.paused and at_rest and core.follower.traj is not None
    checked = arm.tcp_positions(sweep_samples(arm, core.follower.traj.q, core.cfg.safety))
    off = []
    for _ in range(200):
        core.on_hand(_hand_msg(t, HO_POINT + [0.3, 0, 0]), t)
        core.step(t)
        t += DT
        off.append(float(np.min(np.linalg.norm(checked - core.tcp_position, axis=1))))
    assert not core.pstop.active and max(off) < 0.005, max(off)


def test_plans_of_another_task_or_subtask_are_not_followed(arm):
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    core.on_intent({"decided": "OHTR_screwdriver"}, T0)
    t = T0
    for _ in range(30):
        core.step(t)
        t += DT
    assert core.subtask == "FO"
    tt, pp, oo, _ = segment(core.tcp_position, HO_POINT, down_quat(), down_quat(), t, 3.0)
    assert core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=1, task="OCWC"), t) is None
    assert core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=2, task="OHTR_screwdriver",
                                     subtask="PD"), t) is None
    assert core.follower.traj is None or core.follower.done(t)
    assert core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=3, task="OHTR_screwdriver",
                                     subtask="FO"), t).ok


def _enter(core, task, subtask, t):
    core.on_intent({"decided": task}, t)
    while core.subtask != subtask or not core._stage().needs_plans:
        core.on_hand(_hand_msg(t, HO_POINT + [0.3, 0, 0]), t)
        core.step(t)
        t += DT
    return t


def test_first_plan_is_reached_on_a_checked_connecting_move(arm):
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    t = _enter(core, "OHTR_screwdriver", "FO", T0)
    # a plan that starts 15 cm away from the TCP, right now
    start = core.tcp_position + [0.15, 0.0, -0.05]
    tt, pp, oo, _ = segment(start, HO_POINT, down_quat(), down_quat(), t, 3.0)
    assert core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=1, task="OHTR_screwdriver"), t).ok
    traj = core.follower.traj
    np.testing.assert_allclose(traj.q[0], core.follower.q, atol=1e-9)  # starts where the arm is
    assert traj.times_ns[-1] > tt[-1]  # the plan was delayed by the connecting move
    speeds = []
    for _ in range(500):
        core.on_hand(_hand_msg(t, HO_POINT + [0.3, 0, 0]), t)
        core.step(t)
        speeds.append(np.abs(core.follower.qd))
        t += DT
    assert np.all(np.array(speeds) <= core.arm.limits.velocity + 1e-9)
    assert core.follower.lag < 0.05  # it tracked the checked path closely


def test_first_plan_behind_its_connecting_move_is_followed_without_a_blend(arm):
    """The first plan of a fetch, 15 cm from the arm at rest: the move to its start starts
    at rest where the arm is, so it is followed from its start (not blended in from the
    held reference, whose rising weight kept a covering's or a fetch's arm at rest for
    120-150 ms after the plan came, replayed cell runs): the arm leaves its rest by 0.01
    rad in the move's 20 ms delay plus its time-optimal acceleration from rest."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    t = _enter(core, "OHTR_screwdriver", "FO", T0)
    start = core.tcp_position + [0.15, 0.0, -0.05]
    tt, pp, oo, _ = segment(start, HO_POINT, down_quat(), down_quat(), t, 3.0)
    t_plan, q_rest = t, core.follower.q.copy()
    assert core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=1, task="OHTR_screwdriver"), t).ok
    traj = core.follower.traj
    # the time-optimal move from rest: 0.01 rad of its largest joint change in sqrt(2 d / a)
    dq = traj.q[-1] - q_rest
    j = int(np.argmax(np.abs(traj.q[min(len(traj.q) - 1, 40)] - q_rest)))
    a = core.cfg.limit_fraction * core.arm.limits.acceleration[j]
    bound_ns = 20_000_000 + int(np.sqrt(2 * 0.01 / a) * 1e9) + 2 * DT
    left = None
    while left is None and t < t_plan + 1_000_000_000:
        core.on_hand(_hand_msg(t, HO_POINT + [0.3, 0, 0]), t)
        core.step(t)
        assert core.follower.lag < 0.005  # on the checked move's own reference
        if np.max(np.abs(core.follower.q - q_rest)) > 0.01:
            left = t - t_plan
        t += DT
    assert left is not None and left <= bound_ns, (left, bound_ns, dq)


def _parked_beside_the_box(arm, box, depth):
    core = ExecutorCore(arm=arm, config=PLAIN_FO, obstacle=box)
    t = _enter(core, "OHTR_screwdriver", "FO", T0)
    side = [box.center[0], box.center[1] - 0.25, box.top_z - depth]
    r = arm.ik(side, down_quat(), seed=core.follower.q)
    assert r.ok
    core.follower.q = r.q.copy()
    core._kinematics()
    other = [box.center[0], box.center[1] + 0.25, box.top_z - depth]
    tt, pp, oo, _ = segment(other, np.array(other) + [0, 0.05, 0.1], down_quat(), down_quat(), t, 2.0)
    return core, t, plan_message(tt, pp, oo, stamp_ns=t, seq=1, task="OHTR_screwdriver")


def test_connecting_move_through_the_box_is_rejected(arm):
    box = obstacle_box(0.14, 0.185)
    # parked low on one side of the box, a plan starting low on the other: neither the
    # direct move nor one lifted by 6 or 12 cm first clears the box
    core, t, plan = _parked_beside_the_box(arm, box, 0.14)
    v = core.on_plan(plan, t)
    assert not v.ok and v.reason == "clearance" and "start" in v.details.get("segment", "")
    assert core.follower.traj is None


def test_connecting_move_lifts_first_when_the_direct_one_is_not_clear(arm):
    from pickassist.executor_core.safety import sweep_clearance

    box = obstacle_box(0.14, 0.185)
    core, t, plan = _parked_beside_the_box(arm, box, 0.0)
    q0 = core.follower.q.copy()
    # the direct joint-space move cuts through the box ...
    assert sweep_clearance(core.scene, np.array([q0, core.arm.ik(plan["positions"][0], down_quat(),
                                                                  seed=q0).q]), core.cfg.safety) is not None
    core.arm.set_joints(q0)
    v = core.on_plan(plan, t)
    assert v.ok
    diags = [m for k, m in core.drain() if k == "diagnostic"]
    assert any(d["code"] == "connect_lifted" for d in diags), diags
    # ... the route taken goes up first, and every step of it keeps the clearance
    traj = core.follower.traj
    z = [core.arm.fk(q)[0][2] for q in traj.q[:40]]
    assert max(z) > core.arm.fk(q0)[0][2] + 0.05
    assert sweep_clearance(core.scene, traj.q, core.cfg.safety) is None
    core.arm.set_joints(core.follower.q)


def test_outdated_plan_is_caught_up_when_the_subtask_starts(arm):
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    core.on_intent({"decided": "OHTR_screwdriver"}, T0)
    # the person was quick: the plan came and ended before FO began
    p0 = core.tcp_position
    tt, pp, oo, _ = segment(p0, HO_POINT, down_quat(), down_quat(), T0 - 3_000_000_000, 2.5)
    core.on_plan(plan_message(tt, pp, oo, stamp_ns=T0 - 3_000_000_000, seq=4, task="OHTR_screwdriver"), T0)
    t = T0
    core.on_hand(_hand_msg(t, HO_POINT), t)
    for _ in range(40):
        core.on_hand(_hand_msg(t, HO_POINT), t)
        core.step(t)
        t += DT
    assert core.subtask == "FO" and core.follower.traj is not None
    diags = [m for k, m in core.drain() if k == "diagnostic"]
    assert any(d["code"] == "plan_caught_up" for d in diags), diags
    for _ in range(600):
        core.on_hand(_hand_msg(t, HO_POINT), t)
        core.on_grasp(_fetch_grasp_msg(t, HO_POINT + FETCH_OFFSET), t)
        core.step(t)
        t += DT
        if core.subtask != "FO":
            break
    assert core.subtask == "PD"  # reached the hand, took the tool by its grasp
    assert core.held_object == "screwdriver"


def test_box_grown_around_the_arm_is_not_taken(arm):
    """The 07:01 cell run: with the arm at the handover point next to the box, env/obstacle
    merged the arm into the box (0.604 x 0.22 x 0.566 m, yaw 0.37, around the previous
    0.229 x 0.14 x 0.185 m box); the executor keeps the previous box and says so.  A box
    that moved onto the arm is taken (the protective-stop test covers what follows)."""
    old = {"detected": True, "center": [0.136, 0.0, 0.833], "size": [0.229, 0.14, 0.185], "yaw": 0.0, "seq": 1}
    grown = {"detected": True, "center": [0.167, 0.034, 1.023], "size": [0.604, 0.22, 0.566], "yaw": 0.37,
             "seq": 2}
    core = ExecutorCore(arm=arm)
    core.on_obstacle(old, T0)
    r = arm.ik(np.array([0.31, 0.13, 1.0]), down_quat(), seed=core.follower.q)
    assert r.ok
    core.follower.q = r.q.copy()
    core.on_obstacle(grown, T0 + DT)
    assert np.allclose(core.scene.obstacle.size, old["size"])
    diags = [m for k, m in core.drain() if k == "diagnostic"]
    assert [d["code"] for d in diags] == ["obstacle_self_overlap"]
    # final series, seed 2: confidence 0.502, shifted in y so that the previous box's side
    # sticks out of it, but its centre is inside - also the arm merged in
    merged = {"detected": True, "center": [0.101, 0.068, 1.022], "size": [0.462, 0.217, 0.563], "yaw": 0.02,
              "confidence": 0.502, "seq": 7}
    core.on_obstacle(merged, T0 + DT)
    assert np.allclose(core.scene.obstacle.size, old["size"])
    # a box grown around the previous one but clear of the arm is a measurement like any other
    bigger = dict(old, size=[0.30, 0.14, 0.185], center=[0.10, 0.0, 0.833], seq=4)
    core.on_obstacle(bigger, T0 + DT)
    assert np.allclose(core.scene.obstacle.size, bigger["size"])
    # the final-series run (seed 0): going home over the box, a 0.019 x 0.146 x 0.599 m slab
    # of confidence 0.156 around the arm - the arm itself - would have latched a protective stop
    p = arm.fk(r.q)[0]
    arm.set_joints(core.follower.q)
    slab = {"detected": True, "center": [p[0], p[1], p[2] + 0.05], "size": [0.019, 0.146, 0.599], "yaw": -0.16,
            "confidence": 0.156, "seq": 5}
    core.on_obstacle(slab, T0 + 2 * DT)
    assert np.allclose(core.scene.obstacle.size, bigger["size"])
    core.on_obstacle(dict(slab, confidence=0.9, seq=6), T0 + 2 * DT)  # a confident one is taken
    assert np.allclose(core.scene.obstacle.size, slab["size"])
    # a box somewhere else that is on the arm is taken
    core.on_obstacle({"detected": True, "center": [p[0], p[1], p[2] - 0.03], "size": [0.1, 0.1, 0.05], "seq": 3},
                     T0 + 2 * DT)
    assert np.allclose(core.scene.obstacle.size, [0.1, 0.1, 0.05])


def test_pick_keeps_the_grasp_it_approached(arm):
    """A grasp/pose computed while the arm occludes the object does not move the descent."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    g0 = CELL.on_table(CELL.screwdriver_xy, 0.055)
    core.on_grasp(_grasp_msg("screwdriver", g0, 0.03), T0)
    core.on_intent({"decided": "OHTH_screwdriver"}, T0)
    t = T0
    moved_at = None
    while core.subtask == "PUO" and t < T0 + 20_000_000_000:
        core.step(t)
        if moved_at is None and not core.follower.at_rest:
            moved_at = t
            # the arm is over the screwdriver now: a worse, shifted candidate arrives
            core.on_grasp(_grasp_msg("screwdriver", g0 + [0.12, 0.0, -0.01], 0.011), t)
        t += DT
    assert core.held_object == "screwdriver"
    # moves at once, opening meanwhile (opening first took 0.35 s)
    assert moved_at is not None and moved_at - T0 < 200_000_000
    assert np.linalg.norm(core.tcp_position - (g0 + [0, 0, core.cfg.lift_height])) < 0.01


def test_prepared_cloth_is_held_before_the_task_and_its_PUO_is_done(arm):
    """--prepare cloth: the robot takes its edge of the cloth as soon as grasp/pose shows it;
    an OCWC intent that comes meanwhile starts afterwards, its PUO done at once."""
    from dataclasses import replace

    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185),
                        config=replace(ExecutorCore(arm=arm).cfg, prepare="cloth"))
    handle = CELL.on_table(CELL.covering_start[:2] + np.asarray(CELL.covering_robot_offset)[:2], 0.04)
    t = T0
    core.step(t)
    assert core.task is None  # nothing to prepare without a grasp
    core.on_grasp(_grasp_msg("cloth", handle, 0.024), t)
    events = []
    while t < T0 + 15_000_000_000:
        core.step(t)
        if t == T0 + 500_000_000:
            core.on_intent({"decided": "OCWC"}, t)
        events += [m for k, m in core.drain() if k == "task_status"]
        if core.subtask == "OC":
            break
        t += DT
    assert core.held_object == "cloth" and core.task == "OCWC" and core.subtask == "OC"
    assert np.linalg.norm(core.tcp_position - (handle + [0, 0, core.cfg.prepare_lift])) < 0.01
    seq = [(e["task"], e["subtask"], e["state"], e["event"]) for e in events]
    assert ("prepare_cloth", "PUO", "done", "done") in seq
    assert ("OCWC", "PUO", "running", "holding") in seq
    assert seq.index(("prepare_cloth", "PUO", "done", "done")) < seq.index(("OCWC", "PUO", "running", "started"))
    assert core.completed == []


def test_too_fast_plan_is_followed_slower_on_its_path(arm):
    """A plan over the joint acceleration limit is slowed (times stretched about now) until
    it passes every check; one that cannot pass however slow is still rejected."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    core.task, core.subtask = "OHTH_screwdriver", "HO"
    core._stages, core._stage_i = core._stages_for("OHTH_screwdriver", "HO"), 0
    core._stages[0].start(core, T0)
    p0 = core.tcp_position
    goal = p0 + [0.25, 0.15, -0.05]
    t, p, o, _ = segment(p0, goal, down_quat(), down_quat(), T0, 1.0, dt_s=0.05)
    msg = plan_message(t, p, o, stamp_ns=T0, seq=1, task="OHTH_screwdriver", subtask="HO")
    assert check_plan(msg, core.follower.q, core.scene, T0, core.cfg.safety).reason == "acceleration"
    v = core.on_plan(msg, T0)
    assert v.ok and v.times_ns[-1] - T0 >= 1.25e9  # 1.5 times slower (1.1 and 1.25 too fast)
    diags = [m for k, m in core.drain() if k == "diagnostic"]
    assert any(d["code"] == "plan_slowed" for d in diags)
    # through the box: no slowing makes it acceptable
    core2 = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    core2.task, core2.subtask = "OHTH_screwdriver", "HO"
    core2._stages, core2._stage_i = core2._stages_for("OHTH_screwdriver", "HO"), 0
    core2._stages[0].start(core2, T0)
    box = obstacle_box(0.14, 0.185)
    t, p, o, _ = segment(p0, box.center + [0, 0, 0.02], down_quat(), down_quat(), T0, 0.2, dt_s=0.05)
    v = core2.on_plan(plan_message(t, p, o, stamp_ns=T0, seq=1, task="OHTH_screwdriver", subtask="HO"), T0)
    assert not v.ok


def test_handover_meets_a_hand_that_rests_off_the_predicted_end(arm):
    """Final series, seed 4: the hand-over plan ended 5.3 cm from where the hand rested, and
    the release rule (5 cm) waited in vain; CO-R now brings the object to the hand."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    r = arm.ik(np.array([0.264, 0.122, 0.979]), down_quat(), seed=core.follower.q)
    assert r.ok
    core.follower.q = r.q.copy()
    core.step(T0 - DT)
    core.held_object = "screwdriver"
    core.task, core.subtask, core.subtask_index = "OHTH_screwdriver", "CO-R", 2
    core._stages, core._stage_i = core._stages_for("OHTH_screwdriver", "CO-R"), 0
    hand = np.array([0.28, 0.071, 0.976])
    t = T0
    core.on_hand(_hand_msg(t, hand), t)
    core._stages[0].start(core, t)
    released_at = None
    while t < T0 + 10_000_000_000 and released_at is None:
        if (t // DT) % 3 == 0:
            core.on_hand(_hand_msg(t, hand), t)
        core.step(t)
        if core.held_object is None:
            released_at = t
        t += DT
    assert released_at is not None
    assert np.linalg.norm(core.tcp_position - (hand + PRESENTED)) < core.cfg.present_release_distance


def test_a_late_control_step_is_made_up_in_sub_steps(arm):
    """A control call 0.4 s late (the process was not scheduled) moves the arm as the
    100 Hz loop would have, and is reported, instead of one 0.4 s integration step."""
    def follow(core):
        t = _enter(core, "OHTR_screwdriver", "FO", T0)
        start = core.tcp_position
        tt, pp, oo, _ = segment(start, start + [0.2, 0.0, 0.1], down_quat(), down_quat(), t + 20_000_000, 1.5)
        assert core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=1, task="OHTR_screwdriver"), t).ok
        return t

    steady = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    late = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    t1, t2 = follow(steady), follow(late)
    assert t1 == t2
    for k in range(1, 41):
        steady.on_hand(_hand_msg(t1 + k * DT, HO_POINT + [0.3, 0, 0]), t1 + k * DT)
        steady.step(t1 + k * DT)
    late.on_hand(_hand_msg(t2 + 40 * DT, HO_POINT + [0.3, 0, 0]), t2 + 40 * DT)
    late.step(t2 + 40 * DT)
    moved = np.max(np.abs(steady.follower.q - late.follower.q))
    assert np.max(np.abs(steady.follower.qd)) > 0.1  # mid-motion, so the comparison means something
    assert moved < 0.02, moved  # sub-steps of 20 ms against steps of 10 ms
    diags = [m for k, m in late.drain() if k == "diagnostic"]
    assert any(d["code"] == "control_late" and "made up in sub-steps" in d["message"] for d in diags), [(d["code"], d["message"]) for d in diags]


def test_slowed_plan_is_finished_after_the_plans_stop_at_its_own_end(arm):
    """A plan too fast for the joint limits is followed slowed down, so it outlasts the
    person's predicted motion; once its own (unslowed) end has passed, no newer plan is
    coming and the watchdog keeps watching the hand only."""
    core = ExecutorCore(arm=arm, config=PLAIN_FO, obstacle=obstacle_box(0.14, 0.185))
    t = _enter(core, "OHTR_screwdriver", "FO", T0)
    target = HO_POINT
    tt, pp, oo, _ = segment(core.tcp_position, target, down_quat(), down_quat(), t, 0.8)
    v = core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=1, task="OHTR_screwdriver"), t)
    assert v.ok and v.times_ns[-1] > tt[-1] + 100_000_000  # slowed
    diags = [m for k, m in core.drain() if k == "diagnostic"]
    assert any(d["code"] == "plan_slowed" for d in diags), diags
    for k in range(300):  # the same plan re-sent every 100 ms until its own end, then none
        if k % 10 == 9 and t < tt[-1]:
            core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=2 + k, task="OHTR_screwdriver"), t)
        core.on_hand(_hand_msg(t, target + [0.3, 0, 0]), t)
        core.step(t)
        t += DT
    diags = [m for k, m in core.drain() if k == "diagnostic"]
    assert not any(d["code"] == "watchdog" for d in diags), diags
    assert np.linalg.norm(core.tcp_position - target) < 0.005


def test_blend_into_a_plan_across_the_box_is_rejected_and_the_old_plan_goes_on(arm):
    """Both plans are clear on their own; the arm's real motion from one into the other
    (the follower's blend, simulated) would cross the box: the newer plan is rejected and
    the arm stays on the plan it follows."""
    box = obstacle_box(0.14, 0.185)
    core, t, _ = _parked_beside_the_box(arm, box, 0.0)
    here = core.tcp_position
    tt, pp, oo, _ = segment(here, here + [0.0, -0.05, 0.15], down_quat(), down_quat(), t + 20_000_000, 2.0)
    assert core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=1, task="OHTR_screwdriver"), t).ok
    followed = core.follower.traj
    for _ in range(20):
        core.on_hand(_hand_msg(t, HO_POINT + [0.3, 0, 0]), t)
        core.step(t)
        t += DT
    # 4 cm below the box's top on its far side: the way over passes within 11-12 mm of it
    # whether the newer plan is taken now or up to 100 ms later (at the top: 14 mm now, and
    # clear 60 ms later, the arm risen further on the plan it follows)
    other = np.array([box.center[0], box.center[1] + 0.25, box.top_z - 0.04])
    tt, pp, oo, _ = segment(other, other + [0.0, 0.05, 0.15], down_quat(), down_quat(), t, 1.5)
    plan = plan_message(tt, pp, oo, stamp_ns=t, seq=2, task="OHTR_screwdriver")
    assert check_plan(plan, core.arm.ik(other, down_quat(), seed=core.follower.q).q, core.scene, t).ok
    core.arm.set_joints(core.follower.q)
    assert core.on_plan(plan, t).ok  # on its own; the motion into it is checked from now on
    due = t + core.cfg.blend_check_ns
    while t <= due:
        core.step(t)
        t += DT
    v = core.last_verdict
    assert not v.ok and v.reason == "clearance" and v.details["segment"] == "blend into this plan", v
    assert core.follower.traj is followed and core.mode == "following"


def _following_towards_the_box_side(arm, box):
    """Fetching, the arm 0.2 s into a plan that ends 5 cm from the box's side towards the
    robot, 4 cm below its top (clear of it)."""
    core = ExecutorCore(arm=arm, config=PLAIN_FO, obstacle=box)
    t = _enter(core, "OHTR_screwdriver", "FO", T0)
    face = box.center[0] - box.size[0] / 2
    start = np.array([face - 0.20, box.center[1] - 0.10, box.top_z - 0.04])
    end = np.array([face - 0.05, box.center[1] + 0.05, box.top_z - 0.04])
    core.follower.q = arm.ik(start, down_quat(), seed=core.follower.q).q.copy()
    core._kinematics()
    tt, pp, oo, _ = segment(start, end, down_quat(), down_quat(), t + 20_000_000, 2.0)
    assert core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=1, task="OHTR_screwdriver"), t).ok
    for _ in range(20):
        core.on_hand(_hand_msg(t, HO_POINT + [0.3, 0, 0]), t)
        core.step(t)
        t += DT
    assert core.mode == "following" and not core.follower.at_rest
    return core, t


def _grown(box, dx, seq=2):
    """The box measured ``|dx|`` longer in x, on the robot's side (dx < 0) or the far one."""
    return _box_msg([box.center[0] + dx / 2, box.center[1], box.center[2]],
                    [box.size[0] + abs(dx), box.size[1], box.size[2]], seq)


def test_a_new_box_the_followed_motion_would_come_too_near_stops_the_arm_smoothly(arm):
    """A box measured 4 cm longer towards the arm while it follows a plan checked against
    the old one: the rest of the motion would come within the margin of the new box, so
    the arm stops smoothly at once (no protective stop, the task goes on) and follows the
    next plan that is clear of the new box."""
    box = obstacle_box(0.14, 0.185)
    core, t = _following_towards_the_box_side(arm, box)
    core.on_obstacle(_grown(box, -0.04), t)
    assert core.scene.obstacle.size[0] == pytest.approx(box.size[0] + 0.04)  # taken
    assert core.paused and core.follower.stopping
    diags = [m for k, m in core.drain() if k == "diagnostic"]
    assert any(d["code"] == "stopped_for_obstacle" and "obstacle" in d["message"] for d in diags), diags
    while not core.follower.at_rest:
        core.on_hand(_hand_msg(t, HO_POINT + [0.3, 0, 0]), t)
        core.step(t)
        t += DT
    assert not core.pstop.active and core.task == "OHTR_screwdriver" and core.subtask == "FO"
    here = core.tcp_position
    tt, pp, oo, _ = segment(here, here + [0.0, -0.05, 0.08], down_quat(), down_quat(), t, 2.0)
    assert core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=3, task="OHTR_screwdriver"), t).ok
    assert core.mode == "following" and not core.paused


def test_a_new_box_clear_of_the_followed_motion_changes_nothing(arm):
    """The same box measured 4 cm longer on its far side: the motion stays clear of it and
    goes on as it was."""
    box = obstacle_box(0.14, 0.185)
    core, t = _following_towards_the_box_side(arm, box)
    followed = core.follower.traj
    core.on_obstacle(_grown(box, +0.04), t)
    assert core.scene.obstacle.size[0] == pytest.approx(box.size[0] + 0.04)
    assert not core.paused and not core.follower.stopping and core.follower.traj is followed
    assert not any(m["code"] == "stopped_for_obstacle" for k, m in core.drain() if k == "diagnostic")


def _approaching_the_screwdriver(arm):
    """A hand-over's pick-up 0.25 s into its approach (the executor's own move)."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    tool = CELL.on_table(CELL.screwdriver_xy, 0.055)
    core.on_grasp(_grasp_msg("screwdriver", tool, 0.030), T0)
    core.on_intent({"decided": "OHTH_screwdriver"}, T0)
    t = T0
    for _ in range(25):
        core.step(t)
        t += DT
    assert core.subtask == "PUO" and not core.follower.at_rest
    return core, tool, t


def _box_msg(center, size, seq):
    return {"detected": True, "center": [float(v) for v in center], "size": [float(v) for v in size],
            "confidence": 1.0, "seq": seq}


@pytest.mark.parametrize("moved_back", [True, False])
def test_a_new_box_in_the_way_of_an_own_move_stops_it_and_the_move_goes_on_checked_against_it(arm, moved_back):
    """A box comes down over the screwdriver while the arm approaches it (the pick-up is
    the executor's own move, checked against the box before): the arm stops smoothly at
    once, with no protective stop, instead of going on into it; at rest the approach is
    planned again against the box in use.  The box moved back off the tool: the pick-up
    goes on and grasps the tool.  The box still there: the approach is refused and PUO
    fails, saying why."""
    core, tool, t = _approaching_the_screwdriver(arm)
    old = core.scene.obstacle
    core.on_obstacle(_box_msg(tool + [0.0, 0.0, 0.04], [0.12, 0.12, 0.2], seq=2), t)
    assert core.scene.obstacle is not old and core.follower.stopping
    diags = [m for k, m in core.drain() if k == "diagnostic"]
    assert any(d["code"] == "stopped_for_obstacle" and "approach move" in d["message"] for d in diags), diags
    if moved_back:
        core.on_obstacle(_box_msg(old.center, old.size, seq=3), t)
        assert np.allclose(core.scene.obstacle.center, old.center)
    events = []
    for _ in range(600):
        core.step(t)
        t += DT
        events += [m for k, m in core.drain() if k == "task_status"]
        if core.held_object is not None or core.task is None:
            break
    assert not core.pstop.active, core.pstop.reason
    if moved_back:
        assert core.held_object == "screwdriver" and core.subtask == "PUO", [e["event"] for e in events]
    else:
        failed = [e for e in events if e["state"] == "failed"]
        assert core.task is None and failed and failed[0]["subtask"] == "PUO"
        assert "approach" in failed[0]["detail"] and "clearance" in failed[0]["detail"], failed[0]["detail"]


@pytest.mark.parametrize("steps", [0, 1, 2])
def test_a_new_box_in_the_way_of_an_own_move_just_started_from_rest_stops_it(arm, steps):
    """The box comes in the approach's first control steps, the arm still under the
    follower's rest speed (the move's reference starts 20 ms ahead): the motion it is about
    to make is re-checked all the same, and it stops instead of driving into the box
    (33.5 mm inside it, the protective stop latched, when at rest meant going nowhere)."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    tool = CELL.on_table(CELL.screwdriver_xy, 0.055)
    core.on_grasp(_grasp_msg("screwdriver", tool, 0.030), T0)
    core.on_intent({"decided": "OHTH_screwdriver"}, T0)
    t = T0
    for _ in range(steps + 1):
        core.step(t)
        t += DT
    assert core.subtask == "PUO" and core.follower.at_rest and core.follower.traj is not None
    core.on_obstacle(_box_msg(tool + [0.0, 0.0, 0.04], [0.12, 0.12, 0.2], seq=2), t)
    diags = [m for k, m in core.drain() if k == "diagnostic"]
    assert any(d["code"] == "stopped_for_obstacle" and "approach move" in d["message"] for d in diags), diags
    least = np.inf
    for _ in range(300):
        core.step(t)
        t += DT
        least = min(least, core.scene.clearances(core.follower.q, core.cfg.safety)["obstacle"][0])
        if core.task is None:
            break
    assert not core.pstop.active, core.pstop.reason
    assert core.task is None and least > core.cfg.live_min_clearance  # refused from rest: PUO failed


def test_a_new_box_drops_a_pending_blend_check_with_the_arm_at_rest(arm):
    """A newer plan's blend check finished against the old box while the arm rests at the
    end of the plan it followed; a box then comes on the new plan's path: the plan waiting
    for its check is dropped (it was checked against the old box), not taken into the box."""
    core = ExecutorCore(arm=arm, config=PLAIN_FO, obstacle=obstacle_box(0.14, 0.185))
    t = _enter(core, "OHTR_screwdriver", "FO", T0)
    here = core.tcp_position
    tt, pp, oo, _ = segment(here, here + [0.0, 0.0, 0.001], down_quat(), down_quat(), t, 3.0)
    assert core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=1, task="OHTR_screwdriver"), t).ok
    for _ in range(30):
        core.on_hand(_hand_msg(t, HO_POINT + [0.3, 0, 0]), t)
        core.step(t)
        t += DT
    here = core.tcp_position
    goal = here + [0.20, 0.0, -0.10]
    tt, pp, oo, _ = segment(here, goal, down_quat(), down_quat(), t + 40_000_000, 1.2)
    assert core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=2, task="OHTR_screwdriver"), t).ok
    while core._blend is not None and not core._blend[0].finished:
        core.on_hand(_hand_msg(t, HO_POINT + [0.3, 0, 0]), t)
        core.step(t)
        t += DT
    assert core._blend is not None and core._blend[0].finished and core._blend[0].verdict is None
    assert core.follower.at_rest
    core.on_obstacle(_box_msg((here + goal) / 2, [0.08, 0.08, 0.08], seq=2), t)
    assert core._blend is None and core._blend_next is None
    least = np.inf
    for _ in range(100):
        core.on_hand(_hand_msg(t, HO_POINT + [0.3, 0, 0]), t)
        core.step(t)
        t += DT
        least = min(least, core.scene.clearances(core.follower.q, core.cfg.safety)["obstacle"][0])
    assert not core.pstop.active, core.pstop.reason
    assert least > core.cfg.safety.min_clearance


def test_handover_with_no_acceptable_plan_meets_the_resting_hand(arm):
    """Every plan/robot of the hand-over is rejected (here: out of the workspace); once the
    person's hand rests at the hand-over point the executor brings the tool to it on its
    own checked move, and CO-R releases there."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    core.on_grasp(_grasp_msg("screwdriver", CELL.on_table(CELL.screwdriver_xy, 0.055), 0.030), T0)
    too_high = HO_POINT + [0.0, 0.0, 0.9]
    plan_fn = lambda t0, p0: _waypoint_plan([p0, too_high], t0, [2.0])  # noqa: E731
    hand = _hand_towards(HO_POINT, CELL.on_table(CELL.hand_rest_xy, 0.03), 1.0, 1.5)
    events, diags, sim_s = run(core, "OHTH_screwdriver", "HO", plan_fn, hand)
    assert _sequence(events) == ["PUO", "HO", "CO-R"], ([(e["subtask"], e["event"]) for e in events], diags)
    assert any(d["code"] == "plan_rejected" and "workspace" in d["message"] for d in diags)
    assert any(e["event"] == "meet_hand" and e["subtask"] == "HO" for e in events)
    # plans kept coming (each rejected): the hand was met only after meet_after_ns
    ho_start = next(e["stamp_ns"] for e in events if e["subtask"] == "HO" and e["event"] == "started")
    met = next(e["stamp_ns"] for e in events if e["subtask"] == "HO" and e["event"] == "meet_hand")
    assert met - ho_start >= core.cfg.meet_after_ns
    rel = next(e for e in events if e["event"] == "released")
    assert rel["subtask"] == "CO-R"


def _plans_out_of_reach_until(core, task, hand, plans_s, plan_s, t_max_s, dt_ns=DT):
    """Run ``task`` from its intent: task-level plans out of HO's reach (``plan_s`` long)
    every 100 ms for the person's first ``plans_s``, the ``hand`` sampled every 30 ms;
    (status events, diags) once it has completed or after ``t_max_s``.  ``dt_ns``: the
    control steps' interval (over ``max_step_ns``: each made up in sub-steps)."""
    core.on_intent({"decided": task}, T0)
    too_high = HO_POINT + [0.0, 0.0, 0.9]  # out of the workspace: HO cannot take it
    events, diags, t, seq = [], [], T0, 0
    while t < T0 + int(t_max_s * 1e9) and not (core.completed and core.task is None):
        core.step(t)
        if t < T0 + int(plans_s * 1e9) and (t // DT) % 10 == 0:  # the person's reach: plans come
            seq += 1
            tt, pp, oo, _ = _waypoint_plan([core.tcp_position, too_high], t, [plan_s])
            core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=seq, task=task), t)
        if (t // DT) % 3 == 0 or dt_ns >= 3 * DT:
            core.on_hand(_hand_msg(t, hand(t, core)), t)
        for kind, msg in core.drain():
            (events if kind == "task_status" else diags).append(msg)
        t += dt_ns
    return events, diags


def test_handover_after_the_plans_stopped_meets_the_resting_hand_at_once(arm, lift_stops):
    """Cell runs: the person's reach (1.1-1.6 s) was over, and the predictor's plans with
    it, 2-3 s before the pick-up ended; HO then waited ``meet_after_ns`` (1.5 s) for a plan
    that could not come.  With the newest plan older than ``plans_gone_ns`` the resting
    hand is met as soon as HO finds no acceptable plan; with plans still coming (the test
    above) it waits as before."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    core.on_grasp(_grasp_msg("screwdriver", CELL.on_table(CELL.screwdriver_xy, 0.055), 0.030), T0)
    hand = _hand_towards(HO_POINT, CELL.on_table(CELL.hand_rest_xy, 0.03), 0.0, 1.5)
    events, _ = _plans_out_of_reach_until(core, "OHTH_screwdriver", hand, 1.5, 2.0, 20.0)
    assert _sequence(events) == ["PUO", "HO", "CO-R"], [(e["subtask"], e["event"]) for e in events]
    ho_start = next(e["stamp_ns"] for e in events if e["subtask"] == "HO" and e["event"] == "started")
    met = next(e["stamp_ns"] for e in events if e["subtask"] == "HO" and e["event"] == "meet_hand")
    # the pick-up outlasted the plans (the last at 1.5 s) by more than plans_gone_ns
    assert ho_start > T0 + 1_500_000_000 + core.cfg.plans_gone_ns
    assert met - ho_start < 200_000_000  # at once, not meet_after_ns (1.5 s) later


@pytest.mark.parametrize("detour_s", [3.0, None])
def test_an_outdated_plan_is_caught_up_or_the_hand_met_whichever_is_sooner(arm, lift_stops, detour_s):
    """The person's reach was over before the pick-up: HO starts with the newest plan
    ended (caught up, re-timed from now) and the hand resting at its end.  A plan with a
    long detour over the box (``detour_s`` per leg) would be caught up later than a move
    straight to the hand, which is taken instead; a short one, from where the pick-up ends
    half the way to the hand, is caught up as before and CO-R meets the hand from its end
    (``None``: a plan all the way to a hand 52 cm off, as this test had before the moves
    were time-optimal, is now slower caught up, 2.2 s, than met directly, 1.5 s)."""
    tool = CELL.on_table(CELL.screwdriver_xy, 0.055)  # _handover_run's screwdriver
    over_box = np.array([0.0, 0.1, obstacle_box(0.14, 0.185).top_z + 0.2])
    lifted = tool + [0.0, 0.0, ExecutorConfig().lift_height]  # where the pick-up ends
    # the detour's hand rests at the hand-over point; the short plan goes half the way to
    # a hand 14 cm from the lift (CO-R meets it from there)
    rest = HO_POINT if detour_s else lifted + [0.14, 0.0, 0.0]
    points, legs = ([HO_POINT + [0.1, -0.2, 0.05], over_box, HO_POINT], [detour_s, detour_s]) \
        if detour_s else ([lifted, (lifted + rest) / 2.0], [0.6])
    events, diags, _, core = _handover_run(  # the reach: plans come for 1 s, then none
        arm, lambda t, core: t < T0 + 1_000_000_000, lambda t, core: _waypoint_plan(points, t, legs),
        rest=rest, t_max_s=20.0)
    assert _sequence(events) == ["PUO", "HO", "CO-R"], [(e["subtask"], e["event"]) for e in events]
    assert any(d["code"] == "plan_caught_up" for d in diags), diags
    ho = [e for e in events if e["subtask"] == "HO"]
    met = [e for e in ho if e["event"] == "meet_hand"]
    if detour_s:
        assert len(met) == 1 and met[0]["stamp_ns"] == ho[0]["stamp_ns"], ho  # at once
        done_in = float(met[0]["detail"].split("done ")[1].split(" s")[0])
        caught_in = float(met[0]["detail"].split("caught up ")[1].split(" s")[0])
        assert done_in < caught_in
        assert (ho[-1]["stamp_ns"] - ho[0]["stamp_ns"]) / 1e9 < caught_in
    else:
        assert not met, [e.get("detail") for e in ho]  # the caught-up plan was followed
        # to its end, half way to the hand, and CO-R met the hand from there
        assert any(e["subtask"] == "CO-R" and e["event"] == "meet_hand" for e in events), events


def test_a_meeting_move_stopped_by_the_watchdog_is_not_taken_for_done(arm):
    """Cell run OCWC seed 0 (a starved camera: hand samples 130-340 ms apart, up to 360 ms
    old): the watchdog stopped the move to the resting hand, and the subtask counted as done
    with the arm still far away, so CO-R waited for good.  Here the hand samples stop for
    0.7 s just after the meeting move started: it is stopped, the hand is met again once
    it is seen again, HO ends there and the tool is released."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    core.on_grasp(_grasp_msg("screwdriver", CELL.on_table(CELL.screwdriver_xy, 0.055), 0.030), T0)
    hand = _hand_towards(HO_POINT, CELL.on_table(CELL.hand_rest_xy, 0.03), 0.0, 1.5)
    core.on_intent({"decided": "OHTH_screwdriver"}, T0)
    too_high = HO_POINT + [0.0, 0.0, 0.9]
    events, diags, t, seq, dropout, tcp_at_ho_end = [], [], T0, 0, None, None
    while t < T0 + 25_000_000_000 and not (core.completed and core.task is None):
        core.step(t)
        if t < T0 + 1_500_000_000 and (t // DT) % 10 == 0:
            seq += 1
            tt, pp, oo, _ = _waypoint_plan([core.tcp_position, too_high], t, [2.0])
            core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=seq, task="OHTH_screwdriver"), t)
        blind = dropout is not None and dropout <= t < dropout + 700_000_000
        if (t // DT) % 3 == 0 and not blind:
            core.on_hand(_hand_msg(t, hand(t, core)), t)
        for kind, m in core.drain():
            (events if kind == "task_status" else diags).append(m)
            if kind == "task_status" and m["event"] == "meet_hand" and dropout is None:
                dropout = t + 100_000_000  # the camera starves just after the move starts
            if kind == "task_status" and m["subtask"] == "HO" and m["state"] == "done":
                tcp_at_ho_end = core.tcp_position.copy()
        t += DT
    ev = [(e["subtask"], e["event"]) for e in events]
    assert any(d["code"] == "watchdog" for d in diags), diags
    # HO ended with the tool at the hand (CO-R's release distance), not where it was stopped
    assert tcp_at_ho_end is not None and np.linalg.norm(tcp_at_ho_end - (HO_POINT + PRESENTED)) < core.cfg.present_release_distance
    i = ev.index(("HO", "meet_interrupted"))
    assert ("HO", "meet_hand") in ev[i:]  # met again
    assert _sequence(events) == ["PUO", "HO", "CO-R"], ev
    released = next(e for e in events if e["event"] == "released")
    assert released["subtask"] == "CO-R"


def test_a_hand_resting_beside_the_box_is_met_from_its_side_away_from_the_box(arm):
    """The direct approach to a hand 7 cm from the box's corner brings the fingers inside
    the 2 cm margin (rejected, reported); the meeting point beside the hand, away from the
    box, passes, and the hand-over completes."""
    hand_end = np.array([0.31, -0.09, 0.955])
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    core.on_grasp(_grasp_msg("screw_box", CELL.on_table(CELL.screw_box_xy, 0.045), 0.060), T0)
    too_high = HO_POINT + [0.0, 0.0, 0.9]
    plan_fn = lambda t0, p0: _waypoint_plan([p0, too_high], t0, [2.0])  # noqa: E731
    hand = _hand_towards(hand_end, CELL.on_table(CELL.hand_rest_xy, 0.03), 1.0, 1.5)
    events, diags, _ = run(core, "OHTH_screw", "HO", plan_fn, hand, t_max_s=25)
    assert _sequence(events) == ["PUO", "HO", "CO-R"], diags
    rejected = [d for d in diags if d["message"].startswith("meet_hand: plan rejected: clearance")]
    assert len(rejected) == 1, rejected
    released = next(e for e in events if e["event"] == "released")
    assert released["subtask"] == "CO-R"


def _hand_over_at_the_box_corner(arm, cfg=None, seen=False, core_out=None, below=0.0):
    """OHTH_screw with the person's hand resting at the box's corner (cell run OHTH_screw
    seed 3: 6 mm past its +x face, 14 mm beside it, 1.7 cm below its top; ``below``: this
    much lower) and plans that never reach it: (events, diags).  ``seen``: the grasp comes
    with the screw box's extent (held, it is checked)."""
    hand_end = np.array([0.256, -0.084, 0.918 - below])
    core = ExecutorCore(arm=arm, config=cfg, obstacle=obstacle_box(0.14, 0.185))
    if core_out is not None:
        core_out.append(core)
    core.on_grasp(_grasp_msg("screw_box", CELL.on_table(CELL.screw_box_xy, 0.045), 0.060,
                             extent=SCREW_BOX_SEEN if seen else None), T0)
    too_high = HO_POINT + [0.0, 0.0, 0.9]
    plan_fn = lambda t0, p0: _waypoint_plan([p0, too_high], t0, [2.0])  # noqa: E731
    hand = _hand_towards(hand_end, CELL.on_table(CELL.hand_rest_xy, 0.03), 1.0, 1.5)
    events, diags, _ = run(core, "OHTH_screw", "HO", plan_fn, hand, t_max_s=25)
    return events, diags


def test_a_hand_at_the_box_corner_is_met_over_its_palm(arm, monkeypatch):
    """Every straight approach from the screw box's place to a hand at the box's corner
    passed low over the corner, and the meeting move rose over it first; the point over the
    palm is 3.8 cm over the box's top, and the move there keeps the margin of the box and
    of the hand.  The tool is let go over the palm."""
    released = []
    real_step = ExecutorCore.step

    def step(self, now):
        held = self.held_object
        real_step(self, now)
        if held is not None and self.held_object is None:
            released.append((self.tcp_position.copy(), self.hand.copy()))

    monkeypatch.setattr(ExecutorCore, "step", step)
    events, diags = _hand_over_at_the_box_corner(arm)
    assert _sequence(events) == ["PUO", "HO", "CO-R"], diags
    assert any(e["event"] == "meet_hand" for e in events)
    assert not any(d["code"] == "protective_stop" for d in diags)
    (tcp, hand), = released
    assert np.linalg.norm(tcp - (hand + PRESENTED)) < ExecutorConfig().present_release_distance


@pytest.mark.parametrize("below", [0.0, 0.03])
def test_a_held_screw_box_is_not_brought_into_the_box_for_a_hand_at_its_corner(arm, monkeypatch, below):
    """The screw box held (its extent seen) and the hand resting at the box's corner, 1.7
    cm under its top: over the palm the held box's bottom (3.7 cm under the TCP) is only
    1 mm over the box's top, but 2 cm higher (within CO-R's release distance there) it
    keeps the margin, and it is handed over there.  With the hand 3 cm lower, no point
    over it keeps the box and the gripper 2 cm from the obstacle, nor with the box turned
    a quarter either way (it is long along the face the hand is at, the gripper's knuckles
    wide along the other).  The arm does not bring it there: it waits, holding it clear of
    the box, and says so, once."""
    import pybullet as pb

    least = []
    real_step = ExecutorCore.step

    def step(self, now):
        real_step(self, now)
        if self.scene.held is not None:
            self.scene.clearances(self.follower.q, self.cfg.safety, max_distance=0.1)  # (places the held box)
            pts = pb.getClosestPoints(self.scene._held_body, self.scene._obstacle_body, 0.1,
                                      physicsClientId=self.arm.cid)
            least.append(min((p[8] for p in pts), default=0.1))

    monkeypatch.setattr(ExecutorCore, "step", step)
    events, diags = _hand_over_at_the_box_corner(arm, seen=True, below=below)
    assert not any(d["code"] in ("protective_stop", "held_object_unchecked") for d in diags), diags
    unmet = [d for d in diags if d["code"] == "no_meeting_point"]
    if below:
        assert _sequence(events) == ["PUO"], [(e["subtask"], e["event"]) for e in events]
        assert len(unmet) == 1 and "held screw_box" in unmet[0]["message"], unmet
    else:
        assert _sequence(events) == ["PUO", "HO", "CO-R"], [(e["subtask"], e["event"]) for e in events]
        assert not unmet, unmet
    assert least and min(least) >= 0.02, min(least)


def test_the_checks_hold_the_object_seen_and_let_it_go(arm):
    """At the close the object's last extent becomes the held box, fixed to the TCP;
    one seen away from the gripper, or never seen, is held unchecked and said so; the
    cloth, laid on the box by the task, is not checked against it; the release clears it."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    core._tcp = CELL.on_table(CELL.screw_box_xy, 0.045)
    core.on_grasp(_grasp_msg("screw_box", core._tcp, 0.060, extent=SCREW_BOX_SEEN), T0)
    core._grasped("screw_box", T0)
    assert core.scene.held is not None and core.scene.held.name == "screw_box"
    assert np.allclose(core.scene.held.size, (0.12, 0.06, 0.06))
    core._let_go(T0)
    assert core.scene.held is None and core.held_object is None
    far = (SCREW_BOX_SEEN[0] + [0.2, 0.0, 0.0],) + SCREW_BOX_SEEN[1:]
    core.on_grasp(_grasp_msg("screw_box", core._tcp, 0.060, extent=far), T0)
    core._grasped("screw_box", T0)
    diags = [m for k, m in core.drain() if k == "diagnostic"]
    assert core.scene.held is None and diags[-1]["code"] == "held_object_unchecked", diags
    assert "20 cm from the TCP" in diags[-1]["message"] or "cm from the TCP" in diags[-1]["message"]
    core._let_go(T0)
    core.on_grasp(_grasp_msg("cloth", core._tcp, 0.02, extent=(core._tcp, (0.024, 0.024, 0.06), 0.0)), T0)
    core._grasped("cloth", T0)
    diags = [m for k, m in core.drain() if k == "diagnostic"]
    assert core.scene.held is None and diags[-1]["code"] == "held_laid_on_box"


def test_a_tool_last_seen_in_the_hand_is_held_where_the_hand_took_it(arm):
    """A fetched tool's extent is seen before the hand brings it to the gripper (0.5-1.15
    s before the close in a live series): moved with the hand since, it is where the
    gripper closes, and checked; a tool seen away from both stays unchecked."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    hand_then, hand_now = np.array([0.35, 0.10, 0.95]), np.array([0.30, 0.02, 1.00])
    core.on_hand(_hand_msg(T0, hand_then), T0)
    seen = (hand_then + [0.0, 0.0, -0.02], (0.20, 0.032, 0.032), 0.0)
    core.on_grasp(dict(_grasp_msg("screwdriver", hand_then, 0.03, extent=seen), stamp_ns=T0), T0)
    t = T0 + 800_000_000
    core.on_hand(_hand_msg(t, hand_now), t)
    core._tcp = hand_now + [0.0, 0.0, -0.02]
    core._grasped("screwdriver", t)
    diags = [m for k, m in core.drain() if k == "diagnostic"]
    assert core.scene.held is not None, diags
    assert diags[-1]["code"] == "held_extent_moved"
    assert np.allclose(core.scene.held.position, 0.0, atol=1e-6)  # the extent's centre at the TCP
    core._let_go(t)
    core.extents["screwdriver"] = Box(np.array([-0.2, 0.4, 0.8]), np.array([0.2, 0.032, 0.032]), 0.0)
    core._grasped("screwdriver", t)
    diags = [m for k, m in core.drain() if k == "diagnostic"]
    assert core.scene.held is None and diags[-1]["code"] == "held_object_unchecked"


def test_the_checks_fingers_are_where_the_gripper_closes_to(arm):
    """The checks' fingers are at the narrower of the gripper's opening and its target,
    in 5 mm steps: closing, at the target from the start (closed fingers reach lowest);
    opening, where they are."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    t = T0
    core.step(t)
    assert core.arm.gripper_width == pytest.approx(0.085, abs=0.005)
    core.gripper_target = 0.032
    t += DT
    core.step(t)
    assert core.arm.gripper_width == pytest.approx(0.030)
    while abs(core.gripper_width - core.gripper_target) > 1e-6:
        t += DT
        core.step(t)
    core.gripper_target = 0.085
    t += 5 * DT
    for _ in range(5):
        core.step(t)
        t += DT
    assert core.arm.gripper_width <= core.gripper_width < core.arm.gripper_width + 0.005


def test_meeting_routes_refused_for_clearance_are_not_timed(arm, monkeypatch):
    """A route is swept for clearance (its end pose first) before TOPP-RA times it: of the
    routes tried to meet a hand at the box's corner, only the one taken is timed."""
    import pickassist.executor_core.own_moves as moves_module

    timed, meetings = [], []
    real_time_path, real_meet = moves_module.time_path, ExecutorCore._meet_by

    def time_path(*args, **kwargs):
        timed.append(1)
        return real_time_path(*args, **kwargs)

    def meet(self, *args, **kwargs):
        before = len(timed)
        traj = real_meet(self, *args, **kwargs)
        meetings.append((len(timed) - before, traj is not None))
        return traj

    monkeypatch.setattr(moves_module, "time_path", time_path)
    monkeypatch.setattr(ExecutorCore, "_meet_by", meet)
    events, diags = _hand_over_at_the_box_corner(arm)
    assert _sequence(events) == ["PUO", "HO", "CO-R"], diags
    refused = [d for d in diags if d["message"].startswith("meet_hand: plan rejected: clearance")]
    assert len(refused) >= 1, refused
    # (the meeting points are checked at their end before any route to them is tried:
    # OwnMoves._clear_meeting_points; what is refused is on the way)
    assert not any("at=the move's end" in d["message"] for d in refused), refused
    assert (1, True) in meetings and all(n == 1 for n, ok in meetings if ok), meetings


def _own_moves_per_step(monkeypatch, refuse_meetings=False):
    """Record, per ``ExecutorCore.step`` call: (stamp, labels of the own moves planned in
    it, its catch-up sub-steps included, whether the arm was at rest after it).  With
    ``refuse_meetings`` every meeting route is refused."""
    import pickassist.executor_core.own_moves as moves_module
    from pickassist.executor_core.stages import _Failed

    per_step, tried = [], []
    real_step, real_checked = ExecutorCore.step, moves_module.OwnMoves._checked_move

    def step(self, now_ns):
        tried.clear()
        real_step(self, now_ns)
        per_step.append((now_ns, list(tried), self.follower.at_rest))

    def checked_move(self, points, quat, now, label, *args, **kwargs):
        tried.append(label)
        if refuse_meetings and label == "meet_hand":
            raise _Failed("meet_hand: refused by the test")
        return real_checked(self, points, quat, now, label, *args, **kwargs)

    monkeypatch.setattr(ExecutorCore, "step", step)
    monkeypatch.setattr(moves_module.OwnMoves, "_checked_move", checked_move)
    return per_step


def _screw_box_handed_to_the_box_corner(arm, hand=None, dt_ns=DT, t_max_s=25.0):
    """OHTH_screw, the person done before the grasp, the hand resting at the box's corner
    (or ``hand``): (events, diags, the hand's resting place)."""
    hand_end = np.array([0.256, -0.084, 0.918])
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    core.on_grasp(_grasp_msg("screw_box", CELL.on_table(CELL.screw_box_xy, 0.045), 0.060), T0)
    hand = hand or _hand_towards(hand_end, CELL.on_table(CELL.hand_rest_xy, 0.03), 0.0, 0.5)
    events, diags = _plans_out_of_reach_until(core, "OHTH_screw", hand, 0.5, 0.5, t_max_s, dt_ns=dt_ns)
    return events, diags, hand_end


@pytest.mark.parametrize("dt_ns", [DT, 3 * DT])
def test_the_lifts_routes_to_a_hand_at_the_box_corner_are_tried_one_per_control_step(arm, monkeypatch, dt_ns):
    """The person is done before the grasp, the hand rests at the box's corner, and the
    lift's first routes to it are refused: each control step tries one, the arm holding
    the object at rest meanwhile, until one passes (replayed screw-box hand-overs tried
    6-8 in one step, 66-175 ms).  A late step (30 ms: made up in two sub-steps) tries one
    too."""
    per_step = _own_moves_per_step(monkeypatch)
    events, diags, _ = _screw_box_handed_to_the_box_corner(arm, dt_ns=dt_ns)
    assert _sequence(events) == ["PUO", "HO", "CO-R"], diags
    met = next(e for e in events if (e["subtask"], e["event"]) == ("PUO", "meet_hand"))
    assert "lifting and meeting" in met["detail"], met
    lift = next(e["stamp_ns"] for e in events if (e["subtask"], e["event"]) == ("PUO", "lift"))
    # (the steps' own stamps: a late one's sub-step that tries the route is stamped before it)
    window = [(t, labels, rest) for t, labels, rest in per_step if lift <= t < met["stamp_ns"] + dt_ns]
    searching = [w for w in window if "meet_hand" in w[1]]
    assert len(searching) >= 2, searching  # refused routes, then the one taken
    first = window.index(searching[0])
    assert all(labels == ["meet_hand"] for _, labels, _ in window[first:]), window  # one a step, no gap
    assert all(rest for _, _, rest in searching[:-1]), searching  # held at rest until it starts
    refused = [d for d in diags if d["message"].startswith("meet_hand: plan rejected")
               and lift <= d["stamp_ns"] <= met["stamp_ns"]]
    assert len(refused) == len(searching) - 1, refused


def test_ho_meets_a_hand_at_the_box_corner_trying_one_route_per_control_step(arm, monkeypatch, lift_stops):
    """The person reaches the box's corner after the lift has started: HO, with no plan it
    can take, meets the resting hand on its own move, its routes tried one per control
    step as the lift's are, the arm at rest meanwhile."""
    per_step = _own_moves_per_step(monkeypatch)
    late = _hand_towards(np.array([0.256, -0.084, 0.918]), CELL.on_table(CELL.hand_rest_xy, 0.03), 1.5, 1.2)
    events, diags, _ = _screw_box_handed_to_the_box_corner(arm, hand=late)
    assert _sequence(events) == ["PUO", "HO", "CO-R"], diags
    met = next(e for e in events if (e["subtask"], e["event"]) == ("HO", "meet_hand"))
    ho = next(e["stamp_ns"] for e in events if (e["subtask"], e["event"]) == ("HO", "started"))
    searching = [(t, lb, rest) for t, lb, rest in per_step if ho <= t <= met["stamp_ns"] and "meet_hand" in lb]
    assert len(searching) >= 2, searching  # a route refused, then the one taken
    assert all(lb == ["meet_hand"] for _, lb, _ in searching) and all(r for _, _, r in searching[:-1]), searching
    assert [t for t, _, _ in searching] == [searching[0][0] + k * DT for k in range(len(searching))]


def test_when_no_route_to_the_hand_passes_the_lift_goes_straight_up_the_step_after(arm, monkeypatch):
    """Every route refused: one per step, then the straight lift alone the next step (not
    with the last refusal), and PUO ends at its top."""
    per_step = _own_moves_per_step(monkeypatch, refuse_meetings=True)
    searched, real_routes = [], ExecutorCore._meet_routes

    def meet_routes(self, *args, **kwargs):
        routes = real_routes(self, *args, **kwargs)
        searched.append(len(routes))
        return routes

    monkeypatch.setattr(ExecutorCore, "_meet_routes", meet_routes)
    events, _, _ = _screw_box_handed_to_the_box_corner(arm, t_max_s=4.0)
    lift = next(e["stamp_ns"] for e in events if (e["subtask"], e["event"]) == ("PUO", "lift"))
    labels = [lb for t, lb, _ in per_step if t >= lift and lb]
    n = labels.index(["lift"])
    # the meeting points over the palm the box leaves clear, each by its routes, one a step
    assert searched and n == searched[0] >= 4 and labels[:n] == [["meet_hand"]] * n, (searched, labels[:n + 1])
    assert any(e["subtask"] == "PUO" and e["state"] == "done" for e in events)


def test_a_person_who_moves_on_during_the_search_gets_the_straight_lift(arm, monkeypatch):
    """The hand moves off after two of the lift's routes were refused: the search goes on,
    one route a step, only until the executor learns of it (the next hand sample, every
    30 ms: here one step after the second route, so a third route is tried); the step
    after that sample the search ends and the straight lift starts (HO then follows the
    person)."""
    per_step = _own_moves_per_step(monkeypatch, refuse_meetings=True)
    rest = _hand_towards(np.array([0.256, -0.084, 0.918]), CELL.on_table(CELL.hand_rest_xy, 0.03), 0.0, 0.5)
    moved_at: list[int] = []  # the stamp of the first hand sample off the resting place

    def hand(t, core):
        tried = sum(lb.count("meet_hand") for _, lb, _ in per_step)
        if tried >= 2 and not moved_at:
            moved_at.append(t)
        return rest(t, core) + (np.array([0.0, 0.0, 0.05]) if tried >= 2 else 0.0)

    events, _, _ = _screw_box_handed_to_the_box_corner(arm, hand=hand, t_max_s=4.0)
    lift = next(e["stamp_ns"] for e in events if (e["subtask"], e["event"]) == ("PUO", "lift"))
    steps = [(t, lb) for t, lb, _ in per_step if t >= lift and lb]
    labels = [lb for _, lb in steps]
    n = labels.index(["lift"])
    assert n == 3 and labels[:n] == [["meet_hand"]] * n, labels[:n + 1]
    # the search's steps follow one another, and the straight lift is the step after the
    # sample that showed the hand moving (taken after the step of the same stamp)
    assert [t for t, _ in steps[:n + 1]] == [steps[0][0] + k * DT for k in range(n + 1)], steps[:n + 1]
    assert moved_at and steps[n][0] == moved_at[0] + DT, (moved_at, steps[:n + 1])


def test_a_retreat_may_start_closer_than_2_cm_but_never_comes_closer(arm):
    """After a hand-over at the box's corner the fingers were 19.7 mm from it: a move that
    leaves is checked at the clearance the arm has now (never below the live 1 cm), any
    other move at the full 2 cm."""
    from pickassist.executor_core.stages import _Failed

    box = obstacle_box(0.14, 0.185)
    core = ExecutorCore(arm=arm, obstacle=box)
    for x in np.arange(0.06, 0.12, 0.002):
        r = arm.ik([box.center[0], box.center[1] - box.size[1] / 2 - x, box.top_z - 0.02], down_quat(),
                   seed=core.follower.q)
        c = core.scene.clearances(r.q, core.cfg.safety)["obstacle"][0]
        if r.ok and 0.013 < c < 0.019:
            break
    else:
        pytest.fail("no pose 13-19 mm beside the box")
    core.follower.q = r.q.copy()
    core._kinematics()
    away = core.tcp_position + [0.0, -0.06, 0.10]
    with pytest.raises(_Failed):
        core._move_to(away, down_quat(), T0, "move")
    core._move_to(away, down_quat(), T0, "retreat", leaving=True)
    assert core.follower.traj is not None
    # and a leaving move towards the box is still refused
    core2 = ExecutorCore(arm=arm, obstacle=box)
    core2.follower.q = r.q.copy()
    core2._kinematics()
    with pytest.raises(_Failed):
        core2._move_to(core2.tcp_position + [0.0, 0.012, 0.0], down_quat(), T0, "retreat", leaving=True)


def test_meeting_routes_refused_near_their_end_are_refused_before_their_whole_path_is_solved(
        arm, monkeypatch):
    """The routes to a hand at the box's corner come within the margin near their end: the
    last 10 cm, solved backwards from the end, refuses them before the whole joint path
    is solved (``tail_check``).  The meeting moves taken and the hand-over are those of
    the check without it."""
    import pickassist.executor_core.own_moves as moves_module

    solved, taken = [], []
    real_path_joints, real_meet = moves_module.path_joints, ExecutorCore._meet_by

    def path_joints(*args, **kwargs):
        solved.append(1)
        return real_path_joints(*args, **kwargs)

    def meet(self, *args, **kwargs):
        traj = real_meet(self, *args, **kwargs)
        if traj is not None:
            taken.append(traj)
        return traj

    monkeypatch.setattr(moves_module, "path_joints", path_joints)
    monkeypatch.setattr(ExecutorCore, "_meet_by", meet)
    runs = {}
    for tail in (0.10, 0.0):
        solved.clear()
        taken.clear()
        arm._ik_cache.clear()
        events, diags = _hand_over_at_the_box_corner(arm, replace(ExecutorConfig(), tail_check=tail))
        assert _sequence(events) == ["PUO", "HO", "CO-R"], diags
        refused = [d["message"] for d in diags if d["message"].startswith("meet_hand: plan rejected: clearance")]
        runs[tail] = (len(solved), list(taken), refused, [(e["subtask"], e["event"]) for e in events])
    (n_tail, taken_tail, refused_tail, ev_tail), (n_full, taken_full, refused_full, ev_full) = runs[0.10], runs[0.0]
    by_tail = [m for m in refused_tail if "at=the move's last 10 cm" in m]
    assert by_tail and len(refused_tail) == len(refused_full), (refused_tail, refused_full)
    assert n_tail <= n_full - len(by_tail), (n_tail, n_full)
    assert ev_tail == ev_full
    assert len(taken_tail) == len(taken_full) >= 1
    for a, b in zip(taken_tail, taken_full):
        assert np.array_equal(a.times_ns, b.times_ns) and np.array_equal(a.q, b.q)


def test_box_grown_towards_the_tool_by_the_handed_over_object_is_not_taken(arm):
    """Final series, OHTH_screw seed 8: at the box's corner the screw box in the gripper
    (and, after the release, in the person's hand) was measured with the box, 0.14 -> 0.223
    m wide towards the tool; the fingers were then "9 mm from the obstacle" and a protective
    stop latched.  Holding or just having released an object, the executor keeps the
    previous box; otherwise the grown box is a measurement like any other."""
    old = {"detected": True, "center": [0.102, 0.0, 0.833], "size": [0.296, 0.14, 0.185], "yaw": 0.0, "seq": 1}
    grown = {"detected": True, "center": [0.102, -0.042, 0.833], "size": [0.297, 0.223, 0.185], "yaw": 0.0,
             "confidence": 0.89, "seq": 2}
    tcp = np.array([0.28, -0.17, 0.95])  # beside the box's corner, on the side it grew to
    for holding, kept in ((True, True), (False, False)):
        core = ExecutorCore(arm=arm)
        core.on_obstacle(old, T0)
        r = arm.ik(tcp, down_quat(), seed=core.follower.q)
        assert r.ok
        core.follower.q = r.q.copy()
        core._kinematics()
        core.held_object = "screw_box" if holding else None
        core.on_obstacle(grown, T0 + DT)
        size = old["size"] if kept else grown["size"]
        assert np.allclose(core.scene.obstacle.size, size), holding
        codes = [m["code"] for k, m in core.drain() if k == "diagnostic"]
        assert ("obstacle_grew_at_tool" in codes) == kept, codes


def test_covering_with_no_acceptable_plan_lays_the_edge_where_the_hand_rests(arm):
    """Every covering plan is rejected (here: out of the workspace); once the person's hand
    rests at the end of the sweep the robot brings its edge of the cloth to the hand
    shifted by the cloth's width, over the box, and CO-R releases it there."""
    box = obstacle_box(0.14, 0.185)
    core = ExecutorCore(arm=arm, obstacle=box)
    off = np.asarray(CELL.covering_robot_offset)
    core.on_grasp(_grasp_msg("cloth", CELL.covering_start + off, 0.024), T0)
    too_high = CELL.covering_end + off + [0.0, 0.0, 0.9]
    plan_fn = lambda t0, p0: _waypoint_plan([p0, too_high], t0, [2.0])  # noqa: E731
    hand = _hand_towards(CELL.covering_end, CELL.covering_start, 4.0, 2.0)
    events, diags, _ = run(core, "OCWC", "OC", plan_fn, hand, t_max_s=40)
    assert _sequence(events) == ["PUO", "OC", "CO-R"], ([(e["subtask"], e["event"]) for e in events], diags)
    assert any(e["event"] == "meet_hand" and e["subtask"] == "OC" for e in events)
    assert not any(d["code"] == "protective_stop" for d in diags)
    assert np.linalg.norm(core.tcp_position - core.home_pose[0]) < 0.01  # back home after the release


def _slow_handover(arm, hand, t_max_s=40.0):
    """OHTH_screwdriver whose every plan is a 4 s min-jerk to HO_POINT from where HO began
    (its last 5 mm take ~0.5 s); returns (events, diags, when HO began)."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    core.on_grasp(_grasp_msg("screwdriver", CELL.on_table(CELL.screwdriver_xy, 0.055), 0.030), T0)
    starts = []

    def plan_fn(t0, p0):
        starts.append(t0)
        return _waypoint_plan([p0, HO_POINT], t0, [4.0])

    events, diags, _ = run(core, "OHTH_screwdriver", "HO", plan_fn, hand, t_max_s=t_max_s)
    return core, events, diags, starts[0]


def _ho_done(events):
    return next(e["stamp_ns"] for e in events if e["subtask"] == "HO" and e["state"] == "done")


def test_handover_ends_at_the_goal_tolerance_once_the_hand_rests(arm):
    """With the person's hand resting, HO ends as soon as the TCP is within
    ``goal_tolerance`` of the plan's end, not when the arm has settled there; CO-R releases."""
    hand = _hand_towards(HO_POINT, CELL.on_table(CELL.hand_rest_xy, 0.03), 1.0, 1.5)
    core, events, diags, began = _slow_handover(arm, hand)
    assert _sequence(events) == ["PUO", "HO", "CO-R"], ([(e["subtask"], e["event"]) for e in events], diags)
    plan_end = began + 4_000_000_000
    assert plan_end - _ho_done(events) > 200_000_000, (plan_end - _ho_done(events)) / 1e9
    assert np.linalg.norm(core.tcp_position - HO_POINT) > 0.05  # CO-R has retreated since


def test_a_handover_whose_hand_still_moves_ends_when_the_arm_has_settled(arm):
    """The same plan with the hand never resting (1.5 cm back and forth): HO ends only at
    the plan's end, settled."""
    def hand(t, core):
        return HO_POINT + [0.0, 0.015 * ((t // 100_000_000) % 2), 0.0]

    _, events, _, began = _slow_handover(arm, hand, t_max_s=15.0)
    assert _ho_done(events) >= began + 4_000_000_000


def test_a_box_that_shrinks_during_a_task_is_not_taken(arm):
    """Covering run OCWC seed 3: under the cloth the 0.30 m box was measured as a 0.034 m
    sliver at its far end (confidence 0.79), taken, and the plans checked against it passed
    4 mm over the real box.  During a task a box inside the one in use with under half its
    volume is kept out; between tasks it is a measurement like any other; a box that
    shrank to somewhere else (its centre outside the old box) is taken."""
    old = {"detected": True, "center": [0.102, 0.0, 0.833], "size": [0.296, 0.14, 0.185], "yaw": 0.0, "seq": 1}
    sliver = {"detected": True, "center": [0.236, -0.001, 0.833], "size": [0.034, 0.168, 0.185], "yaw": 0.0,
              "confidence": 0.79, "seq": 2}
    moved = dict(sliver, center=[0.40, 0.25, 0.833], seq=3)
    for task, msg, kept in (("OCWC", sliver, True), (None, sliver, False), ("OCWC", moved, False)):
        core = ExecutorCore(arm=arm)
        core.on_obstacle(old, T0)
        if task:
            core.on_intent({"decided": task}, T0)
        core.drain()
        core.on_obstacle(msg, T0 + DT)
        size = old["size"] if kept else msg["size"]
        assert np.allclose(core.scene.obstacle.size, size), (task, msg["seq"])
        codes = [m["code"] for k, m in core.drain() if k == "diagnostic"]
        assert ("obstacle_shrank" in codes) == kept, codes


def test_in_the_cell_no_task_starts_before_the_scene_is_measured(arm):
    """cell_config: the preparation and a decided intent wait for the first env/obstacle
    (detected or not); the intent then starts, with the box in the checks."""
    from pickassist.executor_core.config import cell_config

    core = ExecutorCore(arm=arm, config=cell_config(prepare="cloth"))
    handle = CELL.on_table(CELL.covering_start[:2] + np.asarray(CELL.covering_robot_offset)[:2], 0.04)
    core.on_grasp(_grasp_msg("cloth", handle, 0.024), T0)
    core.on_intent({"decided": "OCWC"}, T0)
    for k in range(50):
        core.step(T0 + k * DT)
    assert core.task is None and np.allclose(core.follower.qd, 0.0)
    diags = [m for kind, m in core.drain() if kind == "diagnostic"]
    assert [d["code"] for d in diags] == ["intent_waits_for_obstacle"], diags
    box = obstacle_box(0.14, 0.185)
    t = T0 + 50 * DT
    core.on_obstacle({"detected": True, "center": box.center.tolist(), "size": box.size.tolist(),
                      "yaw": 0.0, "seq": 0}, t)
    assert core.task == "OCWC" and core.scene.obstacle is not None


def test_an_obstacle_message_without_a_box_also_counts_as_measured(arm):
    from pickassist.executor_core.config import cell_config

    core = ExecutorCore(arm=arm, config=cell_config())
    core.on_intent({"decided": "OHTR_screwdriver"}, T0)
    assert core.task is None
    core.on_obstacle({"detected": False, "seq": 0}, T0 + DT)
    assert core.task == "OHTR_screwdriver" and core.scene.obstacle is None
    # the core's own default (scripted tests, replays of a given box) does not wait
    assert not ExecutorCore(arm=arm).cfg.wait_for_obstacle


def test_a_blend_the_arm_would_not_settle_from_in_time_is_refused(arm):
    """The motion into a newer plan is simulated until the arm has settled on the plan's end
    (the rest of it is swept too); an arm that would still be on its way after
    ``blend_settle_ns`` gets the plan refused as ``unsettled``, not taken half-checked."""
    from dataclasses import replace

    from pickassist.executor_core.config import ExecutorConfig
    from pickassist.executor_core.follower import JointTrajectory

    def far_short_plan(core):
        q0 = core.follower.q.copy()
        q1 = q0 + np.array([0.8, -0.3, 0.3, 0.0, 0.0, 0.0])  # far away, and over in 0.1 s
        return JointTrajectory(np.array([T0, T0 + 100_000_000], dtype=np.int64), np.stack([q0, q1]))

    def blend_verdict(core):
        check = core._blend_check(far_short_plan(core), T0)
        assert check.advance(check.adopt_ns)  # the last step before adoption finishes it
        return check.verdict

    quick = ExecutorCore(arm=arm, config=replace(ExecutorConfig(), blend_settle_ns=100_000_000))
    v = blend_verdict(quick)
    assert v is not None and v.reason == "unsettled" and v.details["lag_rad"] > 0.1, v
    patient = ExecutorCore(arm=arm)  # 3 s: time enough to get there, and the way is clear
    assert blend_verdict(patient) is None


def test_a_meeting_move_after_live_plans_stopped_coming_is_not_stopped_for_want_of_plans(arm):
    """The hand-over follows a live plan (4 s long), and the plans stop coming 1 s into HO:
    the watchdog stops the arm for the stale plan, and the resting hand is then met on the
    executor's own move, which no plan will ever follow.  The watchdog watches only the
    hand during it (replayed OHTH_screw seed 6: the meeting move was stopped, started and
    stopped again every 10 ms, as the followed plan's own end was still ahead)."""
    ho = {}

    def plan_until(t, core):  # the first second of HO
        if core.subtask == "HO":
            ho.setdefault("start", t)
        return "start" in ho and t < ho["start"] + 1_000_000_000

    # (to 1.5 cm above the hand-over point: there the fingers, closed on the screwdriver,
    # pass 19.9 mm from the box, and every plan is refused)
    events, diags, log, core = _handover_run(
        arm, plan_until, lambda t, core: _waypoint_plan([core.tcp_position, HO_POINT + [0.0, 0.0, 0.015]], t, [4.0]))
    ev = [(e["subtask"], e["event"]) for e in events]
    assert _sequence(events) == ["PUO", "HO", "CO-R"], ev
    stops = [d for d in diags if d["code"] == "watchdog"]
    assert stops and all("plan" in d["message"] for d in stops)  # the live plan went stale
    assert ev.count(("HO", "meet_hand")) == 1 and ("HO", "meet_interrupted") not in ev, ev
    assert all(d["stamp_ns"] < next(e["stamp_ns"] for e in events if e["event"] == "meet_hand")
               for d in stops)


def _pick_up(arm, cfg_changes=None, closed=False):
    """PUO of the screwdriver alone (no hand): (time grasped, [(t, tcp)], events)."""
    from dataclasses import replace

    cfg = replace(ExecutorCore(arm=arm).cfg, **(cfg_changes or {}))
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185), config=cfg)
    if closed:  # the gripper must open before the descent
        core.gripper_width = core.gripper_target = 0.0
    g0 = CELL.on_table(CELL.screwdriver_xy, 0.055)
    core.on_grasp(_grasp_msg("screwdriver", g0, 0.030), T0)
    core.on_intent({"decided": "OHTH_screwdriver"}, T0)
    t, log, events, grasped = T0, [], [], None
    while grasped is None and t < T0 + 20_000_000_000:
        core.step(t)
        log.append((t, core.tcp_position.copy(), core.gripper_width))
        for kind, m in core.drain():
            if kind == "task_status":
                events.append(m)
                if m["event"] == "grasped":
                    grasped = t
        t += DT
    return grasped, log, events, g0, core


def test_the_pick_up_goes_through_the_corner_above_the_grasp_without_stopping(arm):
    """The gripper is already wide enough: the approach and the descent are one move, its
    corner above the grasp rounded; it comes down vertically and grasps sooner than
    stopping at the corner (``corner_radius`` 0)."""
    t_round, log, events, g0, core = _pick_up(arm)
    t_sharp, log0, events0, _, _ = _pick_up(arm, {"corner_radius": 0.0})
    assert t_round is not None and t_sharp is not None
    assert (t_sharp - t_round) / 1e9 > 0.15, (t_round - T0, t_sharp - T0)
    assert "descend" not in [e["event"] for e in events]
    assert "descend" in [e["event"] for e in events0]  # from rest at the corner
    ts = np.array([t for t, _, _ in log]) * 1e-9
    p = np.array([q for _, q, _ in log])
    speed = np.linalg.norm(np.diff(p, axis=0), axis=1) / np.diff(ts)
    corner = g0 + [0.0, 0.0, core.cfg.approach_height]
    near = np.linalg.norm(p[:-1] - corner, axis=1) < 0.02
    assert near.any() and speed[near].min() > 0.05  # through the corner, not to rest
    low = p[:, 2] < g0[2] + core.cfg.approach_height - core.cfg.corner_radius
    assert low.any() and np.linalg.norm(p[low, :2] - g0[:2], axis=1).max() < 0.002  # vertical


def test_a_gripper_that_must_open_first_is_waited_for_above_the_grasp(arm):
    grasped, log, events, g0, core = _pick_up(arm, closed=True)
    assert grasped is not None
    names = [e["event"] for e in events]
    assert "descend" in names
    at = next(e["stamp_ns"] for e in events if e["event"] == "descend")
    k = next(i for i, (t, _, _) in enumerate(log) if t >= at)
    # open to the grasp's width + 2 cm before the descent, and at the corner then
    assert log[k][2] >= 0.030 + 0.02 - 1e-4
    corner = g0 + [0.0, 0.0, core.cfg.approach_height]
    assert np.linalg.norm(log[k][1] - corner) < 0.01
    assert all(w >= 0.05 - 1e-4 for t, p, w in log[k:] if p[2] < corner[2] - 0.01 and t < grasped - 300_000_000)


def _handover_run(arm, plan_until, plan_fn, reach_s=1.5, t_max_s=25.0, rest=HO_POINT):
    """A screwdriver hand-over whose hand rests at ``rest`` from ``reach_s``;
    ``plan_until(t, core)`` says whether the scripted predictor still sends plans
    (``plan_fn(t, core)``)."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    core.on_grasp(_grasp_msg("screwdriver", CELL.on_table(CELL.screwdriver_xy, 0.055), 0.030), T0)
    hand = _hand_towards(rest, CELL.on_table(CELL.hand_rest_xy, 0.03), 0.0, reach_s)
    core.on_intent({"decided": "OHTH_screwdriver"}, T0)
    events, diags, log, t, seq = [], [], [], T0, 0
    while t < T0 + int(t_max_s * 1e9) and not (core.completed and core.task is None):
        core.step(t)
        log.append((t, core.subtask, core.follower.at_rest, core.tcp_position.copy()))
        if plan_until(t, core) and (t // DT) % 10 == 0:
            seq += 1
            tt, pp, oo, _ = plan_fn(t, core)
            core.on_plan(plan_message(tt, pp, oo, stamp_ns=t, seq=seq, task="OHTH_screwdriver"), t)
        if (t // DT) % 3 == 0:
            core.on_hand(_hand_msg(t, hand(t, core)), t)
        for kind, m in core.drain():
            (events if kind == "task_status" else diags).append(m)
        t += DT
    return events, diags, log, core


def test_a_pick_up_after_the_person_is_done_lifts_on_to_the_hand_in_one_move(arm):
    """The reach was over (and its plans) before the grasp: the lift goes on to the
    resting hand without stopping; PUO ends once the tool is lifted into the corner, HO
    when the move reaches the hand, and no plan is caught up."""
    tool = CELL.on_table(CELL.screwdriver_xy, 0.055)
    events, diags, log, core = _handover_run(
        arm, lambda t, core: t < T0 + 500_000_000,
        lambda t, core: _waypoint_plan([HO_POINT + [0.0, -0.1, 0.1], HO_POINT], t, [0.8]), reach_s=1.0)
    ev = [(e["subtask"], e["event"]) for e in events]
    assert _sequence(events) == ["PUO", "HO", "CO-R"], ev
    assert ("PUO", "meet_hand") in ev and ("HO", "meet_hand") not in ev, ev
    assert not any(d["code"] == "plan_caught_up" for d in diags)
    grasped = next(e["stamp_ns"] for e in events if e["event"] == "grasped")
    puo_done = next(e["stamp_ns"] for e in events if e["subtask"] == "PUO" and e["state"] == "done")
    ho_done = next(e["stamp_ns"] for e in events if e["subtask"] == "HO" and e["state"] == "done")
    z_done = next(p[2] for t, _, _, p in log if t >= puo_done)
    assert z_done >= tool[2] + core.cfg.lift_height - core.cfg.corner_radius - 0.005
    # moving all the way from the lift's start to the hand
    assert not any(rest for t, _, rest, _ in log if grasped + 100_000_000 < t < ho_done - 300_000_000)
    tcp_ho = next(p for t, _, _, p in log if t >= ho_done)
    assert np.linalg.norm(tcp_ho - (HO_POINT + PRESENTED)) < core.cfg.present_release_distance


def test_a_person_done_during_the_lift_is_met_on_from_the_lifts_course(arm, monkeypatch):
    """The person was not done when the lift started (the hand had not rested long
    enough; a replayed screwdriver hand-over missed it by 20 ms) but is before the lift
    ends: the lift goes on up to its top and on to the hand in one move, without
    stopping, and HO ends sooner than with the whole lift first."""
    tool = CELL.on_table(CELL.screwdriver_xy, 0.055)
    too_high = HO_POINT + [0.0, 0.0, 0.9]  # out of the workspace: HO cannot take the plans

    def run():
        return _handover_run(arm, lambda t, core: t < T0 + 1_500_000_000,
                             lambda t, core: _waypoint_plan([core.tcp_position, too_high], t, [2.0]))

    events, diags, log, core = run()
    ev = [(e["subtask"], e["event"]) for e in events]
    assert _sequence(events) == ["PUO", "HO", "CO-R"], ev
    stamp = {k: next(e["stamp_ns"] for e in events if (e["subtask"], e["event"]) == k)
             for k in [("PUO", "grasped"), ("PUO", "lift"), ("PUO", "meet_hand"), ("HO", "done")]}
    met = next(e for e in events if (e["subtask"], e["event"]) == ("PUO", "meet_hand"))
    assert "on from the lift" in met["detail"], met
    assert stamp[("PUO", "lift")] + 100_000_000 < stamp[("PUO", "meet_hand")]  # the lift was under way
    assert ("HO", "meet_hand") not in ev, ev
    puo_done = next(e["stamp_ns"] for e in events if e["subtask"] == "PUO" and e["state"] == "done")
    z_done = next(p[2] for t, _, _, p in log if t >= puo_done)
    assert z_done >= tool[2] + core.cfg.lift_height - core.cfg.corner_radius - 0.005
    assert not any(rest for t, _, rest, _ in log
                   if stamp[("PUO", "grasped")] + 100_000_000 < t < stamp[("HO", "done")] - 300_000_000)
    tcp_ho = next(p for t, _, _, p in log if t >= stamp[("HO", "done")])
    assert np.linalg.norm(tcp_ho - (HO_POINT + PRESENTED)) < core.cfg.present_release_distance
    # the same person with the whole lift first: HO meets the hand from the lift's top
    monkeypatch.setattr(_Lift, "meets_on_course", False)
    events_up, _, _, _ = run()
    ho_up = next(e["stamp_ns"] for e in events_up if e["subtask"] == "HO" and e["state"] == "done")
    assert stamp[("HO", "done")] < ho_up - 100_000_000


@pytest.mark.parametrize("left_m, one_move", [(0.02, True), (0.12, False)])
def test_a_resting_hand_whose_plan_has_little_left_is_done_though_the_plan_runs_on(arm, left_m, one_move):
    """Replayed hand-overs: at the lift the hand had rested for 0.3 s while the newest
    plan's timing ran on (0.02-0.40 s, 0.1-4.9 cm left), and the lift stopped before HO
    met the hand.  With under ``done_plan_left`` of the plan left, the person is done:
    the lift goes on to the hand in one move.  With more left the person may be pausing
    mid-reach: the lift goes straight up, as before."""
    def slow_end(t, core):  # each plan ends 4 s after it was sent
        near = HO_POINT + np.array([0.0, 0.0, left_m])
        return _waypoint_plan([HO_POINT + [0.0, -0.1, 0.1], near, HO_POINT], t - 800_000_000, [0.8, 4.0])

    events, diags, log, core = _handover_run(arm, lambda t, core: t < T0 + 3_000_000_000, slow_end,
                                             reach_s=1.0)
    assert core.cfg.done_plan_left > 0.02 and core.cfg.done_plan_left < 0.12
    ev = [(e["subtask"], e["event"]) for e in events]
    assert _sequence(events) == ["PUO", "HO", "CO-R"], ev
    lift = next(e["stamp_ns"] for e in events if e["event"] == "lift")
    assert core.hand_stamp is not None and lift > T0 + 1_500_000_000  # the hand has rested 0.3 s
    assert (("PUO", "meet_hand") in ev) == one_move, ev


def test_a_hand_over_meets_the_resting_hand_once_the_newest_plan_has_ended(arm, lift_stops):
    """Replayed OHTH_screw seed 9: HO started 0.17 s after the newest plan's end, with
    the plans still within ``plans_gone_ns`` of coming: the outdated plan was caught up
    (its detour, 4 s) instead of meeting the hand (1.1 s).  A plan that has ended and a
    resting hand say the person is done without waiting for the plans to stop."""
    over_box = np.array([0.0, 0.1, obstacle_box(0.14, 0.185).top_z + 0.2])
    state = {"grasped": None}

    def plan_until(t, core):
        if state["grasped"] is None and core.held_object is not None:
            state["grasped"] = t
        going = state["grasped"] is None or t < state["grasped"] + 400_000_000
        if going:
            state["last"] = t
        return going

    def detour(t, core):  # the reach's plan over the box, ending 0.3 s after its stamp
        return _waypoint_plan([HO_POINT + [0.1, -0.2, 0.05], over_box, HO_POINT], t - 5_700_000_000, [3.0, 3.0])

    events, diags, log, core = _handover_run(arm, plan_until, detour)
    ev = [(e["subtask"], e["event"]) for e in events]
    assert _sequence(events) == ["PUO", "HO", "CO-R"], ev
    ho = [e for e in events if e["subtask"] == "HO"]
    met = [e for e in ho if e["event"] == "meet_hand"]
    # HO began with the plans not stopped (the last came under plans_gone_ns before), but
    # its plan ended: the hand is met at once
    assert ho[0]["stamp_ns"] - state["last"] < core.cfg.plans_gone_ns
    assert ho[0]["stamp_ns"] > state["last"] + 300_000_000
    assert len(met) == 1 and met[0]["stamp_ns"] == ho[0]["stamp_ns"], [(e["event"], e.get("detail")) for e in ho]
    assert (ho[-1]["stamp_ns"] - ho[0]["stamp_ns"]) / 1e9 < 2.5  # (the detour: 4 s)


def _idle_then_pick(arm, idle_s, regrasp=None):
    """Step an idle core for ``idle_s`` with the screwdriver's grasp known, then decide the
    hand-over (after a new grasp ``regrasp``, if given) and step once: (core, checks run
    in that step)."""
    from pickassist.executor_core import own_moves as moves_module

    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    g0 = CELL.on_table(CELL.screwdriver_xy, 0.055)
    core.on_grasp(_grasp_msg("screwdriver", g0, 0.030), T0)
    t = T0
    while t < T0 + int(idle_s * 1e9):
        core.step(t)
        t += DT
    if regrasp is not None:
        core.on_grasp(_grasp_msg("screwdriver", regrasp, 0.030), t)
    calls = []
    orig = moves_module.check_plan

    def counting(*a, **k):
        calls.append(1)
        return orig(*a, **k)

    moves_module.check_plan = counting
    try:
        core.on_intent({"decided": "OHTH_screwdriver"}, t)
        core.step(t)
    finally:
        moves_module.check_plan = orig
    return core, len(calls), t


def test_the_first_move_of_a_pick_up_is_prepared_while_idle(arm):
    """Planned and checked while the executor waits at home: the intent starts it in the
    same control step with no check run then, and it is the move planned at that moment."""
    core, checks, t = _idle_then_pick(arm, 1.0)
    assert core.first_moves_prepared == 1 and checks == 0
    fresh, fresh_checks, t_fresh = _idle_then_pick(arm, 0.0)  # no idle step: planned now
    assert fresh.first_moves_prepared == 0 and fresh_checks >= 1
    a, b = core.follower.traj, fresh.follower.traj
    np.testing.assert_array_equal(a.times_ns - t, b.times_ns - t_fresh)
    np.testing.assert_allclose(a.q, b.q, atol=1e-12)
    assert a.times_ns[0] == t + 20_000_000  # a control step ahead, as a move planned now


@pytest.mark.parametrize("crept,used", [(5e-4, True), (5e-3, False)])
def test_a_prepared_first_move_is_used_from_an_arm_that_crept_under_a_millimetre(arm, crept, used):
    """An arm at rest after a task still creeps onto its goal (1-3e-4 rad over a second in
    replayed cell runs): the prepared move starts from where the arm is, and is planned
    again, while idle, only once the arm is farther than ``READY_Q_TOL`` from where it was
    planned."""
    from pickassist.executor_core import own_moves as moves_module

    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    core.on_grasp(_grasp_msg("screwdriver", CELL.on_table(CELL.screwdriver_xy, 0.055), 0.030), T0)
    t = T0
    while t < T0 + 1_000_000_000:
        core.step(t)
        t += DT
    planned_from = core._ready_moves["screwdriver"][4].copy()
    core.follower.q = core.follower.q + np.array([0.0, 0.0, crept, 0.0, 0.0, 0.0])
    core.follower.hold()  # at rest there
    calls = []
    orig = moves_module.check_plan
    moves_module.check_plan = lambda *a, **k: calls.append(1) or orig(*a, **k)
    try:
        core.step(t)  # idle: planned again here, or not
        core.on_intent({"decided": "OHTH_screwdriver"}, t)
        core.step(t + DT)
    finally:
        moves_module.check_plan = orig
    assert (calls == []) == used  # else planned again in the idle step, from where the arm is
    assert core.first_moves_prepared == 1
    np.testing.assert_allclose(core.follower.traj.q[0], planned_from + [0, 0, crept, 0, 0, 0], atol=1e-9)


def test_a_prepared_first_move_is_not_used_once_the_grasp_has_changed(arm):
    g1 = CELL.on_table(CELL.screwdriver_xy, 0.055) + np.array([0.01, 0.0, 0.0])
    core, checks, t = _idle_then_pick(arm, 1.0, regrasp=g1)
    assert core.first_moves_prepared == 0 and checks >= 1  # planned again, to the new grasp
    end = core.arm.fk(core.follower.traj.q[-1])[0]
    core.arm.set_joints(core.follower.q)
    np.testing.assert_allclose(end, g1, atol=2e-3)  # (the merged move ends on the grasp)


def test_a_prepared_first_move_is_not_used_once_the_box_has_turned(arm):
    """A box turned 90 degrees about its centre (the same centre and size) is a new scene
    for the checks: the first move prepared against the box before is not made (it ran
    10 mm into the turned box), the pick-up is planned against the turned one; a measured
    box that is not taken leaves the prepared move as it was."""
    from pickassist.geometry import Box

    center, size = np.array([0.06, 0.23, 0.96]), np.array([0.04, 0.40, 0.10])
    core = ExecutorCore(arm=arm, obstacle=Box(center, size, 0.0))
    core.on_grasp(_grasp_msg("screwdriver", CELL.on_table(CELL.screwdriver_xy, 0.055), 0.030), T0)
    t = T0
    for _ in range(80):  # idle and at rest: the first move is prepared
        core.step(t)
        t += DT
    ready = core._ready_moves["screwdriver"]
    assert ready[1] is not None and core._ready_move_holds(ready, core.grasps["screwdriver"])
    # the arm measured with the box (a box round the arm, confidence under the minimum): not taken
    tcp = core.tcp_position
    core.on_obstacle({"detected": True, "center": [float(v) for v in tcp], "size": [0.3, 0.3, 0.3],
                      "confidence": 0.2, "seq": 2}, t)
    assert core.scene.obstacle.size[0] == pytest.approx(size[0])
    assert core._ready_move_holds(ready, core.grasps["screwdriver"])
    core.on_obstacle({"detected": True, "center": [float(v) for v in center], "size": [float(v) for v in size],
                      "yaw": float(np.pi / 2), "confidence": 1.0, "seq": 3}, t)
    assert core.scene.obstacle.yaw == pytest.approx(np.pi / 2)
    assert not core._ready_move_holds(ready, core.grasps["screwdriver"])
    core.on_intent({"decided": "OHTH_screwdriver"}, t)
    least = np.inf
    for _ in range(300):
        core.step(t)
        t += DT
        least = min(least, core.scene.clearances(core.follower.q, core.cfg.safety)["obstacle"][0])
        if core.pstop.active or core.task is None or core._stage_i > 0:
            break
    assert core.first_moves_prepared == 0
    assert not core.pstop.active, core.pstop.reason
    assert least > core.cfg.live_min_clearance


@pytest.mark.parametrize("revise_at", ["descent", "lift", "moving"])
def test_a_revised_intent_before_the_grasp_replaces_the_pick_up(arm, revise_at):
    """The predictor revises its decision when the hand rests short of the decided task's
    end (cell runs OHTH_screw seed 6: the screwdriver's pick-up was coming down onto it).
    Before the gripper closes, the pick-up stops, rises straight back to its approach
    height (the fingers are around the screwdriver) and the other object is picked up and
    handed over; once an object is held, or while the hand still moves, the revision is
    ignored, as before."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    g_driver = CELL.on_table(CELL.screwdriver_xy, 0.055)
    g_box = CELL.on_table(CELL.screw_box_xy, 0.045)
    grasps = _grasp_msg("screwdriver", g_driver, 0.030)
    grasps["objects"] += _grasp_msg("screw_box", g_box, 0.060)["objects"]
    core.on_grasp(grasps, T0)
    hand = HO_POINT + [0.03, -0.05, 0.0]  # resting at the end of the reach
    core.on_intent({"decided": "OHTH_screwdriver"}, T0)
    t, events, diags, log, revised = T0, [], [], [], None
    while t < T0 + 30_000_000_000 and not (core.completed and core.task is None):
        if revised is None and (
                (revise_at != "lift" and core.tcp_position[2] < g_driver[2] + 0.05)
                or (revise_at == "lift" and core.held_object is not None)):
            core.on_intent({"decided": "OHTH_screw"}, t)
            revised = t
        if (t // DT) % 3 == 0:
            moving = revise_at == "moving" and revised is None  # the reach goes on till then
            core.on_hand(_hand_msg(t, hand + [0.0, 0.0, 0.02 * np.sin(t / 1e8)] if moving else hand), t)
        core.step(t)
        log.append((t, core.tcp_position.copy()))
        for kind, m in core.drain():
            (events if kind == "task_status" else diags).append(m)
        t += DT
    assert revised is not None
    done = [(e["task"], e["subtask"]) for e in events if e["state"] == "done"]
    if revise_at != "descent":  # holding the screwdriver, or the hand moved: it is handed over
        assert done == [("OHTH_screwdriver", s) for s in ("PUO", "HO", "CO-R")], done
        assert any(d["code"] == "intent_ignored" for d in diags)
        return
    aborted = [e for e in events if e["state"] == "aborted"]
    assert [(e["task"], e["subtask"], e["event"]) for e in aborted] == [("OHTH_screwdriver", "PUO", "replaced")]
    assert done == [("OHTH_screw", s) for s in ("PUO", "HO", "CO-R")], done
    assert core.completed == ["OHTH_screw"]
    grasped = [e["detail"] for e in events if e["event"] == "grasped"]
    assert grasped == ["holding screw_box"]
    # from the stop, the TCP rises straight back up, moving under 1 cm sideways until it
    # is within the corner's rounding of the screwdriver's approach height
    after = [p for tt, p in log if tt >= revised]
    top = g_driver[2] + core.cfg.approach_height - core.cfg.corner_radius
    k = next(i for i, p in enumerate(after) if p[2] >= top)
    side = [np.linalg.norm(p[:2] - after[0][:2]) for p in after[:k + 1]]
    assert max(side) < 0.01, max(side)
    assert min(p[2] for p in after[:k + 1]) < g_driver[2] + 0.02  # (it had come down onto it)


def test_no_first_move_is_prepared_to_a_tool_held_up_above_the_table(arm):
    """A grasp more than ``ready_move_max_height`` above the table is of a tool in someone's
    hand (the person's, after a hand-over): the idle executor plans no pick-up to it ahead,
    at any of its new grasps, and still prepares one to the same tool back on the table."""
    from pickassist.executor_core import core as core_module

    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    plans = []
    orig = core_module.ExecutorCore._first_move

    def counting(self, grasp, now, dry, report=True):
        plans.append(grasp["pose"]["position"][2] - CELL.table_top_z)
        return orig(self, grasp, now, dry, report)

    core_module.ExecutorCore._first_move = counting
    try:
        t = T0
        for k in range(5):  # the person moves the tool in the air: a new grasp every 0.2 s
            held = CELL.on_table(CELL.screwdriver_xy, 0.20 + 0.01 * k) + np.array([0.01 * k, 0.0, 0.0])
            core.on_grasp(_grasp_msg("screwdriver", held, 0.030), t)
            for _ in range(20):
                core.step(t)
                t += DT
        assert plans == [] and "screwdriver" not in core._ready_moves
        core.on_grasp(_grasp_msg("screwdriver", CELL.on_table(CELL.screwdriver_xy, 0.055), 0.030), t)
        for _ in range(20):
            core.step(t)
            t += DT
    finally:
        core_module.ExecutorCore._first_move = orig
    assert len(plans) == 1 and abs(plans[0] - 0.055) < 1e-9
    assert core._ready_moves["screwdriver"][1] is not None


def test_a_stalled_hand_over_meets_the_resting_hand_once_the_newest_plan_has_ended(arm):
    """Cell run OCWC seed 3 (2.5 s after the person): the arm stopped for a grown box after
    the person was done, and the predictor's plans kept coming, each ending in the past
    (refused as stale).  ``plans_stopped`` never held, so the resting hand was met only
    ``meet_after_ns`` (1.5 s) later.  Here HO finds no acceptable plan (each goes out of
    the workspace, and is too late to be caught up once the plans end in the past) while
    the plans still run on; once the newest one has ended with the hand at rest (the
    person done) the hand is met at once."""
    too_high = HO_POINT + [0.0, 0.0, 0.9]  # out of the workspace: HO cannot take it
    seen_ho = []

    def plans(t, core):  # a plan every 100 ms throughout: running on, then ended 0.2 s ago
        if core.subtask == "HO" and not seen_ho:
            seen_ho.append(t)
        ended = bool(seen_ho) and t > seen_ho[0] + 500_000_000
        return _waypoint_plan([core.tcp_position, too_high], t - 2_200_000_000 if ended else t, [2.0])

    events, diags, _, core = _handover_run(arm, lambda t, core: True, plans, t_max_s=20.0)
    ho_start = seen_ho[0]
    assert _sequence(events) == ["PUO", "HO", "CO-R"], [(e["subtask"], e["event"]) for e in events]
    # (the meeting's own routes may be refused too: the fingers closed on the screwdriver
    # pass 19.6-19.7 mm from the box on some)
    rejected = [d for d in diags if d["code"] == "plan_rejected" and d["message"].startswith("seq")]
    assert rejected and all("workspace" in d["message"] for d in rejected)
    assert not any(d["code"] == "plan_caught_up" for d in diags)  # none was followed
    assert not core.plans_stopped(events[-1]["stamp_ns"])  # the plans never stopped coming
    met = next(e["stamp_ns"] for e in events if e["subtask"] == "HO" and e["event"] == "meet_hand")
    # not before the newest plan had ended; at once then, not meet_after_ns after HO began
    assert ho_start + 500_000_000 < met < ho_start + 700_000_000 < ho_start + core.cfg.meet_after_ns


def test_the_pick_up_does_not_close_on_a_hand_at_the_tool(arm):
    """The hand is in none of the clearance checks: a person reaching for the same tool
    while the gripper came down on it would have had a finger between the pads.  The
    close waits (the gripper held where it is) while a fresh hand sample is within
    ``close_hand_clearance`` of the TCP, says so once, and goes on once the hand is clear."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    g0 = CELL.on_table(CELL.screwdriver_xy, 0.055)
    core.on_grasp(_grasp_msg("screwdriver", g0, 0.03), T0)
    core.on_intent({"decided": "OHTH_screwdriver"}, T0)
    t, widths, diags, events, leave_at = T0, [], [], [], None
    while t < T0 + 20_000_000_000 and core.held_object is None:
        at_tool = type(core._stage()).__name__ == "_Gripper" and core.subtask == "PUO"
        if at_tool and leave_at is None:
            leave_at = t + 1_000_000_000  # the hand stays at the tool for 1 s of the close
        hand = g0 + [0.0, 0.04, 0.02] if leave_at is None or t < leave_at else g0 + [0.0, 0.40, 0.10]
        if (t // DT) % 3 == 0:
            core.on_hand(_hand_msg(t, hand), t)
        core.step(t)
        if leave_at is not None and t < leave_at:
            widths.append(core.gripper_width)
        for kind, msg in core.drain():
            (events if kind == "task_status" else diags).append(msg)
        t += DT
    assert leave_at is not None and core.held_object == "screwdriver"
    assert max(widths) - min(widths) < 0.002  # held where it was (a step's travel at most)
    held = [d for d in diags if d["code"] == "close_held_for_hand"]
    assert len(held) == 1 and "cm from the gripper" in held[0]["message"]
    grasped = next(e for e in events if e.get("event") == "grasped")
    assert grasped["stamp_ns"] > leave_at  # closed only once the hand had gone
    assert any(e.get("event") == "close_resumed" for e in events)
