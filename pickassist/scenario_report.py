"""What a scenario run achieved, read from its recording (issue: the cell end to end).

Pure: a list of recorded messages in, a report dict out.  The measures:

* ``recognised``: the first ``task/intent`` deciding the scenario's task, and the
  person's phase (``sim/truth``) at that moment;
* ``proactivity``: the person's phase when the robot started to move (first
  ``robot/state`` whose joints left, by more than 0.01 rad, where they rested when the
  task's first ``task/status`` came) — the paper's measure of how early the robot helps;
* ``prediction_error_at_start``: at that moment, the latest ``predict/human``'s endpoint
  against where the hand really ended (m);
* ``endpoint_error``: where the robot's tool ended relative to where it should have
  (fetch: the tool in the person's hand, by its pose; hand-over: over it, ``CELL.handover_robot_offset``; covering:
  the hand shifted by the cloth's width),
  at the end of the person's motion (m); ``endpoint_error_at_done`` the same when the
  robot's matching subtask ended (a hand-over's arm reaches the hand after the person);
* ``min_obstacle_distance``: the smallest distance of the tool centre point to the
  obstacle box over the run (m; the executor checks the whole arm, this is the TCP);
* ``robot_to_hand``: the robot's least distance (m) to the person's glove in the world,
  the link there, and how long some link was inside it (:mod:`pickassist.evaluation.glove`;
  the object held is not measured: a hand-over puts it in the hand);
* ``collisions``: ``diag/executor`` reports of a collision or protective stop;
* ``subtasks``: start and end of each subtask from ``task/status``;
* ``control_gaps``: the intervals between ``robot/state`` messages while the task ran
  (ms; the control loop's regularity);
* ``finished_after_person``: seconds between the end of the person's motion and the
  end of the robot's matching subtask (HO, FO or OC: the one planned with the person);
* ``object_outcome`` (recordings whose ``sim/truth`` says what the robot's gripper holds):
  whether the world's gripper ever took the task's object, and where it ended - in the
  person's hand (a hand-over: within 8 cm of it), put down away from the hand (a fetch:
  20 cm or more), let go (covering); a failed check when not (the executor's own
  statuses say what it did, the world what happened);
* ``service_exits`` (when the caller gives them): the services that died during the run
  (the launcher restarts them); a run with one is not a success (the cell did not work
  as one, and its recording may have a gap).
"""

from __future__ import annotations

from typing import Iterable, Mapping

import numpy as np

from pickassist.evaluation.glove import robot_to_glove
from pickassist.executor_core.tasks import TASK_OBJECT, TASKS
from pickassist.geometry import CELL, Box

__all__ = ["MATCHING_SUBTASKS", "analyse_run", "person_span"]

MOVE_THRESHOLD_RAD = 0.01
STILL_STEP_RAD = 1e-4
"""Largest joint change (rad) between two robot/state messages of an arm standing still:
the executor's rest speed, 0.01 rad/s, over its 10 ms control step."""
MATCHING_SUBTASKS = ("HO", "FO", "OC")
"""The subtasks whose motion the predictor's plans match to the person's (DESIGN §5)."""


def _joint_step(a: dict, b: dict) -> float:
    """Largest arm joint change (rad) from robot/state ``a`` to ``b``."""
    return float(np.max(np.abs(np.subtract(b["joints"]["positions"][:6], a["joints"]["positions"][:6]))))


def _truth_phase_at(truths: list[dict], stamp: int) -> float | None:
    """The person's phase at ``stamp`` from the nearest earlier sim/truth."""
    best = None
    for t in truths:
        if t["stamp_ns"] <= stamp:
            best = t
        else:
            break
    return None if best is None or best.get("phase") is None else float(best["phase"])


