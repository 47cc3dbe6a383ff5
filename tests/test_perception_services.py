"""services/tracker, services/obstacle and services/grasp on a real router: world-rendered
frames in, hands/right, env/obstacle and grasp/pose out; liveliness; every bad frame is
reported on diag/<service> and skipped while the services keep running."""

import copy
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from pickassist.bus.codec import encode
from pickassist.bus.images import encode_jpeg, encode_png16
from pickassist.bus.runtime import Service
from pickassist.bus.session import open_session
from pickassist.bus.testing import wait_until
from pickassist.world_core.scenario import scenario_from_dict
from pickassist.world_core.sim import WorldSim
from services.grasp.service import GraspService
from services.obstacle.service import ObstacleService
from services.tracker.service import TrackerService

pytestmark = pytest.mark.router
ROOT = Path(__file__).resolve().parents[1]
NS = "t_perc"


class Collector:
    def __init__(self):
        self.lock = threading.Lock()
        self.msgs: dict[str, list] = {}

    def cb(self, name):
        def f(msg, key):
            with self.lock:
                self.msgs.setdefault(name, []).append(msg)
        return f

    def get(self, name):
        with self.lock:
            return list(self.msgs.get(name, []))


@pytest.fixture(scope="module")
def frames():
    """A few world frames of both cameras along a handover (with the truth)."""
    sc = scenario_from_dict({"task": "OHTH_screwdriver", "demo": {"source": "synth", "seed": 3, "index": 0},
                             "start_delay_s": 0.0})
    w = WorldSim(sc, 0, renderer="tiny")
    out = []
    try:
        for k, t in enumerate(np.linspace(0.0, 0.6, 6)):
            now = 1_000_000_000 + int(t * 1e9)
            w.step(now)
            out.append({"hand": dict(w.camera_message("hand", w.render("hand"), now), seq=k),
                        "scene": dict(w.camera_message("scene", w.render("scene"), now), seq=k),
                        "truth": w.truth(now)})
    finally:
        w.close()
    return out


