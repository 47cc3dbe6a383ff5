"""Robot self-filter figures: ms per cloud, points removed, box error with and without it.

Scene-camera frames are rendered first (not timed) along a hand-over of the screw box: the
TCP moves from above the screw box's place to over the obstacle box and down to 6 cm above
its top, the screw box in the gripper (grasped at mid-height), plus frames with the arm far
from the box (over the tool places).  Then the process is pinned to one CPU
(``os.sched_setaffinity``), OpenCV and OpenMP (open3d) use one thread, and per frame:

* ``filter_ms``: :meth:`~pickassist.perception.self_filter.RobotSelfFilter.mask` on the
  workspace crop of the cloud (what :class:`~pickassist.perception.obstacle.ObstacleEstimator`
  gives it), forward kinematics included; p50 / p99 / max over frames (target: <= 10 ms);
* ``filter_full_cloud_ms``: the same on the whole rendered cloud, not cropped, one call
  per frame (the figure ``tests/test_self_filter.py`` once asserted under 50 ms; the crop
  is what runs in the cell);
* ``fk_ms``: the forward-kinematics part alone (one ``getLinkStates`` call);
* ``points_removed``: median and max of the points removed per cloud;
* ``measure_ms``: the whole measurement with and without the filter (budget 150 ms);
* ``box_error_m``: largest of the size errors and the centre error against the true box,
  median and max, with and without the filter, for the frames with the arm near the box
  (TCP within 25 cm of the box top's centre) and for the rest;
* ``capsules``: how many capsules cover the links and the largest overshoot beyond the
  collision meshes (m; fingers and all links).

Prints one JSON object.  Usage: python benchmarks/bench_self_filter.py [--frames N]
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


def _frames(n: int):
    import pybullet as pb

    from pickassist.geometry import CELL
    from pickassist.perception.frames import decode_frame
    from pickassist.perception.lift import render_scene_frame
    from pickassist.perception.self_filter import RobotPose
    from pickassist.robot import down_quat
    from pickassist.world_core.scene import SCREW_BOX_SIZE, WorldScene
    from pickassist.world_core.sim import default_cameras

    cam = default_cameras()["scene"]
    s = WorldScene((0.14, 0.185), renderer="tiny")
    out = []
    try:
        top = s.obstacle.top_z
        width = SCREW_BOX_SIZE[1] - 0.004
        start = CELL.on_table(CELL.screw_box_xy, 0.20)
        over = np.array([0.16, 0.0, top + 0.15])
        low = np.array([0.16, 0.0, top + 0.06])
        path = [start + (over - start) * t for t in np.linspace(0.0, 1.0, max(n - n // 4 - 3, 2))]
        path += [over + (low - over) * t for t in np.linspace(0.25, 1.0, 3)]
        far = [CELL.on_table(CELL.screwdriver_xy, 0.15 + 0.03 * k) for k in range(n // 8)]
        far += [CELL.on_table(CELL.tool_return_xy, 0.15 + 0.03 * k) for k in range(n // 4 - n // 8)]
        grasped = False
        q = None
        for k, (tcp, held) in enumerate([(p, True) for p in path] + [(p, False) for p in far]):
            r = s.arm.ik(tcp, down_quat(0.0), seed=q)
            q = r.q
            s.set_robot(q, width if held else 0.085)
            if held and not grasped:
                p, _ = s.arm.link_pose("tcp")
                pb.resetBasePositionAndOrientation(s.objects["screw_box"], p.tolist(), [0, 0, 0, 1],
                                                   physicsClientId=s.cid)
                s.attach_to("screw_box", "gripper")
                grasped = True
            if not held and grasped:
                s.release("screw_box")
                grasped = False
            s.set_robot(q, width if held else 0.085)
            tcp_now, _ = s.arm.link_pose("tcp")
            frame = decode_frame(render_scene_frame(s, cam, stamp_ns=k, seq=k))
            near = float(np.linalg.norm(tcp_now - np.array([*s.obstacle.center[:2], top]))) < 0.25
            out.append((frame, RobotPose(k, k, q, width if held else 0.085, "screw_box" if held else None),
                        near))
        box = s.obstacle
    finally:
        s.close()
    return out, box


def _err(m, box) -> float:
    if not m.detected:
        return float("inf")
    return float(max(np.max(np.abs(m.size - box.size)), np.linalg.norm(m.center - box.center)))


def _stats(v) -> dict:
    v = np.asarray(v, float)
    return {"p50": round(float(np.median(v)), 4), "p99": round(float(np.quantile(v, 0.99)), 4),
            "max": round(float(v.max()), 4)}


def _bench(frames, box) -> dict:
    from pickassist.perception.obstacle import ObstacleConfig, ObstacleEstimator
    from pickassist.perception.self_filter import RobotSelfFilter

    cfg = ObstacleConfig()
    filt = RobotSelfFilter(margin=cfg.self_filter_margin)
    est = ObstacleEstimator(cfg, self_filter=filt)
    lo, hi = np.asarray(cfg.workspace_min), np.asarray(cfg.workspace_max)
    est.measure(frames[0][0])  # open3d's first call
    t_filter, t_full, t_fk, removed, t_with, t_without = [], [], [], [], [], []
    err = {True: {"with": [], "without": []}, False: {"with": [], "without": []}}
    for frame, robot, near in frames:
        full, _ = frame.points()
        pts = full[np.all((full >= lo) & (full <= hi), axis=1)]
        best = np.inf
        for _ in range(3):
            t = time.perf_counter()
            mk = filt.mask(pts, robot.joints, robot.gripper_width, robot.held_object)
            best = min(best, time.perf_counter() - t)
        t_filter.append(best * 1e3)
        removed.append(int(mk.sum()))
        t = time.perf_counter()
        filt.link_frames(robot.joints + 1e-6, robot.gripper_width)
        t_fk.append((time.perf_counter() - t) * 1e3)
        t = time.perf_counter()  # (other joints than those above: its forward kinematics included)
        filt.mask(full, robot.joints + 2e-6, robot.gripper_width, robot.held_object)
        t_full.append((time.perf_counter() - t) * 1e3)
        t = time.perf_counter()
        m_without = est.measure(frame)
        t_without.append((time.perf_counter() - t) * 1e3)
        t = time.perf_counter()
        m_with = est.measure(frame, robot)
        t_with.append((time.perf_counter() - t) * 1e3)
        err[near]["with"].append(_err(m_with, box))
        err[near]["without"].append(_err(m_without, box))
    fingers = [v for k, v in filt.overshoot.items() if "finger" in k or "knuckle" in k]

    def errs(d):
        return {k: {"median": round(float(np.median(v)), 4), "max": round(float(np.max(v)), 4),
                    "within_1cm": f"{int(np.sum(np.asarray(v) <= 0.01))}/{len(v)}"} for k, v in d.items()}

    return {
        "frames": len(frames), "frames_arm_near_box": int(sum(n for _, _, n in frames)),
        "filter_ms": _stats(t_filter), "filter_full_cloud_ms": _stats(t_full), "fk_ms": _stats(t_fk),
        "points_removed": {"median": int(np.median(removed)), "max": int(np.max(removed))},
        "measure_ms": {"with_filter": _stats(t_with), "without_filter": _stats(t_without)},
        "box_error_m": {"arm_near_box": errs(err[True]), "arm_elsewhere": errs(err[False])},
        "capsules": {"count": len(filt.capsules), "overshoot_fingers_max_m": round(max(fingers), 4),
                     "overshoot_all_max_m": round(max(filt.overshoot.values()), 4)},
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24, help="frames rendered (3/4 along the hand-over)")
    args = ap.parse_args()
    with c_stdout_to_stderr():  # pybullet and open3d print: stdout holds the JSON only
        frames, box = _frames(args.frames)
        result = {"benchmark": "bench_self_filter", **one_cpu(),
                  "load_1min": round(os.getloadavg()[0], 2), **_bench(frames, box)}
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
