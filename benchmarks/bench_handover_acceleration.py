"""How much sooner a recorded run would end with faster joints: the executor replayed at
several joint acceleration limits.

The issue asks the robot to finish within 0.5 s of the person; the hand-overs end
1.7-2.5 s after the person at the cell's 5 rad/s^2 (``--acceleration-scale 2``, Universal
Robots' MoveIt limit).  This replays each recording's executor inputs (intents, plans,
grasps, box, hands, as recorded: the person does not react to the robot) through a fresh
:class:`~pickassist.executor_core.core.ExecutorCore` at each ``--scales`` (times the
URDF's 2.5 rad/s^2, for the plan checks and the follower alike;
:func:`~pickassist.executor_replay.replay_executor`), and reports when the plan-following
subtask (HO, FO or OC) ended after the person's motion (``sim/truth`` phase 1), the
subtasks that failed, and the TCP's least distance to the box.  The 0.75 m/s TCP speed
limit and the joints' 3.14 rad/s stay as they are.

    python benchmarks/bench_handover_acceleration.py [RUN.mcap ...] [--scales 2,3,4,6]

Without recordings it replays the regression recording of a screwdriver hand-over
(``tests/recordings/OHTH_screwdriver.mcap``).  Prints one JSON object: per scale and task the
median, least and largest end after the person and how many were within 0.5 s, and per
run the same figures.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DEFAULT_RECORDING = Path(__file__).resolve().parents[1] / "tests" / "recordings" / "OHTH_screwdriver.mcap"
URDF_ACCELERATION = 2.5  # rad/s^2, the URDF's limit the scale multiplies


def replay_one(path: str, scale: float) -> dict:
    """One recording replayed at one acceleration scale: its matching subtask's end after
    the person (s), the failed subtasks, the least TCP-box distance."""
    from pickassist.bus.keys import key_for
    from pickassist.cstdout import c_stdout_to_stderr
    from pickassist.executor_replay import replay_executor
    from pickassist.recording.reader import iter_messages
    from pickassist.scenario_report import MATCHING_SUBTASKS, person_span

    truths = sorted((m.message for m in iter_messages(path, keys=(key_for("sim_truth"),), skip_invalid=True)),
                    key=lambda t: t["stamp_ns"])
    _, person_end, _ = person_span(truths)
    with c_stdout_to_stderr():  # pybullet's URDF warnings
        rep = replay_executor(path, acceleration_scale=scale)
    task = next((t["task"] for t in truths if t.get("task")), None)
    ends = [s["stamp_ns"] for s in rep.statuses
            if s["task"] == task and s["subtask"] in MATCHING_SUBTASKS and s["state"] == "done"]
    after = None if not (ends and person_end) else round((ends[0] - person_end) * 1e-9, 3)
    return {"recording": str(path), "task": task, "scale": scale,
            "acceleration_rad_s2": round(scale * URDF_ACCELERATION, 2), "done_after_person_s": after,
            "failed": [s["subtask"] for s in rep.statuses if s["state"] == "failed"],
            "min_box_distance_m": None if rep.min_box_distance is None else round(rep.min_box_distance, 4)}


def summary(rows: list[dict]) -> dict:
    ends = [r["done_after_person_s"] for r in rows if r["done_after_person_s"] is not None]
    out = {"runs": len(rows), "ended": len(ends), "failed_runs": sum(1 for r in rows if r["failed"])}
    if ends:
        out.update(median_s=round(statistics.median(ends), 3), min_s=min(ends), max_s=max(ends),
                   within_0_5_s=sum(1 for e in ends if e <= 0.5))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recordings", nargs="*", default=[str(DEFAULT_RECORDING)])
    ap.add_argument("--scales", default="2,3,4,6", help="acceleration scales (x 2.5 rad/s^2), comma-separated")
    args = ap.parse_args(argv)
    try:
        scales = [float(s) for s in args.scales.split(",") if s.strip()]
    except ValueError:
        ap.error(f"--scales {args.scales!r}: give numbers, e.g. 2,3,4,6")
    missing = [p for p in args.recordings if not Path(p).is_file()]
    if missing:
        ap.error(f"no such recording: {', '.join(missing)}")
    rows = [replay_one(p, s) for s in scales for p in args.recordings]
    tasks = sorted({r["task"] for r in rows if r["task"]})
    by_scale = {f"{s:g}": {"acceleration_rad_s2": round(s * URDF_ACCELERATION, 2),
                           **{t: summary([r for r in rows if r["scale"] == s and r["task"] == t]) for t in tasks}}
                for s in scales}
    print(json.dumps({"benchmark": "handover_acceleration", "target_after_person_s": 0.5,
                      "by_scale": by_scale, "runs": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