def _tool_error(task: str, states: list[dict], stamp_ns: int, truth: dict) -> float:
    """The TCP's distance (m) at ``stamp_ns`` (nearest ``robot/state``) from where the tool
    should be, in ``truth`` (the world's ``sim/truth`` then): at the tool in the hand (a
    fetch: the object's pose, the screwdriver's handle centre, where the world has it;
    the hand in older recordings), over the hand (a hand-over,
    ``CELL.handover_robot_offset``: the object over the open palm), or for covering the
    hand shifted by the cloth's width."""
    at = min(states, key=lambda s: abs(s["stamp_ns"] - stamp_ns))
    hand = np.asarray(truth["hand"], float)
    offset = {"OCWC": CELL.covering_robot_offset}.get(task, CELL.handover_robot_offset if "HO" in TASKS.get(task, ())
                                                       else (0.0, 0.0, 0.0))
    target = hand + np.asarray(offset, float)
    tool = (truth.get("objects") or {}).get(TASK_OBJECT.get(task), {}).get("position")
    if "FO" in TASKS.get(task, ()) and tool is not None:
        target = np.asarray(tool, float)
    return float(np.linalg.norm(np.array(at["ee_pose"]["position"]) - target))


def person_span(truths: list[dict]) -> tuple[int | None, int | None, np.ndarray | None]:
    """The person's motion in the world's ``sim/truth`` messages (in stamp order): the
    stamp of its first sample past phase 0, of its first at phase 1, and the hand there
    (None for what the messages do not reach)."""
    moving = [t for t in truths if t.get("phase") is not None and 0.0 < t["phase"]]
    ended = [t for t in truths if t.get("phase") is not None and t["phase"] >= 1.0]
    return (moving[0]["stamp_ns"] if moving else None, ended[0]["stamp_ns"] if ended else None,
            np.array(ended[0]["hand"]) if ended else None)


HANDED_OVER_M = 0.08
"""An object this close to the hand at the end was handed over (the world's own rule)."""
PUT_AWAY_M = 0.20
"""A fetched object this far from the hand at the end was taken away and put down."""


def _object_outcome(task: str, truths: list[dict]) -> dict | None:
    """What the world says became of the task's object (``object_outcome``), None for a
    recording without ``held_by_robot``."""
    obj = TASK_OBJECT.get(task)
    if obj is None or not any("held_by_robot" in t for t in truths):
        return None
    taken = any(t.get("held_by_robot") == obj for t in truths)
    last = truths[-1]
    pos = (last.get("objects") or {}).get(obj, {}).get("position")
    from_hand = None if pos is None else float(np.linalg.norm(np.subtract(pos, last["hand"])))
    held = last.get("held_by_robot") == obj
    if task.startswith("OHTH"):
        ok = taken and not held and from_hand is not None and from_hand <= HANDED_OVER_M
    elif task.startswith("OHTR"):
        ok = taken and not held and from_hand is not None and from_hand >= PUT_AWAY_M
    else:  # covering: the robot took the cloth's handle (before the task, prepared) and let go
        ok = taken and not held
    return {"object": obj, "taken": taken, "held_at_end": held, "from_hand_at_end_m": from_hand, "ok": ok}


LONG_CONTROL_GAP_NS = 45_000_000
"""A ``robot/state`` interval this long is a stall of the 100 Hz control loop (under 22 Hz)."""


def _control_gaps(states: list[dict], task_stamps: list[int], done_ns: int | None = None) -> dict | None:
    """Intervals between ``robot/state`` messages while the task ran (its first to last
    ``task/status``): median, p99 and longest (ms), and how many were
    :data:`LONG_CONTROL_GAP_NS` or longer.  The executor plans its own moves on its control
    thread, and a step that plans one publishes late.

    ``stalled_before_done_ms``: what the long intervals before ``done_ns`` (the matching
    subtask's end) lasted beyond the median one.  The step after a long one makes the
    lost time up in sub-steps (``ExecutorCore.step``), so a move planned in it starts at
    the planning step's stamp, as if planning took no time; an arm that waited for its
    planner would end its subtask up to this much later.
    """
    if not task_stamps or len(states) < 2:
        return None
    t = np.array([s["stamp_ns"] for s in states], dtype=np.int64)
    t = t[(t >= min(task_stamps)) & (t <= max(task_stamps))]
    if len(t) < 2:
        return None
    gaps = np.diff(t)
    median = float(np.median(gaps))
    long = gaps >= LONG_CONTROL_GAP_NS
    before = long if done_ns is None else long & (t[1:] <= done_ns)
    return {"median_ms": median * 1e-6, "p99_ms": float(np.percentile(gaps, 99)) * 1e-6,
            "max_ms": float(gaps.max()) * 1e-6, "long": int(long.sum()),
            "stalled_before_done_ms": float((gaps[before] - median).sum()) * 1e-6}


