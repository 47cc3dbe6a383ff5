"""Replay every run of a series through ExecutorCore with grasp/pose extents made from the
run's sim/truth object poses (the recordings predate the extent); one JSON line per run.

    PYTHONPATH=. python experiments/held_object/replay_ext.py SERIES_DIR > out.jsonl
"""
import bisect, collections, glob, json, sys
import numpy as np, pybullet as pb
from pickassist.bus.keys import key_for
from pickassist.executor_core.core import ExecutorCore
from pickassist.executor_replay import replay_executor
from pickassist.perception.grasp import object_extent
from pickassist.perception.lift import object_shapes
from pickassist.recording.reader import iter_messages

def circle(r, z, n=16):
    a = np.linspace(0, 2*np.pi, n, endpoint=False)
    return np.c_[r*np.cos(a), r*np.sin(a), np.full(n, z)]

def local_points(name):
    s = object_shapes(name)
    if s["kind"] == "box":
        lx, ly, lz = s["size"]
        return np.array(np.meshgrid([-lx/2, lx/2], [-ly/2, ly/2], [-lz/2, lz/2])).reshape(3, -1).T
    if s["kind"] == "cylinder":
        r, L = s["radius"], s["length"]
        return np.vstack([circle(r, -L/2), circle(r, L/2)])
    (hr, hl), (sr, sl) = s["handle"], s["shaft"]
    return np.vstack([circle(hr, -hl/2), circle(hr, hl/2), circle(sr, hl/2), circle(sr, hl/2 + sl)])

TRUTH = []  # (stamp_ns, objects) of the run being replayed (load_truth)


def load_truth(path):
    """The run's sim/truth object poses, for the patched on_grasp."""
    TRUTH[:] = [(m.message["stamp_ns"], m.message["objects"])
                for m in iter_messages(path, keys=(key_for("sim_truth"),), skip_invalid=True)]


orig = ExecutorCore.on_grasp


def on_grasp(self, msg, now):
    """ExecutorCore.on_grasp with each object's extent made from its truth pose then."""
    i = bisect.bisect_right([t[0] for t in TRUTH], msg["stamp_ns"]) - 1
    if i >= 0:
        objs = TRUTH[i][1]
        msg = dict(msg, objects=[dict(o) for o in msg["objects"]])
        for o in msg["objects"]:
            pose = objs.get(o["object"])
            if pose is None: continue
            R = np.array(pb.getMatrixFromQuaternion(pose["orientation"])).reshape(3, 3)
            pts = local_points(o["object"]) @ R.T + np.asarray(pose["position"])
            o["extent"] = object_extent(pts).message()
    return orig(self, msg, now)
ExecutorCore.on_grasp = on_grasp


def main():
    for p in sorted(glob.glob(sys.argv[1] + "/*/run.mcap")):
        load_truth(p)
        r = replay_executor(p)
        diag = collections.Counter(d.get("code") for d in r.diagnostics)
        st = [(s["task"], s["subtask"], s["state"], s.get("stamp_ns")) for s in r.statuses]
        print(json.dumps({"run": p.split("/")[-2], "statuses": st, "diag": dict(sorted(diag.items())),
                          "held": [d["message"][:240] for d in r.diagnostics if "held" in d.get("message", "")][:12],
                          "min_box": None if r.min_box_distance is None else round(r.min_box_distance, 4)}), flush=True)


if __name__ == "__main__":
    main()
