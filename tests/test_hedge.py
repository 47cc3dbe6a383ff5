"""Before the decision the arm heads for the tools a hand-over may pick up (ExecutorConfig.hedge_mass)."""

from dataclasses import replace

import numpy as np
import pytest

from pickassist.executor_core.config import ExecutorConfig
from pickassist.executor_core.core import ExecutorCore
from pickassist.executor_core.hedge import hedge_target, pick_up_weights
from pickassist.geometry import CELL, obstacle_box
from pickassist.robot import down_quat

T0 = 1_000_000_000_000
DT = 10_000_000
DRIVER = CELL.on_table(CELL.screwdriver_xy, 0.055)
BOX = CELL.on_table(CELL.screw_box_xy, 0.045)


def _grasps():
    """The two tools' best grasps, and the boxes they were seen to fill (the world's
    screwdriver lying along x on its stands, the screw box turned 0.3 rad with its grasp)."""
    def obj(name, p, width, yaw, size, bottom):
        centre = [float(p[0]), float(p[1]), float(CELL.table_top_z + bottom + size[2] / 2)]
        return {"object": name, "candidates": [
            {"pose": {"position": list(map(float, p)), "orientation": down_quat(yaw).tolist()},
             "width": width, "score": 0.9}],
            "extent": {"center": centre, "size": list(size), "yaw": yaw}}
    return {"schema_version": 1, "stamp_ns": T0, "seq": 0, "inputs": [],
            "objects": [obj("screwdriver", DRIVER, 0.030, 0.0, (0.20, 0.032, 0.032), 0.039),
                        obj("screw_box", BOX, 0.060, 0.3, (0.12, 0.06, 0.06), 0.0)]}


def _intent(probabilities, decided=None):
    return {"probabilities": probabilities, "decided": decided}


UNDECIDED = {"OHTH_screw": 0.6, "OHTH_screwdriver": 0.4, "OHTR_screwdriver": 0.0, "OCWC": 0.0}


def _best(grasps_msg):
    return {o["object"]: o["candidates"][0] for o in grasps_msg["objects"]}


def test_the_target_is_the_probability_weighted_approach_point():
    t = hedge_target(UNDECIDED, _best(_grasps()), ["screw_box", "screwdriver"], 0.99, 0.10)
    want = 0.6 * BOX + 0.4 * DRIVER + [0.0, 0.0, 0.10]
    np.testing.assert_allclose(t.position, want, atol=1e-12)
    assert t.weights == {"screw_box": 0.6, "screwdriver": 0.4}


@pytest.mark.parametrize("probabilities,objects,why", [
    ({"OHTH_screw": 0.6, "OHTR_screwdriver": 0.4}, ["screw_box", "screwdriver"], "a fetch is as likely"),
    ({"OHTH_screw": 0.5, "OCWC": 0.5}, ["screw_box", "screwdriver"], "the cloth is prepared, not picked"),
    (UNDECIDED, ["screw_box"], "the screwdriver is not an object the cell picks up"),
    ({"OHTH_screw": 0.995, "OHTH_screwdriver": 0.005}, ["screw_box", "screwdriver"], None),
])
def test_no_target_unless_nearly_all_the_probability_is_on_pick_ups(probabilities, objects, why):
    t = hedge_target(probabilities, _best(_grasps()), objects, 0.99, 0.10)
    assert (t is None) == (why is not None), why


def test_no_target_while_a_likely_object_has_no_grasp():
    grasps = _best(_grasps())
    del grasps["screwdriver"]
    assert hedge_target(UNDECIDED, grasps, ["screw_box", "screwdriver"], 0.99, 0.10) is None
    assert pick_up_weights({"nonsense": 1.0, "OHTH_screw": 0.2}, {"screw_box"}) == {"screw_box": 0.2}


def _run(arm, cfg, decide_after_s, t_max_s=8.0, undecided=UNDECIDED):
    """An undecided intent at T0, then the screw box decided; the person's hand waits at
    the hand-over point.  Returns (core, events, diags, log of (time, joints, TCP, lag))."""
    core = ExecutorCore(arm=arm, config=cfg, obstacle=obstacle_box(0.14, 0.185))
    core.on_grasp(_grasps(), T0)
    t, events, diags, log = T0, [], [], []
    core.step(t)
    core.on_intent(_intent(undecided), t)
    while t < T0 + int(t_max_s * 1e9):
        if decide_after_s is not None and t == T0 + int(decide_after_s * 1e9):
            core.on_intent(_intent({"OHTH_screw": 0.99, "OHTH_screwdriver": 0.01}, "OHTH_screw"), t)
        core.step(t)
        for kind, m in core.drain():
            (events if kind == "task_status" else diags).append(m)
        log.append((t, core.follower.q.copy(), core.tcp_position.copy(), core.follower.lag))
        if any(e["event"] == "grasped" for e in events):
            break
        t += DT
    return core, events, diags, log