def services_died(report: dict) -> str:
    """``report``'s ``service_exits`` as text ("recorder x1, world x2"; empty if none)."""
    return ", ".join(f"{name} x{n}" for name, n in (report.get("service_exits") or {}).items())


def analyse_run(messages: Iterable, task: str, expected_subtasks: tuple[str, ...],
                service_exits: Mapping[str, int] | None = None) -> dict:
    """Report of one run; ``messages`` are :class:`~pickassist.recording.reader.RecordedMessage`
    (of every part of the recording, in any order); ``service_exits`` how often each
    service died while the cell ran, if known."""
    by_type: dict[str, list[dict]] = {}
    for m in messages:
        if m.message is not None and m.msg_type:
            by_type.setdefault(m.msg_type, []).append(m.message)
    truths = sorted(by_type.get("sim_truth", []), key=lambda t: t["stamp_ns"])
    states = sorted(by_type.get("robot_state", []), key=lambda s: s["stamp_ns"])
    intents = sorted(by_type.get("task_intent", []), key=lambda s: s["stamp_ns"])
    humans = sorted(by_type.get("human_prediction", []), key=lambda s: s["stamp_ns"])
    statuses = sorted(by_type.get("task_status", []), key=lambda s: s["stamp_ns"])
    diags = by_type.get("diagnostic", [])
    report: dict = {"task": task, "messages": {k: len(v) for k, v in sorted(by_type.items())}}
    if not truths:
        report["error"] = "no sim/truth in the recording"
        return report

    start_ns, end_ns, hand_end = person_span(truths)
    report["person"] = {"start_ns": start_ns, "end_ns": end_ns,
                        "duration_s": None if not (start_ns and end_ns) else (end_ns - start_ns) * 1e-9}

    decided = next((i for i in intents if i.get("decided") == task), None)
    wrong = sorted({i["decided"] for i in intents if i.get("decided") not in (None, task)})
    report["recognised"] = None if decided is None else {
        "stamp_ns": decided["stamp_ns"], "phase": _truth_phase_at(truths, decided["stamp_ns"])}
    report["wrong_decisions"] = wrong

    start_state = None
    if states:
        # Where the arm rested when the task started: a robot that prepared (picked up the
        # cloth before the person began) starts the task from there, not from home.
        t_task = next((s["stamp_ns"] for s in statuses if s.get("task") == task), None)
        before = [s for s in states if t_task is not None and s["stamp_ns"] <= t_task]
        i = len(before) - 1
        # A motion already under way then (the executor heading for the tools before the
        # decision, ExecutorConfig.hedge_mass) started where the arm last stood still.
        while i > 0 and _joint_step(before[i - 1], before[i]) > STILL_STEP_RAD:
            i -= 1
        ref = before[i] if before else states[0]
        under_way = bool(before) and i < len(before) - 1
        q0 = np.array(ref["joints"]["positions"][:6])
        start_state = next((s for s in states if s["stamp_ns"] >= ref["stamp_ns"]
                            and np.max(np.abs(np.array(s["joints"]["positions"][:6]) - q0))
                            > MOVE_THRESHOLD_RAD), None)
    if start_state is not None:
        stamp = start_state["stamp_ns"]
        report["proactivity"] = {"robot_start_ns": stamp, "person_phase": _truth_phase_at(truths, stamp),
                                 "before_the_task": under_way}
        before = [h for h in humans if h["stamp_ns"] <= stamp]
        if before and hand_end is not None:
            report["prediction_error_at_start"] = float(
                np.linalg.norm(np.array(before[-1]["mean"][-1]) - hand_end))
        else:
            report["prediction_error_at_start"] = None
    else:
        report["proactivity"] = None
        report["prediction_error_at_start"] = None

    # Where the tool should be at the end of the person's motion.
    if end_ns is not None and states and hand_end is not None:
        report["endpoint_error"] = _tool_error(task, states, end_ns,
                                               min(truths, key=lambda t: abs(t["stamp_ns"] - end_ns)))
    else:
        report["endpoint_error"] = None

    obstacle = truths[-1].get("obstacle")
    if obstacle and states:
        box = Box(np.array(obstacle["center"]), np.array(obstacle["size"]))
        tcps = np.array([s["ee_pose"]["position"] for s in states])
        report["min_obstacle_distance"] = float(box.distance(tcps).min())
    else:
        report["min_obstacle_distance"] = None
    glove = robot_to_glove(states, truths)
    report["robot_to_hand"] = None if glove is None else glove.as_dict()
    report["collisions"] = [d.get("message", "") for d in diags
                            if any(w in (d.get("code", "") + d.get("message", "")).lower()
                                   for w in ("collision", "protective"))]

    subtasks: dict[str, dict] = {}
    for s in statuses:
        if s.get("task") != task:
            continue
        entry = subtasks.setdefault(s["subtask"], {"start_ns": None, "end_ns": None, "state": None})
        if s["state"] == "running" and entry["start_ns"] is None:
            entry["start_ns"] = s["stamp_ns"]
        if s["state"] in ("done", "failed", "aborted"):
            entry["end_ns"], entry["state"] = s["stamp_ns"], s["state"]
    for entry in subtasks.values():
        if entry["start_ns"] and entry["end_ns"]:
            entry["duration_s"] = (entry["end_ns"] - entry["start_ns"]) * 1e-9
    report["subtasks"] = subtasks
    done = [subtasks.get(n, {}).get("state") == "done" for n in expected_subtasks]
    report["completed"] = all(done)
    last_end = subtasks.get(expected_subtasks[-1], {}).get("end_ns") if expected_subtasks else None
    # The robot's part of the joint motion is its plan-following subtask (hand over, fetch,
    # cover): the one the predictor's plans time to the person's.  Putting the fetched tool
    # down afterwards (PD) and the release (CO-R, which waits for the person by definition)
    # come after it.
    main = next((n for n in expected_subtasks if n in MATCHING_SUBTASKS), None)
    main_end = subtasks.get(main, {}).get("end_ns") if main else None
    report["control_gaps"] = _control_gaps(states, [s["stamp_ns"] for s in statuses if s.get("task") == task],
                                           main_end)
    report["finished_after_person_s"] = None if not (main_end and end_ns) else (main_end - end_ns) * 1e-9
    if main_end and states:
        report["endpoint_error_at_done"] = _tool_error(task, states, main_end,
                                                       min(truths, key=lambda t: abs(t["stamp_ns"] - main_end)))
    else:
        report["endpoint_error_at_done"] = None
    report["released_at_ns"] = last_end
    checks = {
        "recognised": report["recognised"] is not None and not wrong,
        "completed": report["completed"],
        "no_collision": not report["collisions"],
        "clearance_2cm": report["min_obstacle_distance"] is None or report["min_obstacle_distance"] >= 0.02,
    }
    report["object_outcome"] = _object_outcome(task, truths)
    if report["object_outcome"] is not None:
        checks["object_outcome"] = report["object_outcome"]["ok"]
    if service_exits is not None:
        report["service_exits"] = {name: n for name, n in sorted(service_exits.items()) if n}
        checks["no_service_exit"] = not report["service_exits"]
    report["checks"] = checks
    report["success"] = all(checks.values())
    return report
