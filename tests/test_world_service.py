"""services/world on a real router: camera frames and truth; the world follows robot/state.

The end-to-end test runs the world and the executor services with a scripted stand-in for
the tracker, grasp and predictor services: the robot picks up the screwdriver and hands it
to the simulated person.
"""

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from pickassist.bus import keys
from pickassist.bus.images import decode_jpeg, decode_png16
from pickassist.bus.runtime import Service
from pickassist.bus.testing import wait_until
from pickassist.executor_core.plans import concat_segments, plan_message, segment
from pickassist.robot import down_quat
from services.executor.service import ExecutorService
from services.world.service import WorldService

pytestmark = pytest.mark.router
ROOT = Path(__file__).resolve().parents[1]


class Collector:
    def __init__(self):
        self.lock = threading.Lock()
        self.msgs: dict[str, list] = {}

    def cb(self, name):
        def f(msg, key):
            with self.lock:
                self.msgs.setdefault(name, []).append((time.monotonic(), msg))
        return f

    def get(self, name):
        with self.lock:
            return list(self.msgs.get(name, []))


def test_world_publishes_frames_and_truth(zenoh_router):
    tester = Service("tester", zenoh_router.client_config(), namespace="t_w")
    c = Collector()
    tester.subscribe("camera_frame", c.cb("hand"), name="hand", latest=False)
    tester.subscribe("camera_frame", c.cb("scene"), name="scene", latest=False)
    tester.subscribe("sim_truth", c.cb("truth"))
    state_pub = tester.publisher("robot_state")
    # (the world's render worker processes start here: closed in the finally)
    world = WorldService(ROOT / "scenarios" / "ocwc_env5.json", zenoh_router.client_config(),
                         namespace="t_w", fps=20.0, camera_fps={"scene": 2.0})
    try:
        # the simulated world never waits for a slow subscriber (it stands in for reality)
        assert not world.pub_truth._block and not any(p._block for p in world.pubs.values())
        world.service.start()
        tester.start()
        assert wait_until(lambda: len(c.get("hand")) > 3, 15.0)
        assert wait_until(lambda: len(c.get("scene")) >= 7, 15.0)

        def stamps_and_seqs(name):  # (per seq: a frame dropped on the way skips one)
            msgs = [m for _, m in c.get(name)]
            stamps = np.array([m["stamp_ns"] for m in msgs])
            seqs = np.array([m["seq"] for m in msgs])
            assert np.all(np.diff(seqs) > 0) and np.all(np.diff(stamps) > 0), (name, seqs, stamps)
            return stamps, seqs

        # The frames' stamps (the world time each shows), not when they got here: each
        # camera's schedule is what is checked (FrameClock: frame k at t0 + k / fps, exactly
        # so in test_frame_clock.py).  A frame taken late by this loaded process (or by the
        # world's start: the first scene frames came 1.8 s, then 0.13 s apart, the clock
        # catching up) moves its own spacings only, not the median.  Each camera on its own
        # clock: the scene camera at its 2 Hz (0.5 s; its default is 5 Hz)...
        stamps, seqs = stamps_and_seqs("scene")
        scene_period = float(np.median(np.diff(stamps) / np.diff(seqs))) / 1e9
        assert 0.35 <= scene_period <= 0.7, (scene_period, np.diff(stamps) / 1e9, seqs)
        # ... and the hand camera not held to it: a steady stream at several frames per
        # scene frame (its 20 fps is measured by benchmarks/bench_world_render.py
        # --service; here the world shares this process and its cores with the test)
        stamps, seqs = stamps_and_seqs("hand")
        hand_gaps = np.diff(stamps) / np.diff(seqs) / 1e9
        assert np.median(hand_gaps) <= 0.2, hand_gaps
        _, frame = c.get("scene")[-1]
        rgb = decode_jpeg(frame["color"]["data"])
        depth = decode_png16(frame["depth"]["data"])
        assert rgb.shape == (240, 320, 3) and depth.shape == (240, 320) and depth.max() > 0
        assert frame["intrinsics"]["fx"] == 285.0
        _, truth = c.get("truth")[-1]
        assert truth["task"] == "OCWC" and truth["hand"] is not None
        # the world follows robot/state
        q = [0.3, -1.7, 1.8, -1.6, -1.57, 0.0]
        state_pub.publish({"stamp_ns": time.time_ns(), "joints": {"positions": q},
                           "ee_pose": {"position": [0, 0, 1], "orientation": [0, 0, 0, 1]},
                           "gripper": {"width": 0.04}, "held_object": None, "subtask": None, "mode": "idle"})
        assert wait_until(lambda: np.allclose(world.sim.scene.arm.q, q), 5.0)
    finally:
        tester.stop()
        world.service.stop()
        world.close()