def test_services_on_the_bus(zenoh_router, frames):
    cfg = zenoh_router.client_config()
    tracker = TrackerService(cfg, namespace=NS)
    obstacle = ObstacleService(cfg, namespace=NS, period_s=0.0)
    grasp = GraspService(cfg, namespace=NS, period_s=0.0)
    tester = Service("tester", cfg, namespace=NS)
    c = Collector()
    tester.subscribe("hand_observation", c.cb("hand"), side="right", latest=False)
    tester.subscribe("obstacle", c.cb("obstacle"), latest=False)
    tester.subscribe("grasp_set", c.cb("grasp"), latest=False)
    for svc in ("tracker", "obstacle", "grasp"):
        tester.subscribe("diagnostic", c.cb(f"diag_{svc}"), service=svc, latest=False)
    pub_hand = tester.publisher("camera_frame", name="hand", block=True)
    pub_scene = tester.publisher("camera_frame", name="scene", block=True)
    pub_intent = tester.publisher("task_intent", block=True)
    services = (tracker.service, obstacle.service, grasp.service, tester)
    for s in services:
        s.start()
    session = open_session(cfg, wait_s=5)
    try:
        def tokens():
            return {str(r.ok.key_expr) for r in session.liveliness().get(f"{NS}/pickassist/alive/*", timeout=2)}

        assert wait_until(lambda: {f"{NS}/pickassist/alive/{n}" for n in ("tracker", "obstacle", "grasp")}
                          <= tokens(), 10)
        pub_intent.publish({"stamp_ns": frames[0]["truth"]["stamp_ns"], "inputs": [{"key": "hands/right", "seq": 0}],
                            "probabilities": {"OHTH_screwdriver": 0.9}, "decided": "OHTH_screwdriver"})
        assert wait_until(lambda: grasp.task == "OHTH_screwdriver", 5)
        # one frame at a time: the tracker takes the newest frame (a latest-value ring), so
        # frames 50 ms apart lost one whenever a frame took longer (the suite under load:
        # 5 hands of 6 frames)
        for k, f in enumerate(frames):
            pub_hand.publish(copy.deepcopy(f["hand"]))
            assert wait_until(lambda: len(c.get("hand")) > k, 20), (k, len(c.get("hand")))
        pub_scene.publish(copy.deepcopy(frames[-1]["scene"]))
        assert wait_until(lambda: c.get("obstacle") and c.get("grasp"), 30)
        # hands/right follows the truth
        last = c.get("hand")[-1]
        assert last["detected"] and last["inputs"][0]["key"] == f"{NS}/camera/hand/rgbd"
        assert np.linalg.norm(np.array(last["position"]) - frames[-1]["truth"]["hand"]) < 0.03
        ob = c.get("obstacle")[-1]
        size = frames[-1]["truth"]["obstacle"]["size"]
        assert ob["detected"] and abs(ob["size"][1] - size[1]) < 0.01 and abs(ob["size"][2] - size[2]) < 0.01
        gs = c.get("grasp")[-1]
        keys = {i["key"] for i in gs["inputs"]}
        assert f"{NS}/camera/scene/rgbd" in keys and f"{NS}/task/intent" in keys
        sd = [o for o in gs["objects"] if o["object"] == "screwdriver"][0]["candidates"]
        assert sd and all(cand["part"] == "screw" for cand in sd)  # a handover: never the handle

        # bad frames: each one reported on diag/<service>, nothing published for it
        good = frames[-1]["hand"]
        bad = {
            "corrupt_color": dict(good, color=dict(good["color"], data=b"\xff\xd8 not a jpeg")),
            "empty_depth": dict(good, depth=dict(good["depth"], data=encode_png16(np.zeros((240, 320), np.uint16)))),
            "wrong_size": dict(good, color=dict(good["color"], data=encode_jpeg(np.zeros((120, 160, 3), np.uint8)))),
            "bad_intrinsics": dict(good, intrinsics=dict(good["intrinsics"], fx=0.0)),
        }
        n_hand = len(c.get("hand"))
        codes = lambda svc: {d["code"] for d in c.get(f"diag_{svc}")}  # noqa: E731
        for k, (code, msg) in enumerate(bad.items()):
            # camera frames are latest-value streams: one bad frame at a time
            stamp = good["stamp_ns"] + 10_000_000_000 * (k + 1)
            pub_hand.publish(dict(copy.deepcopy(msg), stamp_ns=stamp))
            pub_scene.publish(dict(copy.deepcopy(msg), camera="scene", stamp_ns=stamp))
            assert wait_until(lambda: all(code in codes(n) for n in ("tracker", "obstacle", "grasp")), 20), \
                (code, codes("tracker"), codes("obstacle"), codes("grasp"))
        # and one without intrinsics, which the runtime's schema check rejects first
        raw = copy.deepcopy(good)
        del raw["intrinsics"]
        session.put(f"{NS}/camera/hand/rgbd", encode("camera_frame", raw, validate=False))
        assert wait_until(lambda: "bad_input" in codes("tracker"), 10), codes("tracker")
        assert len(c.get("hand")) == n_hand  # skipped, not published
        # still running: a good frame afterwards is processed
        pub_hand.publish(dict(copy.deepcopy(good), stamp_ns=good["stamp_ns"] + 100_000_000_000, seq=99))
        assert wait_until(lambda: len(c.get("hand")) > n_hand, 10)
    finally:
        session.close()
        for s in reversed(services):
            s.stop()


@pytest.mark.parametrize("name", ["tracker", "obstacle", "grasp"])
def test_module_runs_and_answers_help(name):
    out = subprocess.run([sys.executable, "-m", f"services.{name}", "--help"], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0 and "--namespace" in out.stdout
