"""The held object's least distance to the obstacle box along the motion each run of a
series makes, each held object a box fixed to the TCP where the world fixed it (its extent
from sim/truth, replay_ext.py), per subtask; with ``--as-before``, under the checks as they
were before the held object was in them (fingers wide open, nothing held; today's meeting
points and moves otherwise).

    PYTHONPATH=. python experiments/held_object/held_measure.py [--as-before] SERIES_DIR > held.jsonl
"""
import glob
import json
import pathlib
import sys

import pybullet as pb

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from replay_ext import ExecutorCore, load_truth, replay_executor  # noqa: E402 (patches on_grasp)

from pickassist.executor_core.safety import HeldObject  # noqa: E402

MEAS = {}
real_grasped, real_let_go, real_step = ExecutorCore._grasped, ExecutorCore._let_go, ExecutorCore.step
AS_BEFORE = "--as-before" in sys.argv


def grasped(self, obj, now):
    if AS_BEFORE:  # held, not checked
        self.held_object, self.held_orientation = obj, self._tcp_o.copy()
        self._event("grasped", f"holding {obj}", now)
    else:
        real_grasped(self, obj, now)
    ext = self.extents.get(obj)
    self._probe = None if ext is None else HeldObject.seen(obj, ext, self._tcp, self._tcp_o)


def let_go(self, now):
    if AS_BEFORE:
        self._event("released", f"released {self.held_object}", now)
        self.held_object, self._released_ns = None, now
    else:
        real_let_go(self, now)
    self._probe = None


def step(self, now):
    out = real_step(self, now)
    h = getattr(self, "_probe", None)
    if h is not None and self.scene.obstacle is not None:
        c = self.arm.cid
        if getattr(self, "_pb", None) is None or self._pb[0] is not h:
            col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=(h.size / 2).tolist(), physicsClientId=c)
            self._pb = (h, pb.createMultiBody(0.0, col, -1, physicsClientId=c))
        p, o = pb.multiplyTransforms(self._tcp.tolist(), self._tcp_o.tolist(), h.position.tolist(),
                                     h.orientation.tolist())
        pb.resetBasePositionAndOrientation(self._pb[1], p, o, physicsClientId=c)
        pts = pb.getClosestPoints(self._pb[1], self.scene._obstacle_body, 0.2, physicsClientId=c)
        k = (h.name, self.subtask)
        MEAS[k] = min(MEAS.get(k, 1.0), min((pt[8] for pt in pts), default=0.2))
    return out


ExecutorCore._grasped, ExecutorCore._let_go, ExecutorCore.step = grasped, let_go, step
if AS_BEFORE:
    ExecutorCore._fingers_for_checks = lambda self: None
series = [a for a in sys.argv[1:] if not a.startswith("--")][0]
for path in sorted(glob.glob(series + "/*/run.mcap")):
    load_truth(path)
    MEAS.clear()
    r = replay_executor(path)
    print(json.dumps({"run": path.split("/")[-2], "done": r.done(),
                      "held_min_mm": {f"{a}/{b}": round(v * 1e3, 1) for (a, b), v in MEAS.items()}}), flush=True)
