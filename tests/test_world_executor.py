"""The executor core driving the world core, in simulated time, for every task.

No bus: the world's robot follows the executor's robot/state, a scripted stand-in plays
the tracker (the true hand), the grasp service (true object poses) and the predictor
(min-jerk plans through waypoints, timed with the person's motion).  Each task's
subtask sequence must complete and leave the world as the task intends.
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pickassist.executor_core.core import ExecutorCore
from pickassist.executor_core.plans import concat_segments, plan_message, segment
from pickassist.geometry import CELL
from pickassist.perception.grasp import grasp_quaternion
from pickassist.robot import down_quat
from pickassist.world_core.scenario import scenario_from_dict
from pickassist.world_core.sim import WorldSim

T0 = 2_000_000_000_000
DT = 10_000_000
SRC = [{"key": "camera/hand/rgbd", "seq": 0}]
GRASP_WIDTH = {"screwdriver": 0.032, "screw_box": 0.060, "cloth": 0.024}
PLAN_SUBTASK = {"OHTH_screwdriver": "HO", "OHTH_screw": "HO", "OHTR_screwdriver": "FO", "OCWC": "OC"}


def _grasps(truth, task):
    """grasp/pose for ``task`` from the true poses: a top-down grasp at each object, closing
    across the screwdriver's axis (along the stands, or held out in the hand across it)."""
    objs = []
    for name, width in GRASP_WIDTH.items():
        p = np.array(truth["objects"][name]["position"])
        o = down_quat()
        if name == "screw_box":
            p = p + [0, 0, 0.015]  # 15 mm below the box's top
        if name == "cloth":
            p = p + [0, 0, 0.015]
        if name == "screwdriver":
            axis = Rotation.from_quat(truth["objects"][name]["orientation"]).as_matrix()[:, 2]
            a = np.cross([0.0, 0.0, 1.0], axis)
            o = grasp_quaternion(a if a[1] <= 1e-9 else -a)  # (as the home orientation closes, along -y)
        held = truth.get("hand") is not None and np.linalg.norm(p - np.asarray(truth["hand"])) < 0.15
        objs.append({"object": name, "candidates": [
            {"pose": {"position": p.tolist(), "orientation": list(o)}, "width": width, "score": 0.9}],
            "clear_of_hand": bool(held)})  # (as the grasp service says of a tool the person holds)
    return {"schema_version": 1, "stamp_ns": truth["stamp_ns"], "seq": 0, "inputs": SRC, "task": task,
            "objects": objs}


def _legs(points, times_ns):
    segs = [segment(a, b, down_quat(), down_quat(), int(t0), (t1 - t0) * 1e-9, dt_s=0.08)
            for a, b, t0, t1 in zip(points[:-1], points[1:], times_ns[:-1], times_ns[1:])]
    return concat_segments(*segs)


def run_task(task, delay_s, t_max_s=45.0):
    sc = scenario_from_dict({"task": task, "obstacle": {"env": 5}, "start_delay_s": delay_s,
                             "demo": {"source": "synth", "seed": 0, "index": 0}})
    world = WorldSim(sc, T0, renderer="tiny")
    core = ExecutorCore(obstacle=world.scene.obstacle)
    hand_end = sc.hand.positions[-1]
    box_top = world.scene.obstacle.top_z
    off = np.asarray(CELL.covering_robot_offset)
    plan = {}
    t = T0
    try:
        while t < T0 + int(t_max_s * 1e9):
            world.step(t)
            truth = world.truth(t)
            if (t // DT) % 3 == 0:
                core.on_hand({"stamp_ns": t, "detected": True, "position": truth["hand"]}, t)
            if (t // DT) % 10 == 0:
                core.on_grasp(_grasps(truth, task), t)
                core.on_intent({"decided": task}, t)
            if core.subtask == PLAN_SUBTASK[task] and (t // DT) % 10 == 0:
                if not plan:
                    p0 = core.tcp_position
                    if task == "OCWC":
                        # timed with the person: the edges pass the box's sides together
                        ys = sc.hand.positions[:, 1]
                        tt = world.motion_start_ns + np.round((sc.hand.t - sc.hand.t[0]) * 1e9).astype(np.int64)
                        t_a, t_b = (int(np.interp(y, ys, tt)) for y in (-0.16, 0.16))
                        t_a = max(t_a, t + 1_500_000_000)
                        t_b = max(t_b, t_a + 1_500_000_000)
                        end = CELL.covering_end + off
                        pts = [p0, [end[0], -0.16, box_top + 0.09], [end[0], 0.16, box_top + 0.09], end]
                        times = [t, t_a, t_b, t_b + 1_500_000_000]
                    else:
                        goal = hand_end + ([0, 0, -0.03] if task == "OHTR_screwdriver" else [0, 0, 0])
                        via = np.array([0.02, 0.05, box_top + 0.2])
                        pts, times = [p0, via, goal], [t, t + 1_800_000_000, t + 3_600_000_000]
                    plan["traj"] = _legs(pts, times)
                tt, pp, oo, _ = plan["traj"]
                keep = tt >= t - 100_000_000
                if keep.sum() >= 2:
                    core.on_plan(plan_message(tt[keep], pp[keep], oo[keep], stamp_ns=t, seq=0, task=task,
                                              inputs=SRC), t)
            core.step(t)
            world.on_robot_state(core.state_message(t))
            out = core.drain()
            for kind, m in out:
                assert not (kind == "diagnostic" and m["level"] == "error"), m
            t += DT
            if core.completed and core.task is None and core.follower.at_rest:
                break
        world.step(t)
        return core, world
    except Exception:
        world.close()
        raise


def test_ohth_screwdriver_handed_to_the_person():
    core, world = run_task("OHTH_screwdriver", 4.0)
    try:
        assert core.completed == ["OHTH_screwdriver"]
        assert world.scene.attach["screwdriver"].parent == "hand"
        assert [e[1] for e in world.events] == ["grasped", "handed_over"]
    finally:
        world.close()


def test_ohtr_screwdriver_taken_back_and_put_on_its_place():
    core, world = run_task("OHTR_screwdriver", 1.0)
    try:
        assert core.completed == ["OHTR_screwdriver"]
        assert [e[1] for e in world.events] == ["grasped", "released"]
        p = np.array(world.truth()["objects"]["screwdriver"]["position"])
        np.testing.assert_allclose(p[:2], CELL.tool_return_xy, atol=0.01)
        assert abs(p[2] - (CELL.table_top_z + 0.055)) < 1e-6  # on the return place's stands
        np.testing.assert_allclose(core.follower.q, core.home_q, atol=0.01)  # home, the wrist unturned
    finally:
        world.close()


@pytest.mark.slow
def test_ocwc_cloth_covers_the_box():
    core, world = run_task("OCWC", 7.0)
    try:
        assert core.completed == ["OCWC"]
        s = world.scene
        assert [e[1] for e in world.events] == ["grasped", "released"]
        b = s.obstacle
        over = [r for r in s.cloth_layout if abs(r[1] - b.center[1]) <= b.size[1] / 2]
        assert over and all(abs(r[2] - (b.top_z + 0.003)) < 1e-6 for r in over)  # lying on the box top
    finally:
        world.close()