def test_an_undecided_hand_over_starts_the_arm_and_the_pick_up_comes_sooner(arm):
    """The intents of a screw-box reach sure of a hand-over but not of which tool: the arm
    turns toward the tools at once, and the decision 0.35 s later (the screw box's median
    wait in the cell) grasps the box sooner than the same decision from rest."""
    hedged, ev_h, diags, log = _run(arm, ExecutorConfig(), 0.35)
    still, ev_s, _, log_s = _run(arm, ExecutorConfig(hedge_mass=None), 0.35)
    assert any(d["code"] == "hedge" for d in diags)
    # before the decision: moving, toward the weighted approach point
    before = [(t, q, p) for t, q, p, _ in log if t < T0 + 350_000_000]
    target = 0.6 * BOX + 0.4 * DRIVER + [0.0, 0.0, hedged.cfg.approach_height]
    assert np.max(np.abs(before[-1][1] - before[0][1])) > 0.05
    assert np.linalg.norm(before[-1][2] - target) < np.linalg.norm(before[0][2] - target) - 0.02
    assert all(np.max(np.abs(q - log_s[0][1])) < 1e-9 for t, q, _, _ in log_s if t < T0 + 350_000_000)

    def grasped(events):
        return next(e["stamp_ns"] for e in events if e["event"] == "grasped")

    assert hedged.held_object == still.held_object == "screw_box"
    gain_s = (grasped(ev_s) - grasped(ev_h)) / 1e9
    assert gain_s > 0.1, gain_s
    assert not [d for d in diags if d["level"] in ("warning", "error")], diags


def test_a_hedge_no_decision_follows_goes_back_home(arm):
    cfg = replace(ExecutorConfig(), hedge_timeout_ns=1_000_000_000)
    core, events, diags, log = _run(arm, cfg, None, t_max_s=6.0)
    codes = [d["code"] for d in diags]
    assert codes.index("hedge") < codes.index("hedge_expired")
    assert max(np.linalg.norm(p - log[0][2]) for _, _, p, _ in log) > 0.1  # it had gone
    assert core.task is None and core.follower.at_rest
    np.testing.assert_allclose(core.tcp_position, core.home_pose[0], atol=0.01)


@pytest.mark.parametrize("home", [False, True])
def test_a_new_box_on_the_way_of_the_hedge_or_home_stops_the_arm(arm, home):
    """The hedge and the move home after it run with no task: a box that comes on their
    way re-checks them all the same, and the arm stops smoothly instead of going on into
    it (30 mm inside the box, the protective stop latched, when only a task's motion was
    re-checked)."""
    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    core.on_grasp(_grasps(), T0)
    t = T0
    core.step(t)
    t += 10_000_000
    core.on_intent(_intent(UNDECIDED), t)
    if home:  # the hedge has ended and no task came: on the way back home
        while core.follower.traj is None or core.follower.traj.end_ns > t or not core.follower.at_rest:
            core.step(t)
            t += 10_000_000
        t = max(t, core._hedge_ns + core.cfg.hedge_timeout_ns)
        core.step(t)
        assert core._hedge_ns is None and core.follower.traj is not None and core.follower.traj.end_ns > t
    traj = core.follower.traj
    assert core.task is None and traj is not None
    for _ in range(25):
        core.step(t)
        t += 10_000_000
    end = core.arm.fk(traj.q[-1])[0]
    core.arm.set_joints(core.follower.q)
    assert not core.follower.at_rest
    core.on_obstacle({"detected": True, "center": [float(v) for v in end], "size": [0.10, 0.10, 0.10],
                      "confidence": 1.0, "seq": 2}, t)
    diags = [m for k, m in core.drain() if k == "diagnostic"]
    assert any(d["code"] == "stopped_for_obstacle" and "no task" in d["message"] for d in diags), diags
    assert core.follower.stopping
    least = np.inf
    for _ in range(200):
        core.step(t)
        t += 10_000_000
        least = min(least, core.scene.clearances(core.follower.q, core.cfg.safety)["obstacle"][0])
    assert not core.pstop.active, core.pstop.reason
    assert core.follower.at_rest and least > core.cfg.live_min_clearance


