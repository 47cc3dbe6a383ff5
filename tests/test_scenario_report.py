"""The scenario report's measures, on a hand-made recording with known answers."""

from types import SimpleNamespace

import numpy as np
import pytest

from pickassist.geometry import CELL
from pickassist.scenario_report import analyse_run

S = 1_000_000_000
T0 = 1000 * S
HAND_END = [0.3, 0.02, 0.98]
OVER_PALM = (np.array(HAND_END) + CELL.handover_robot_offset).tolist()
"""Where a hand-over's tool should be: over the palm."""


def _m(kind, msg):
    return SimpleNamespace(msg_type=kind, message=msg)


def _recording(decisions=(("OHTH_screwdriver", 0.3),), diag=None, robot_moves_at=0.4):
    msgs = []
    # the person moves from T0 + 1 s to T0 + 2 s (phase 0 -> 1), sampled every 10 ms
    for k in range(300):
        t = T0 + k * 10_000_000
        phase = float(np.clip((t - T0 - S) / S, 0.0, 1.0))
        msgs.append(_m("sim_truth", {"stamp_ns": t, "phase": phase, "hand": HAND_END,
                                     "obstacle": {"center": [0.1, 0.0, 0.83], "size": [0.3, 0.14, 0.185]}}))
        moving = t >= T0 + S + robot_moves_at * S
        q = [0.02 + 0.05 * (t - T0 - S - robot_moves_at * S) / S if moving else 0.0] + [0.0] * 5
        tcp = OVER_PALM if t >= T0 + 2 * S + S // 2 else [-0.1, 0.3, 0.9]
        msgs.append(_m("robot_state", {"stamp_ns": t, "joints": {"positions": q}, "ee_pose": {"position": tcp}}))
    for task, phase in decisions:
        msgs.append(_m("task_intent", {"stamp_ns": T0 + S + int(phase * S), "decided": task}))
    msgs.append(_m("human_prediction", {"stamp_ns": T0 + S + S // 2, "mean": [[0, 0, 0], [0.31, 0.02, 0.98]]}))
    for name, a, b in (("PUO", 1.35, 2.0), ("HO", 2.0, 2.5), ("CO-R", 2.5, 2.9)):
        msgs.append(_m("task_status", {"stamp_ns": T0 + int(a * S), "task": "OHTH_screwdriver",
                                       "subtask": name, "state": "running"}))
        msgs.append(_m("task_status", {"stamp_ns": T0 + int(b * S), "task": "OHTH_screwdriver",
                                       "subtask": name, "state": "done"}))
    if diag:
        msgs.append(_m("diagnostic", {"stamp_ns": T0 + 2 * S, "code": "protective_stop", "message": diag}))
    return msgs


def test_measures_of_a_successful_handover():
    r = analyse_run(_recording(), "OHTH_screwdriver", ("PUO", "HO", "CO-R"))
    assert r["recognised"]["phase"] == pytest.approx(0.3, abs=0.011)
    assert r["proactivity"]["person_phase"] == pytest.approx(0.4, abs=0.021)
    assert r["prediction_error_at_start"] is None  # no prediction before the robot moved
    assert r["person"]["duration_s"] == pytest.approx(1.0, abs=0.011)
    # the matching subtask (HO) ended 0.5 s after the person; CO-R's end is not it
    assert r["finished_after_person_s"] == pytest.approx(0.5, abs=0.011)
    assert r["endpoint_error"] == pytest.approx(np.linalg.norm(np.subtract([-0.1, 0.3, 0.9], OVER_PALM)), abs=1e-9)
    assert r["endpoint_error_at_done"] == pytest.approx(0.0, abs=1e-9)  # over the palm when HO ended
    assert r["completed"] and r["success"] and not r["wrong_decisions"]
    # robot/state every 10 ms from the task's first status (1.35 s) to its last (2.9 s)
    assert r["control_gaps"] == pytest.approx({"median_ms": 10.0, "p99_ms": 10.0, "max_ms": 10.0, "long": 0,
                                               "stalled_before_done_ms": 0.0})


def test_a_stalled_control_loop_shows_in_the_control_gaps():
    """One robot/state 60 ms after the one before it (a control step that planned a move)
    while the task ran; one before the task started is not counted."""
    msgs = [m for m in _recording() if not (m.msg_type == "robot_state" and (
        T0 + 2 * S < m.message["stamp_ns"] < T0 + 2 * S + 60_000_000 or
        T0 + S // 2 < m.message["stamp_ns"] < T0 + S // 2 + 200_000_000))]
    gaps = analyse_run(msgs, "OHTH_screwdriver", ("PUO", "HO", "CO-R"))["control_gaps"]
    assert gaps["max_ms"] == pytest.approx(60.0) and gaps["long"] == 1 and gaps["median_ms"] == pytest.approx(10.0)
    # the stall came before HO ended (T0 + 2.5 s): 50 ms beyond the 10 ms period
    assert gaps["stalled_before_done_ms"] == pytest.approx(50.0)
    late = [m for m in _recording() if not (m.msg_type == "robot_state" and
                                            T0 + 2.6 * S < m.message["stamp_ns"] < T0 + 2.6 * S + 60_000_000)]
    after = analyse_run(late, "OHTH_screwdriver", ("PUO", "HO", "CO-R"))["control_gaps"]
    assert after["long"] == 1 and after["stalled_before_done_ms"] == 0.0  # during CO-R, after HO's end


def test_a_later_wrong_decision_or_a_protective_stop_is_a_failure():
    r = analyse_run(_recording(decisions=(("OHTH_screwdriver", 0.3), ("OCWC", 0.9))),
                    "OHTH_screwdriver", ("PUO", "HO", "CO-R"))
    assert r["wrong_decisions"] == ["OCWC"] and not r["checks"]["recognised"] and not r["success"]
    r = analyse_run(_recording(diag="protective stop: finger 4 mm from the table"),
                    "OHTH_screwdriver", ("PUO", "HO", "CO-R"))
    assert r["collisions"] and not r["checks"]["no_collision"] and not r["success"]


def test_a_service_that_died_during_the_run_is_a_failure_and_the_parts_may_come_in_any_order():
    """The launcher's exit counts: a run in which a service died (restarted or not) is not
    a success, and the report names the service; a recording in two parts (the restarted
    recorder's) gives the same measures as one."""
    msgs = _recording()
    whole = analyse_run(msgs, "OHTH_screwdriver", ("PUO", "HO", "CO-R"),
                        service_exits={"world": 0, "recorder": 0})
    assert whole["success"] and whole["checks"]["no_service_exit"] and whole["service_exits"] == {}
    parts = msgs[len(msgs) // 2:] + msgs[:len(msgs) // 2]
    died = analyse_run(parts, "OHTH_screwdriver", ("PUO", "HO", "CO-R"),
                       service_exits={"world": 0, "recorder": 1})
    assert died["service_exits"] == {"recorder": 1} and not died["checks"]["no_service_exit"]
    assert not died["success"]
    same = ("recognised", "proactivity", "finished_after_person_s", "endpoint_error", "subtasks")
    assert {k: died[k] for k in same} == {k: whole[k] for k in same}
    assert "no_service_exit" not in analyse_run(msgs, "OHTH_screwdriver", ("PUO", "HO", "CO-R"))["checks"]


def _with_world_grasp(msgs, held_from_s=None, held_until_s=None, object_at=None):
    """``msgs`` with sim/truth saying what the gripper holds (from ... until, s after T0)
    and, from ``held_until_s`` on, where the screwdriver is."""
    out = []
    for m in msgs:
        if m.msg_type == "sim_truth":
            t = (m.message["stamp_ns"] - T0) / S
            held = "screwdriver" if held_from_s is not None and held_from_s <= t < held_until_s else None
            objs = {"screwdriver": {"position": list(object_at if held_until_s is not None and t >= held_until_s
                                                     else [-0.12, 0.32, 0.88]), "orientation": [0, 0, 0, 1]}}
            m = _m("sim_truth", dict(m.message, held_by_robot=held, objects=objs))
        out.append(m)
    return out


def test_the_world_says_whether_the_object_was_really_handed_over():
    """The executor's statuses say it grasped and handed over; sim/truth says whether the
    world's gripper took the object and whether it ended in the person's hand."""
    subs = ("PUO", "HO", "CO-R")
    r = analyse_run(_with_world_grasp(_recording(), 1.8, 2.9, object_at=np.add(HAND_END, [0.0, 0.0, -0.03])),
                    "OHTH_screwdriver", subs)
    assert r["object_outcome"]["ok"] and r["object_outcome"]["taken"] and r["checks"]["object_outcome"]
    assert r["success"]
    never = analyse_run(_with_world_grasp(_recording()), "OHTH_screwdriver", subs)  # closed on nothing
    assert never["object_outcome"] == {"object": "screwdriver", "taken": False, "held_at_end": False,
                                       "from_hand_at_end_m": pytest.approx(0.526, abs=0.001), "ok": False}
    assert not never["success"]
    dropped = analyse_run(_with_world_grasp(_recording(), 1.8, 2.9, object_at=[0.0, 0.2, 0.8]), "OHTH_screwdriver", subs)
    assert not dropped["object_outcome"]["ok"] and dropped["object_outcome"]["taken"]  # released away from the hand
    assert analyse_run(_recording(), "OHTH_screwdriver", subs)["object_outcome"] is None  # an older recording


def test_prediction_error_at_start_uses_the_last_prediction_before_the_robot_moved():
    r = analyse_run(_recording(robot_moves_at=0.7), "OHTH_screwdriver", ("PUO", "HO", "CO-R"))
    assert r["prediction_error_at_start"] == pytest.approx(0.01, abs=1e-9)


def test_a_robot_under_way_before_the_task_started_started_then():
    """The executor heads for the tools before the decision (ExecutorConfig.hedge_mass):
    the pick-up starts (phase 0.35) on an arm already moving since phase 0.2."""
    r = analyse_run(_recording(robot_moves_at=0.2), "OHTH_screwdriver", ("PUO", "HO", "CO-R"))
    assert r["proactivity"]["person_phase"] == pytest.approx(0.2, abs=0.021)
    assert r["proactivity"]["before_the_task"]
    assert not analyse_run(_recording(), "OHTH_screwdriver", ("PUO", "HO", "CO-R"))["proactivity"]["before_the_task"]


def test_no_truth_is_reported_not_raised():
    r = analyse_run([_m("robot_state", {"stamp_ns": T0, "joints": {"positions": [0.0] * 6}})],
                    "OCWC", ("PUO", "OC", "CO-R"))
    assert "error" in r and "sim/truth" in r["error"]


def test_a_fetchs_tool_error_is_against_the_tool_in_the_hand():
    """A fetch takes the tool by its handle, held out beside the palm: the TCP is measured
    against the tool's pose in ``sim/truth`` (the hand itself in recordings without it)."""
    from pickassist.scenario_report import _tool_error

    states = [{"stamp_ns": 10, "ee_pose": {"position": [0.30, 0.13, 0.99]}}]
    hand = [0.30, 0.02, 1.00]
    truth = {"stamp_ns": 10, "hand": hand, "objects": {"screwdriver": {"position": [0.30, 0.13, 0.98]}}}
    assert _tool_error("OHTR_screwdriver", states, 10, truth) == pytest.approx(0.01, abs=1e-9)
    old = {"stamp_ns": 10, "hand": hand}
    assert _tool_error("OHTR_screwdriver", states, 10, old) == pytest.approx(np.hypot(0.11, 0.01), abs=1e-9)
    # a hand-over's is still over the palm, whatever the objects
    assert _tool_error("OHTH_screwdriver", states, 10, truth) == pytest.approx(
        np.linalg.norm(np.subtract([0.30, 0.13, 0.99], np.add(hand, CELL.handover_robot_offset))), abs=1e-9)
