"""The held object's least distance to the obstacle box in the world of each run of a live
series: its shape at its sim/truth pose (sampled on its surface) while the robot holds it,
per task.

    PYTHONPATH=. python experiments/held_object/held_live.py SERIES_DIR
"""
import glob
import pathlib
import sys

import numpy as np
import pybullet as pb

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from replay_ext import key_for, iter_messages, object_shapes  # noqa: E402

from pickassist.geometry import Box  # noqa: E402


def surface(name, n=24):
    s = object_shapes(name)
    g = np.linspace(-0.5, 0.5, 9)
    if s["kind"] == "box":
        size = np.asarray(s["size"], float)
        pts = np.array(np.meshgrid(g, g, g)).reshape(3, -1).T
        return pts[np.max(np.abs(pts), axis=1) >= 0.5] * size
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    parts = [(s["radius"], s["length"], 0.0)] if s["kind"] == "cylinder" else \
        [(s["handle"][0], s["handle"][1], 0.0), (s["shaft"][0], s["shaft"][1], (s["handle"][1] + s["shaft"][1]) / 2)]
    return np.vstack([np.c_[r * np.cos(a), r * np.sin(a), np.full(n, z0 + z * L)]
                      for r, L, z0 in parts for z in g])


least = {}
for path in sorted(glob.glob(sys.argv[1] + "/*/run.mcap")):
    run, d = path.split("/")[-2], np.inf
    for m in iter_messages(path, keys=(key_for("sim_truth"),), skip_invalid=True):
        t = m.message
        held, ob = t.get("held_by_robot"), t.get("obstacle")
        if not held or not ob or held not in t["objects"]:
            continue
        pose = t["objects"][held]
        R = np.array(pb.getMatrixFromQuaternion(pose["orientation"])).reshape(3, 3)
        pts = surface(held) @ R.T + np.asarray(pose["position"])
        box = Box(np.asarray(ob["center"], float), np.asarray(ob["size"], float), float(ob.get("yaw", 0.0)))
        d = min(d, float(np.min(box.distance(pts))))
    least.setdefault(run.rsplit("-", 1)[0], []).append((run.rsplit("-", 1)[1], round(d * 1e3, 1)))
for task, v in least.items():
    print(task, sorted(v, key=lambda x: x[1]))