def test_no_hedge_while_something_is_held_or_a_fetch_is_as_likely(arm):
    for cfg, probs in [(ExecutorConfig(prepare="cloth"), UNDECIDED),
                       (ExecutorConfig(), {"OHTH_screw": 0.5, "OHTR_screwdriver": 0.5})]:
        core = ExecutorCore(arm=arm, config=cfg, obstacle=obstacle_box(0.14, 0.185))
        core.on_grasp(_grasps(), T0)
        if cfg.prepare:
            core.held_object = "cloth"  # (as after the preparation)
        q0 = core.follower.q.copy()
        t = T0
        for _ in range(50):
            core.on_intent(_intent(probs), t)
            core.step(t)
            t += DT
        assert not [d for _, d in core.drain() if d.get("code") == "hedge"]
        np.testing.assert_array_equal(core.follower.q, q0)


def test_a_pick_up_decided_on_the_way_goes_on_at_the_arms_speed(arm):
    """Decided while the hedge moves, the pick-up's route starts on the TCP's course at its
    speed (timed by TOPP-RA from it): the arm does not brake to start it."""
    core, events, diags, log = _run(arm, ExecutorConfig(), 0.35, t_max_s=0.36)
    speed = np.linalg.norm(log[-1][2] - log[-2][2]) / (DT * 1e-9)  # (the decision came in the last step)
    traj = core.follower.traj
    p = arm.tcp_positions(traj.q[:3])
    dt = np.diff(traj.times_ns[:3]) * 1e-9
    start_speed = np.linalg.norm(p[1] - p[0]) / dt[0]
    assert speed > 0.2 and abs(start_speed - speed) < 0.15 * speed, (speed, start_speed)
    assert core.task == "OHTH_screw"
    # and the arm keeps to it: not blended in from the hedge's reference, which goes on
    # elsewhere (0.043 rad behind its reference when it was; 0.012 now)
    _, _, _, log = _run(arm, ExecutorConfig(), 0.35)
    assert max(lag for t, _, _, lag in log if t >= T0 + 350_000_000) < 0.025


def test_a_pick_up_behind_the_arms_course_starts_once_the_arm_has_stopped(arm):
    """Hedging toward the screwdriver, the screw box decided behind the arm's course (cell
    run OHTH_screw seed 7): no route from the arm's speed can be timed, so the arm stops
    and the pick-up starts from rest.  Started as from rest while the arm still moved, the
    time-optimal move ran away from the arm (0.39 rad behind its reference, the TCP 8 cm
    off the checked path) and the live check stopped it 9 mm from the table."""
    toward_driver = {"OHTH_screwdriver": 0.999, "OHTH_screw": 0.001}
    core, events, diags, log = _run(arm, ExecutorConfig(), 0.35, undecided=toward_driver)
    decided = T0 + 350_000_000
    speed = np.linalg.norm(log[35][2] - log[34][2]) / (DT * 1e-9)
    assert speed > 0.1, speed  # decided while the arm moved
    assert any(d["code"] == "stop_to_turn" for d in diags), diags
    assert core.held_object == "screw_box" and not core.pstop.active
    assert max(lag for t, _, _, lag in log if t >= decided) < 0.03
    assert not [d for d in diags if d["level"] in ("warning", "error")], diags


def test_a_route_too_fast_to_start_on_is_refused_not_timed_from_rest(arm):
    from pickassist.executor_core.stages import _Failed

    core = ExecutorCore(arm=arm, obstacle=obstacle_box(0.14, 0.185))
    ahead = core.tcp_position + [0.0, -0.05, 0.0]
    with pytest.raises(_Failed, match="no timing of the route from the arm's speed"):
        core._move_to(BOX + [0.0, 0.0, 0.1], down_quat(), T0, "approach", via=[ahead], report=False,
                      start_speed=50.0)


def test_the_service_moves_only_for_a_decided_task_with_no_hedge():
    from services.executor.service import core_config, parser

    assert core_config(parser().parse_args([])).hedge_mass == ExecutorConfig().hedge_mass
    off = core_config(parser().parse_args(["--no-hedge", "--prepare", "cloth"]))
    assert off.hedge_mass is None and off.prepare == "cloth"
