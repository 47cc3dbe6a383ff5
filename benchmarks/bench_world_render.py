"""Render rate of the simulated cameras at 320 x 240 (issue 4: camera/<name>/rgbd >= 15 Hz).

Prints one JSON object: for each renderer (EGL plugin, TinyRenderer), frames per second of
each camera alone and the CPU time a frame of it costs with its encoding (all threads: on
a machine without a GPU, EGL's llvmpipe rasterises on every core), of both cameras in turn
(one world step + two renders, the world service's loop), and of both including the JPEG
+ 16-bit PNG encoding the bus messages carry.  The hand moves along its demonstration and
the robot along a joint sweep, so nothing is cached between frames.

``--service`` instead measures what subscribers receive: a Zenoh router on 127.0.0.1 and
``python -m services.world`` (its default: one render worker process per camera) as
separate processes, counting ``camera/<name>/rgbd`` messages for ``--seconds``.

Usage: python benchmarks/bench_world_render.py [--frames N] [--scenario FILE]
       python benchmarks/bench_world_render.py --service [--seconds S] [--fps F] [--renderer R]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _cpu_s() -> float:
    """CPU time (user + system, s) of all this process's threads so far."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _bench(renderer: str, frames: int, scenario_path: Path) -> dict:
    from pickassist.robot import HOME_Q
    from pickassist.world_core.scenario import load_scenario
    from pickassist.world_core.sim import WorldSim

    sc = load_scenario(scenario_path)
    w = WorldSim(sc, 0, renderer=renderer)
    out: dict = {"renderer_id": int(w.scene.renderer)}
    try:
        def state(i):
            q = HOME_Q + 0.3 * np.sin(i / 10.0) * np.array([1, 0.3, -0.3, 0, 0.5, 0])
            w.on_robot_state({"joints": {"positions": q.tolist()}, "gripper": {"width": 0.05},
                              "held_object": None})
            w.step(int(sc.start_delay_s * 1e9 + i * 33_333_333))

        for name in w.cameras:
            w.render(name)  # warm-up
            t = time.perf_counter()
            for i in range(frames):
                state(i)
                w.render(name)
            out[f"{name}_fps"] = round(frames / (time.perf_counter() - t), 1)
            # what a frame costs the machine: CPU of every thread (llvmpipe rasterises on all cores)
            c = _cpu_s()
            for i in range(frames):
                state(i)
                w.camera_message(name, w.render(name), i)
            out[f"{name}_cpu_ms_per_frame_with_encoding"] = round((_cpu_s() - c) / frames * 1e3, 1)
        t = time.perf_counter()
        for i in range(frames):
            state(i)
            for name in w.cameras:
                w.render(name)
        out["both_fps"] = round(frames / (time.perf_counter() - t), 1)
        t = time.perf_counter()
        for i in range(frames):
            state(i)
            for name in w.cameras:
                w.camera_message(name, w.render(name), i)
        out["both_with_encoding_fps"] = round(frames / (time.perf_counter() - t), 1)
        # the world service's default: one worker process per camera, rendering in parallel
        from pickassist.world_core.render_pool import RenderPool

        pool = RenderPool(sc.obstacle, w.cameras, renderer=renderer)
        try:
            pool.render(w.scene.snapshot())  # warm-up (workers build their scenes)
            t = time.perf_counter()
            for i in range(frames):
                state(i)
                enc = pool.render(w.scene.snapshot())
                for name in w.cameras:
                    w.encoded_camera_message(name, *enc[name], i)
            out["both_parallel_workers_with_encoding_fps"] = round(frames / (time.perf_counter() - t), 1)
        finally:
            pool.close()
    finally:
        w.close()
    return out


def _bench_service(scenario: str, seconds: float, fps: float, renderer: str) -> dict:
    import subprocess
    import sys

    from pickassist.bus.runtime import Service
    from pickassist.bus.session import free_port
    from pickassist.bus.testing import RouterProcess, wait_until

    from pickassist.bus.keys import parse_key

    counts: dict[str, int] = {}

    def on_frame(payload, key, recv_ns):
        name = parse_key(key).fields["name"]
        counts[name] = counts.get(name, 0) + 1

    router = RouterProcess(free_port()).start()
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    sub = Service("bench_world", router.client_config())
    sub.subscribe("camera_frame", on_frame, raw=True, depth=64)  # (every camera)
    world = None
    try:
        world = subprocess.Popen([sys.executable, "-m", "services.world", "--connect", router.endpoint,
                                  "--scenario", scenario, "--fps", str(fps), "--renderer", renderer],
                                 env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        sub.start()
        wait_until(lambda: sum(counts.values()) > 20, 60.0)
        c0, t0 = dict(counts), time.monotonic()
        time.sleep(seconds)
        dt = time.monotonic() - t0
        return {f"{k}_hz": round((v - c0.get(k, 0)) / dt, 1) for k, v in sorted(counts.items())}
    finally:
        sub.stop()
        if world is not None:
            world.terminate()  # our own child, by its handle
            try:
                world.wait(10)
            except subprocess.TimeoutExpired:
                world.kill()
                world.wait(10)
        router.stop()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "ocwc_env5.json"))
    ap.add_argument("--service", action="store_true", help="measure the world service's published rate")
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--fps", type=float, default=25.0)
    ap.add_argument("--renderer", default="auto", choices=("auto", "egl", "tiny"))
    args = ap.parse_args()
    if args.service:
        res = {"mode": "service", "width": 320, "height": 240, "fps_asked": args.fps, "renderer": args.renderer,
               "cpus": os.cpu_count(), "scenario": Path(args.scenario).name}
        res.update(_bench_service(args.scenario, args.seconds, args.fps, args.renderer))
        res["load_avg_1min"] = round(os.getloadavg()[0], 2)
        print(json.dumps(res))
        return
    from pickassist.world_core.scene import has_gpu_render_node

    result = {"width": 320, "height": 240, "frames": args.frames, "cpus": os.cpu_count(),
              "load_avg_1min": round(os.getloadavg()[0], 2), "scenario": Path(args.scenario).name,
              "auto_renders_with": "egl" if has_gpu_render_node() else "tiny"}
    # pybullet's C code prints to file descriptor 1: keep stdout for the JSON alone
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    try:
        for r in ("egl", "tiny"):
            try:
                result[r] = _bench(r, args.frames, Path(args.scenario))
            except RuntimeError as exc:
                result[r] = {"error": str(exc)}
    finally:
        os.dup2(saved, 1)
        os.close(devnull)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
