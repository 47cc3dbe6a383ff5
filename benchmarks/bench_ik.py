"""Inverse kinematics per call: the closed-form UR5e solution against the numerical solver.

Prints ONE JSON object (times in microseconds).  The poses are what a plan check asks
for: a seeded path of ``--points`` TCP poses pointing down, from over the tool places to
the hand-over point, each solved from the previous solution (the executor's
:func:`~pickassist.executor_core.safety` check does the same per waypoint), and the same
poses each solved from the home posture (a plan's first waypoint, far from the seed).  Both methods
run in this process on the same poses, alternating per pass; the solutions' largest
joint difference and the worst position error of each are reported.  ``chain``: the seeded
path solved in one :meth:`UR5eArm.ik_chain` call against :meth:`UR5eArm.ik` pose by pose.

Usage: python benchmarks/bench_ik.py [--points N] [--passes P]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=400)
    ap.add_argument("--passes", type=int, default=4)
    args = ap.parse_args()
    from pickassist.cstdout import c_stdout_to_stderr
    from pickassist.geometry import CELL
    from pickassist.robot import HOME_Q, UR5eArm, down_quat

    with c_stdout_to_stderr():  # pybullet's URDF warnings
        arm = UR5eArm()
    top = CELL.table_top_z
    s = np.linspace(0.0, 1.0, args.points)
    path = np.stack([-0.15 + 0.45 * s, -0.35 + 0.6 * s, top + 0.05 + 0.3 * np.sin(np.pi * s)], axis=1)
    yaws = 0.5 * np.sin(3 * s)
    out = {"benchmark": "ik", "points": args.points, "passes": args.passes, "cpus": os.cpu_count()}
    for case in ("path", "from_home"):
        times = {"analytic": [], "numeric": []}
        sols, errs = {}, {}
        for k in range(args.passes):
            for method in (("analytic", "numeric") if k % 2 == 0 else ("numeric", "analytic")):
                arm._ik_cache.clear()
                seed, qs, es = HOME_Q.copy(), [], []
                for p, yaw in zip(path, yaws):
                    t = time.perf_counter()
                    r = arm.ik(p, down_quat(yaw), seed=seed, analytic=method == "analytic")
                    times[method].append((time.perf_counter() - t) * 1e6)
                    seed = r.q if case == "path" else HOME_Q.copy()
                    qs.append(r.q)
                    es.append(r.position_error)
                sols[method], errs[method] = np.array(qs), max(es)
        res = out[case] = {}
        for m, ts in times.items():
            res[m] = {"p50_us": float(np.percentile(ts, 50)), "p90_us": float(np.percentile(ts, 90)),
                      "p99_us": float(np.percentile(ts, 99)), "max_position_error_m": float(errs[m])}
        res["speedup_p50"] = res["numeric"]["p50_us"] / res["analytic"]["p50_us"]
        res["max_joint_difference_rad"] = float(np.max(np.abs(sols["analytic"] - sols["numeric"])))
    # the chain: the same seeded path solved by ik_chain in one call against ik() pose by
    # pose (the plan check and the moves' joint paths), cache cleared, alternating per pass
    quats = np.array([down_quat(yaw) for yaw in yaws])
    chain = {"ik_chain": [], "ik_per_pose": []}
    for k in range(args.passes):
        for method in (("ik_chain", "ik_per_pose") if k % 2 == 0 else ("ik_per_pose", "ik_chain")):
            arm._ik_cache.clear()
            t = time.perf_counter()
            if method == "ik_chain":
                qs_chain, failed = arm.ik_chain(path, quats, HOME_Q)
                assert failed is None
            else:
                seed, qs_pose = HOME_Q.copy(), []
                for p, o in zip(path, quats):
                    seed = arm.ik(p, o, seed=seed).q
                    qs_pose.append(seed)
            chain[method].append((time.perf_counter() - t) * 1e6 / len(path))
    out["chain"] = {m: {"median_us_per_pose": float(np.median(ts))} for m, ts in chain.items()}
    out["chain"]["speedup"] = out["chain"]["ik_per_pose"]["median_us_per_pose"] / \
        out["chain"]["ik_chain"]["median_us_per_pose"]
    out["chain"]["identical_solutions"] = bool(np.array_equal(qs_chain, np.array(qs_pose)))
    arm.close()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
