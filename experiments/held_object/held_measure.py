"""Main's checks (fingers wide open, nothing held), with the held object's least distance to
the obstacle box measured along the executed motion (extents from sim/truth)."""
import sys, json, glob
sys.argv += []
exec(open("/tmp/s29/replay_ext.py").read().split("for p in sorted")[0])
import numpy as np, pybullet as pb
from pickassist.executor_core.safety import HeldObject
from pickassist.robot.model import TCP_LINK
ExecutorCore._fingers_for_checks = lambda self: None
MEAS = {}
def grasped(self, obj, now):
    self.held_object = obj; self.held_orientation = self._tcp_o.copy()
    self._event("grasped", f"holding {obj}", now)
    ext = self.extents.get(obj)
    self._probe = None if ext is None else HeldObject.seen(obj, ext, self._tcp, self._tcp_o)
def let_go(self, now):
    self._event("released", f"released {self.held_object}", now); self.held_object = None
    self._released_ns = now; self._probe = None
ExecutorCore._grasped = grasped; ExecutorCore._let_go = let_go
orig_step = ExecutorCore.step
def step(self, now):
    out = orig_step(self, now)
    h = getattr(self, "_probe", None)
    if h is not None and self.scene.obstacle is not None:
        b = self.scene.obstacle
        c = self.arm.cid
        if getattr(self, "_pb", None) is None or self._pb[0] is not h:
            col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=(h.size / 2).tolist(), physicsClientId=c)
            self._pb = (h, pb.createMultiBody(0.0, col, -1, physicsClientId=c))
        p, o = pb.multiplyTransforms(self._tcp.tolist(), self._tcp_o.tolist(), h.position.tolist(), h.orientation.tolist())
        pb.resetBasePositionAndOrientation(self._pb[1], p, o, physicsClientId=c)
        pts = pb.getClosestPoints(self._pb[1], self.scene._obstacle_body, 0.2, physicsClientId=c)
        d = min((pt[8] for pt in pts), default=0.2)
        k = (h.name, self.subtask)
        MEAS[k] = min(MEAS.get(k, 1.0), d)
    return out
ExecutorCore.step = step
for p in sorted(glob.glob(sys.argv[1] + "/*/run.mcap")):
    TRUTH[:] = [(m.message["stamp_ns"], m.message["objects"]) for m in iter_messages(p, keys=(key_for("sim_truth"),), skip_invalid=True)]
    MEAS.clear()
    r = replay_executor(p)
    print(json.dumps({"run": p.split("/")[-2], "done": r.done(), "held_min_mm": {f"{a}/{b}": round(v * 1e3, 1) for (a, b), v in MEAS.items()}}), flush=True)
