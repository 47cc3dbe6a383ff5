"""Perception figures (issue 5): tracker frames/s on one core, obstacle ms per cloud, grasp ms.

Frames are rendered by the world's cameras first (not timed); then the process is pinned
to one CPU (``os.sched_setaffinity``), OpenCV and OpenMP (open3d) use one thread, and:

* ``tracker``: frames/s of :class:`~pickassist.perception.tracker.HandTracker` at 320 x 240
  over a handover demonstration, with and without the JPEG + PNG decoding; the median
  and maximum position error against ``sim/truth`` while the hand moves (target: >= 30
  frames/s, median <= 1.5 cm);
* ``obstacle``: ms per cloud of :class:`~pickassist.perception.obstacle.ObstacleEstimator`
  (median and max over the nine Table 1 sizes and one unseen size) and the width and
  height errors of each (targets: <= 150 ms, |error| <= 1 cm);
* ``grasp``: ms of :meth:`~pickassist.perception.grasp.GraspDetector.detect` for all three
  objects of the default scene, without a task and for a handover; CPU ms per frame (p50,
  p99) over ``--grasp-frames`` frames of the scene with every object shifted by up to
  5 mm and 1.5 mm depth noise; and the grasp service's frame path
  (:class:`services.grasp.service.GraspService`, no router) on a 12 s scene-camera stream
  of a handover at 5 frames/s (the person's hand moves, the objects do not): detections
  and CPU share of the stream with the scene gate, and with a detection every 0.5 s
  (the service before the gate).

``--lift N`` also runs N seeded lift trials per object (``pickassist.perception.lift``).

Prints one JSON object.  Usage: python benchmarks/bench_perception.py [--frames N] [--lift N]
[--grasp-frames N]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from _setup import one_cpu  # noqa: E402  (this folder: run as a script)

from pickassist.cstdout import c_stdout_to_stderr  # noqa: E402


def _frames_tracker(n: int):
    from pickassist.world_core.scenario import scenario_from_dict
    from pickassist.world_core.sim import WorldSim

    sc = scenario_from_dict({"task": "OHTH_screwdriver", "demo": {"source": "synth", "seed": 3, "index": 0},
                             "start_delay_s": 0.0})
    w = WorldSim(sc, 0, renderer="tiny")
    msgs, truth = [], []
    try:
        for k, t in enumerate(np.linspace(0.0, sc.hand.duration, n)):
            now = int(t * 1e9)
            w.step(now)
            msgs.append(dict(w.camera_message("hand", w.render("hand"), now), seq=k))
            truth.append(w.truth(now)["hand"])
    finally:
        w.close()
    return msgs, np.array(truth)


def _bench_tracker(msgs, truth, repeats: int = 3) -> dict:
    from pickassist.perception.frames import decode_frame
    from pickassist.perception.tracker import HandTracker

    frames = [decode_frame(m) for m in msgs]
    best_full = best_core = np.inf
    est = None
    for _ in range(repeats):
        tr = HandTracker()
        t0 = time.perf_counter()
        est = [tr.step(decode_frame(m)) for m in msgs]
        best_full = min(best_full, time.perf_counter() - t0)
        tr = HandTracker()
        t0 = time.perf_counter()
        for f in frames:
            tr.step(f)
        best_core = min(best_core, time.perf_counter() - t0)
    pos = np.array([e.position if e.detected else [np.nan] * 3 for e in est])
    err = np.linalg.norm(pos - truth, axis=1)
    moving = np.r_[False, np.linalg.norm(np.diff(truth, axis=0), axis=1) > 1e-3]
    return {"frames": len(msgs), "fps_with_decode": round(len(msgs) / best_full, 1),
            "fps_tracking_only": round(len(msgs) / best_core, 1),
            "detected": int(sum(e.detected for e in est)),
            "median_error_cm_moving": round(float(np.nanmedian(err[moving])) * 100, 3),
            "max_error_cm_moving": round(float(np.nanmax(err[moving])) * 100, 3)}


def _bench_obstacle() -> dict:
    from pickassist.geometry import OBSTACLE_GRID
    from pickassist.perception.frames import decode_frame
    from pickassist.perception.lift import render_scene_frame
    from pickassist.perception.obstacle import ObstacleEstimator
    from pickassist.world_core.scene import WorldScene
    from pickassist.world_core.sim import default_cameras

    cam = default_cameras()["scene"]
    sizes = list(OBSTACLE_GRID) + [(0.10, 0.22)]
    frames = []
    for size in sizes:
        s = WorldScene(size, renderer="tiny")
        try:
            frames.append((size, decode_frame(render_scene_frame(s, cam))))
        finally:
            s.close()
    est = ObstacleEstimator()
    est.measure(frames[0][1])  # first call imports open3d
    rows, times = [], []
    for size, f in frames:
        t0 = time.perf_counter()
        m = est.measure(f)
        times.append((time.perf_counter() - t0) * 1e3)
        rows.append({"w": size[0], "h": size[1], "dw_mm": round((m.size[1] - size[0]) * 1e3, 2),
                     "dh_mm": round((m.size[2] - size[1]) * 1e3, 2), "ms": round(times[-1], 1)})
    return {"ms_per_cloud_median": round(float(np.median(times)), 1), "ms_per_cloud_max": round(max(times), 1),
            "max_abs_dw_mm": max(abs(r["dw_mm"]) for r in rows), "max_abs_dh_mm": max(abs(r["dh_mm"]) for r in rows),
            "sizes": rows}


def _frames_scene_stream(duration_s: float = 12.0, fps: float = 5.0) -> list[dict]:
    """Scene-camera messages along a handover demonstration (the hand moves, the objects stay)."""
    from pickassist.world_core.scenario import scenario_from_dict
    from pickassist.world_core.sim import WorldSim

    sc = scenario_from_dict({"task": "OHTH_screwdriver", "demo": {"source": "synth", "seed": 3, "index": 0},
                             "start_delay_s": 0.0})
    w = WorldSim(sc, 0, renderer="tiny")
    msgs = []
    try:
        for k, t in enumerate(np.arange(0.0, duration_s, 1.0 / fps)):
            now = 1_000_000_000 + int(t * 1e9)
            w.step(now)
            msgs.append(dict(w.camera_message("scene", w.render("scene"), now), seq=k))
    finally:
        w.close()
    return msgs


def _bench_grasp_service(msgs: list[dict], detector) -> dict:
    """CPU of the grasp service's frame path on ``msgs``: gated, and detecting every 0.5 s."""
    import pickassist.perception.grasp as grasp_mod
    from pickassist.bus.keys import key_for
    from services.grasp.service import GraspService

    span = (msgs[-1]["stamp_ns"] - msgs[0]["stamp_ns"]) / 1e9
    out = {"stream_s": round(span, 1), "frames": len(msgs)}
    scene_key = key_for("camera_frame", name="scene")
    post_init = grasp_mod.GraspDetector.__post_init__
    grasp_mod.GraspDetector.__post_init__ = lambda self: setattr(self, "gripper", detector.gripper)
    try:
        # refresh_s=0: every frame looked at (at most one per min_interval_s) is detected on
        for label, refresh in (("gated", 5.0), ("every_0.5s", 0.0)):
            svc = GraspService(period_s=0.2, min_interval_s=0.5, refresh_s=refresh)
            sent = []
            svc.pub.publish = sent.append
            svc._on_intent({"seq": 0, "decided": "OHTH_screwdriver"}, key_for("task_intent"))
            first = None
            c0 = time.process_time()
            for m in msgs:
                svc._on_frame(m, scene_key)
                if first is None and sent:
                    first = time.process_time() - c0
            cpu = time.process_time() - c0
            out[label] = {"detections": len(sent), "cpu_s": round(cpu, 2), "cpu_share_pct": round(100 * cpu / span, 1),
                          "first_result_cpu_ms": round(first * 1e3, 1), "reasons": dict(svc.reasons)}
    finally:
        grasp_mod.GraspDetector.__post_init__ = post_init
    return out