@pytest.mark.slow
def test_end_to_end_handover_in_simulation(zenoh_router):
    cfg = zenoh_router.client_config()
    ex = ExecutorService(cfg, namespace="t_e2e")
    st = Service("stand_in", cfg, namespace="t_e2e")  # scripted tracker + grasp + predictor
    c = Collector()
    st.subscribe("sim_truth", c.cb("truth"))
    st.subscribe("robot_state", c.cb("state"))
    st.subscribe("task_status", c.cb("status"), latest=False)
    st.subscribe("diagnostic", c.cb("diag"), service="executor")
    hand_pub = st.publisher("hand_observation", side="right")
    grasp_pub = st.publisher("grasp_set")
    intent_pub = st.publisher("task_intent")
    plan_pub = st.publisher("robot_plan")
    src = [{"key": keys.key_for("camera_frame", "t_e2e", name="hand"), "seq": 0}]
    plan0 = {}

    def feed():
        truth = c.get("truth")
        state = c.get("state")
        if not truth:
            return
        _, tr = truth[-1]
        now = time.time_ns()
        hand_pub.publish({"stamp_ns": now, "inputs": src, "side": "right", "detected": True,
                          "position": tr["hand"], "confidence": 0.9})
        sd = tr["objects"]["screwdriver"]["position"]
        grasp_pub.publish({"stamp_ns": now, "inputs": src, "objects": [{"object": "screwdriver", "candidates": [
            {"pose": {"position": sd, "orientation": down_quat().tolist()}, "width": 0.032, "score": 0.9}]}]})
        intent_pub.publish({"stamp_ns": now, "inputs": src, "probabilities": {"OHTH_screwdriver": 0.95},
                            "decided": "OHTH_screwdriver"})
        if state and state[-1][1]["subtask"] == "HO":
            if not plan0:
                plan0.update(t=now, p=np.array(state[-1][1]["ee_pose"]["position"]))
            via = np.array([0.05, 0.15, 1.15])
            segs = concat_segments(segment(plan0["p"], via, down_quat(), down_quat(), plan0["t"], 1.8),
                                   segment(via, goal, down_quat(), down_quat(), plan0["t"] + int(1.8e9), 1.8))
            t, p, o, _ = segs
            keep = t >= now - 100_000_000
            if keep.sum() >= 2:
                plan_pub.publish(plan_message(t[keep], p[keep], o[keep], stamp_ns=now, seq=0,
                                              task="OHTH_screwdriver", inputs=src))

    st.every(0.05, feed)
    # (the world's render worker processes start here: closed in the finally)
    world = WorldService(ROOT / "scenarios" / "ohth_screwdriver.json", cfg, namespace="t_e2e", fps=15.0)
    try:
        goal = world.scenario.hand.positions[-1]  # (feed's, once the services run)
        for s in (world.service, ex.service, st):
            s.start()
        done = lambda: any(m["subtask"] == "CO-R" and m["state"] == "done" for _, m in c.get("status"))  # noqa: E731
        assert wait_until(done, 40.0), ([(m["subtask"], m["event"]) for _, m in c.get("status")],
                                        [m["message"] for _, m in c.get("diag")][:8])
        # the world shows the screwdriver in the person's hand
        assert world.sim.scene.attach["screwdriver"].parent == "hand"
        _, tr = c.get("truth")[-1]
        assert np.linalg.norm(np.array(tr["objects"]["screwdriver"]["position"]) - tr["hand"]) < 0.08
        events = [m["event"] for _, m in c.get("status")]
        assert events.index("grasped") < events.index("released")
    finally:
        for s in (st, ex.service, world.service):
            s.stop()
        world.close()


