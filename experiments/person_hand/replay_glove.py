"""Replay every run of a series through today's executor core and measure the replayed arm
against the person's glove at the recorded hand; one JSON line per run.

    PYTHONPATH=. python experiments/person_hand/replay_glove.py SERIES_DIR [RUN_PREFIX] > out.jsonl

Per run: the subtasks done, when each ended after the person's motion (s), the arm's least
distance to the glove (mm, negative inside; :mod:`pickassist.evaluation.glove`) and how
long it was inside, when the least came (s after the person), and where the TCP was
against the person's last hand when the held object was let go (m).  The live series'
reports measure the same in the world (``robot_to_hand``).
"""
import glob
import json
import sys

import numpy as np

from pickassist.bus.keys import key_for
from pickassist.evaluation.glove import robot_to_glove
from pickassist.executor_core.core import ExecutorCore
from pickassist.executor_replay import replay_executor
from pickassist.recording.reader import iter_messages
from pickassist.scenario_report import person_span

STATES = []  # the replayed arm at each control tick (robot/state's fields the glove needs)
_step = ExecutorCore.step


def step(self, now):
    r = _step(self, now)
    STATES.append({"stamp_ns": now, "joints": {"positions": list(self.follower.q)},
                   "gripper": {"width": self.gripper_width}, "tcp": self.tcp_position.copy(),
                   "held": self.held_object})
    return r


ExecutorCore.step = step


def main():
    prefix = sys.argv[2] if len(sys.argv) > 2 else ""
    for path in sorted(glob.glob(f"{sys.argv[1]}/{prefix}*/run.mcap")):
        STATES.clear()
        r = replay_executor(path)
        truths = [m.message for m in iter_messages(path, keys=(key_for("sim_truth"),), skip_invalid=True)]
        _, end_ns, hand_end = person_span(truths)
        glove = robot_to_glove(STATES[::2], truths)  # (every 20 ms)
        ends = {s["subtask"]: round((s["stamp_ns"] - end_ns) / 1e9, 2) for s in r.statuses if s["state"] == "done"}
        released = next((np.round(b["tcp"] - hand_end, 3).tolist() for a, b in zip(STATES, STATES[1:])
                         if a["held"] and not b["held"]), None)
        print(json.dumps({
            "run": path.split("/")[-2], "done": r.done(), "ends": ends,
            "glove_mm": None if glove is None else round(glove.least_m * 1e3, 1),
            "inside_s": None if glove is None else round(glove.inside_s, 2),
            "at_s": None if glove is None or glove.at_ns is None else round((glove.at_ns - end_ns) / 1e9, 2),
            "release_vs_hand": released,
            "failed": [d["message"][:120] for d in r.diagnostics
                       if d.get("code") in ("subtask_failed", "no_meeting_point")][:3]}), flush=True)


if __name__ == "__main__":
    main()