def _bench_grasp(lift: int, n_frames: int) -> dict:
    import pybullet as pb

    from pickassist.perception.frames import decode_frame
    from pickassist.perception.grasp import GraspDetector
    from pickassist.perception.lift import lift_trials, render_scene_frame
    from pickassist.world_core.scene import WorldScene
    from pickassist.world_core.sim import default_cameras

    msgs = _frames_scene_stream()
    det = GraspDetector()
    det.warm_up()
    s = WorldScene(renderer="tiny")
    cam = default_cameras()["scene"]
    out: dict = {}
    try:
        f = decode_frame(render_scene_frame(s, cam))
        for label, task in (("no_task", None), ("handover", "OHTH_screwdriver")):
            ts = []
            for _ in range(3):
                t0 = time.perf_counter()
                res = det.detect(f, task=task)
                ts.append((time.perf_counter() - t0) * 1e3)
            out[f"ms_{label}"] = round(float(np.median(ts)), 1)
            out[f"candidates_{label}"] = {k: len(v) for k, v in res.items()}
        # CPU per frame over perturbed scenes (seeded shifts and depth noise)
        rng = np.random.default_rng(0)
        rest = {n: s.object_pose(n) for n in s.objects}
        cpu = []
        try:
            for k in range(n_frames):
                for name, (p0, o0) in rest.items():
                    d = rng.uniform(-0.005, 0.005, 2)
                    pb.resetBasePositionAndOrientation(s.objects[name], (p0 + [d[0], d[1], 0.0]).tolist(),
                                                       o0.tolist(), physicsClientId=s.cid)
                fk = decode_frame(render_scene_frame(s, cam, stamp_ns=k, seq=k, depth_noise_m=0.0015, rng=rng))
                for task in (None, "OHTH_screwdriver"):
                    c0 = time.process_time()
                    det.detect(fk, task=task)
                    cpu.append((time.process_time() - c0) * 1e3)
        finally:
            for name, (p0, o0) in rest.items():
                pb.resetBasePositionAndOrientation(s.objects[name], p0.tolist(), o0.tolist(), physicsClientId=s.cid)
        out["cpu_ms_per_frame"] = {"n": len(cpu), "p50": round(float(np.percentile(cpu, 50)), 1),
                                   "p99": round(float(np.percentile(cpu, 99)), 1)}
        out["service"] = _bench_grasp_service(msgs, det)
        if lift:
            out["lift"] = {}
            for name, task in (("screwdriver", "OHTH_screwdriver"), ("screw_box", "OHTH_screw"), ("cloth", "OCWC")):
                recs = lift_trials(name, lift, 0, det, task, s)
                out["lift"][name] = f"{sum(bool(r.result and r.result.success) for r in recs)}/{lift}"
    finally:
        s.close()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60, help="tracker frames along the demonstration")
    ap.add_argument("--lift", type=int, default=0, help="seeded lift trials per object (0: none)")
    ap.add_argument("--grasp-frames", type=int, default=10, help="perturbed scene frames for the grasp CPU figures")
    args = ap.parse_args()
    with c_stdout_to_stderr():  # pybullet and open3d print: stdout holds the JSON only
        msgs, truth = _frames_tracker(args.frames)
        result = {"benchmark": "bench_perception", **one_cpu(),
                  "tracker": _bench_tracker(msgs, truth), "obstacle": _bench_obstacle(),
                  "grasp": _bench_grasp(args.lift, args.grasp_frames), "load1": round(os.getloadavg()[0], 2)}
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