def _run_timers_until(svc, pred, limit_s):
    t_end = time.monotonic() + limit_s
    while not pred():
        assert time.monotonic() < t_end, "timed out"
        time.sleep(svc._run_timers())


@pytest.mark.parametrize("when", ["mid-frame", "idle"])
def test_a_dead_render_worker_stops_the_world_with_exit_status_1(when, caplog):
    """A render worker that died (with a frame in flight, or between frames) froze the
    world in a process still up: every 2 ms poll raised, no step, no truth, no frame of
    either camera, a traceback per call.  The world cannot go on without the camera: it
    says so once on diag/world and stops, exit status 1, for the launcher to restart it.
    (No session here: the diagnostic is counted as dropped; the next test has a router.)"""
    world = WorldService(ROOT / "scenarios" / "ohth_screwdriver.json", namespace="t_wdie", renderer="tiny")
    svc = world.service
    diag_key = svc._diag_pub.key
    try:
        _run_timers_until(svc, lambda: world.frames >= 4, 30.0)
        if when == "mid-frame":
            _run_timers_until(svc, lambda: world.pool.busy("scene"), 10.0)
        else:
            _run_timers_until(svc, lambda: not world.pool.busy("scene"), 10.0)
        worker = world.pool._procs["scene"]  # the pool's own child, by its handle
        worker.kill()
        worker.join(5.0)
        with caplog.at_level("ERROR", logger="pickassist.service.world"):
            _run_timers_until(svc, svc._stop.is_set, 10.0)
            for _ in range(200):  # the world does nothing more, and says nothing more
                svc._run_timers()
            frames = world.frames
            time.sleep(0.05)
            svc._run_timers()
        assert world.failed and svc.exit_status == 1 and world.frames == frames
        assert svc.counters.per_key[diag_key].dropped == 1  # one diagnostic
        assert svc.counters.callback_errors == 0
        errors = [r.getMessage() for r in caplog.records]
        assert len(errors) == 1 and "render_worker_died: render worker scene" in errors[0], errors
    finally:
        world.close()


def test_the_world_whose_render_worker_died_reports_it_and_its_run_returns_1(zenoh_router):
    cfg = zenoh_router.client_config()
    tester = Service("tester", cfg, namespace="t_wdie2")
    diags: list = []
    tester.subscribe("diagnostic", lambda msg, key: diags.append(msg), service="world")
    c = Collector()
    tester.subscribe("camera_frame", c.cb("scene"), name="scene", latest=False)
    world = WorldService(ROOT / "scenarios" / "ohth_screwdriver.json", cfg, namespace="t_wdie2", renderer="tiny")
    procs = list(world.pool._procs.values())
    rc: list = []
    runner = threading.Thread(target=lambda: rc.append(world.run()), daemon=True)
    try:
        tester.start()
        runner.start()
        assert wait_until(lambda: len(c.get("scene")) >= 2, 30.0)
        world.pool._procs["scene"].kill()  # the pool's own child, by its handle
        runner.join(15.0)
        assert rc == [1]
        assert wait_until(lambda: diags, 5.0)
        assert [(d["level"], d["code"]) for d in diags] == [("error", "render_worker_died")]
        assert "render worker scene" in diags[0]["message"] and "exit status 1" in diags[0]["message"]
        assert world.pool is None and not any(p.is_alive() for p in procs)  # (closed by run())
    finally:
        world.service.stop()
        runner.join(10.0)
        world.close()
        tester.stop()
