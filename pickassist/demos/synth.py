"""Seeded synthetic demonstration sets in the cell's frame (:mod:`pickassist.geometry`).

Two families, standing in for the paper's recordings (Qian et al., §5):

* :func:`synth_ocwc` — the covering task OCWC (Table 1 grid, §5.2-5.3): the person's hand
  sweeps a cloth along ``+y`` over the obstacle box, the robot holds the far edge.
* :func:`synth_assembly` / :func:`synth_assembly_all` — the push-button assembly tasks
  (§5.4, Tables 3-4): the person reaches out to receive the screwdriver or the box of
  screws, or hands the screwdriver back.

Generative model (all draws from ``numpy.random.default_rng([seed, family, env, demo])``,
so a set is a pure function of its arguments and one demo does not depend on how many
others are drawn):

*Path.*  A smooth curve from the shared start to the shared end (the paper's
Assumption 2), parameterised by the monotone axis.  OCWC: ``y`` runs from
``CELL.covering_y_span[0]`` to ``[1]``; ``z`` rises with a quintic smooth step
(:math:`6u^5 - 15u^4 + 10u^3`) from the rest height to a plateau at the box top plus a
clearance margin :math:`m \\sim U(0.03, 0.08)` m, which starts :math:`U(0.01, 0.03)` m
before the box's near edge and ends as far past its far edge, then falls back; the rise
starts after a short sideways run :math:`U(0, 0.04)` m; ``x`` bows by
:math:`b \\sin(\\pi u)`, :math:`b \\sim N(0, 0.012)` m (zero at both ends).  Assembly: a
straight reach from start to end with a sideways (world ``y``) bow :math:`N(0, 0.02)` m and an upward
bow :math:`U(0.02, 0.06)` m, both :math:`\\propto \\sin(\\pi u)`; the end (handover point)
varies by :math:`N(0, 0.025)` m per axis.

*Timing.*  Arc length follows a minimum-jerk profile (Flash & Hogan 1985)
:math:`s(\\tau) = L(10\\tau'^3 - 15\\tau'^4 + 6\\tau'^5)` of a monotone time warp
:math:`\\tau' = \\tau + (\\epsilon/\\pi)\\sin(\\pi\\tau)`, :math:`\\epsilon \\sim U(-0.25, 0.25)`
(the speed peak comes earlier or later).  OCWC duration :math:`T = L/\\bar v`, with the
path length :math:`L` (longer over bigger boxes) and a mean speed from a two-mode
mixture of how the person goes about it — 35 % careful, :math:`\\bar v` log-normal with
median 0.28 m/s, else brisk, median 0.42 m/s, both with log-sd 0.08 — slowed further by
:math:`1 + 1.5(h - 0.117)` for taller boxes (a higher lift is done more carefully).
Assembly durations are log-normal, median 1.35 s (handovers) or 1.55 s (fetch), log-sd
0.15.  Samples are at ``rate_hz`` from ``t = 0``; ``T`` is rounded to whole samples.

*Measurement.*  Progress along the path between samples is jittered multiplicatively
(:math:`\\Delta s_k e^{0.05 \\xi_k}`, renormalised to the same ends), a tracker's frame-time
jitter that keeps the monotone axis strictly monotone; the other human axes get additive
Gaussian noise, :math:`\\sigma = 2` mm.  The robot's columns are noise-free (encoder
readings).  OCWC robot = the person's true hand shifted by ``CELL.covering_robot_offset``
(paper §5.3, the robot holds the cloth's far edge); assembly robot = a minimum-jerk move
(same times) from above the tool's place to the hand's true endpoint.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from pickassist.demos.format import Demo, DemoSet
from pickassist.geometry import CELL, OBSTACLE_GRID, obstacle_box

__all__ = [
    "ASSEMBLY_TASKS",
    "HUMAN_COLUMNS",
    "ROBOT_COLUMNS",
    "synth_assembly",
    "synth_assembly_all",
    "synth_ocwc",
]

HUMAN_COLUMNS = ("hand_x", "hand_y", "hand_z")
ROBOT_COLUMNS = ("ee_x", "ee_y", "ee_z")
ASSEMBLY_TASKS = ("handover_screwdriver", "handover_screw", "fetch_screwdriver")

_NOISE_M = 0.002          # additive tracker noise on the non-monotone axes (m)
_PROGRESS_JITTER = 0.05   # log-sd of the per-sample progress jitter
_FAMILY = {"ocwc": 1, "handover_screwdriver": 2, "handover_screw": 3, "fetch_screwdriver": 4}


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (u * (6.0 * u - 15.0) + 10.0)


def _min_jerk(tau: np.ndarray) -> np.ndarray:
    """Minimum-jerk position profile :math:`10\\tau^3 - 15\\tau^4 + 6\\tau^5` on [0, 1]."""
    return tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)


def _times(duration: float, rate_hz: float) -> np.ndarray:
    n = max(int(round(duration * rate_hz)), 3)
    return np.arange(n + 1) / rate_hz


def _progress(rng: np.random.Generator, t: np.ndarray, warp: float) -> np.ndarray:
    """Fraction of the path covered at each sample, in [0, 1], strictly increasing.

    Minimum-jerk of a warped time (see module docstring), with multiplicative progress
    jitter renormalised so the ends stay at 0 and 1.
    """
    tau = t / t[-1]
    tau_w = tau + (warp / np.pi) * np.sin(np.pi * tau)  # d/dtau = 1 + warp cos(pi tau) > 0
    s = _min_jerk(tau_w)
    ds = np.diff(s) * np.exp(_PROGRESS_JITTER * rng.standard_normal(s.shape[0] - 1))
    out = np.concatenate([[0.0], np.cumsum(ds)])
    return out / out[-1]


def _arc_length_param(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Cumulative arc length of a densely sampled path normalised to [0, 1], and its length."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    c = np.concatenate([[0.0], np.cumsum(seg)])
    return c / c[-1], float(c[-1])


def _along(path: np.ndarray, frac: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points of a dense ``path`` (P, 3) at arc-length fractions ``s`` (T,)."""
    return np.column_stack([np.interp(s, frac, path[:, k]) for k in range(path.shape[1])])


def _ocwc_demo(seed: int, env_index: int, demo_index: int, width: float, height: float,
               rate_hz: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng([seed, _FAMILY["ocwc"], env_index, demo_index])
    box = obstacle_box(width, height)
    start, end = CELL.covering_start, CELL.covering_end
    y0, y1 = float(start[1]), float(end[1])
    z_rest = float(start[2])
    margin = rng.uniform(0.03, 0.08)
    lead = rng.uniform(0.01, 0.03)
    run_in, run_out = rng.uniform(0.0, 0.04, size=2)
    bow = rng.normal(0.0, 0.012)
    y_near = float(box.center[1] - width / 2.0 - lead)
    y_far = float(box.center[1] + width / 2.0 + lead)
    z_top = box.top_z + margin
    # Dense path as a graph over y.
    y = np.linspace(y0, y1, 4001)
    rise = _smoothstep((y - (y0 + run_in)) / (y_near - (y0 + run_in)))
    fall = _smoothstep((y - y_far) / ((y1 - run_out) - y_far))
    z = z_rest + (z_top - z_rest) * (rise - fall)
    u = (y - y0) / (y1 - y0)
    x = start[0] + bow * np.sin(np.pi * u)
    path = np.column_stack([x, y, z])
    frac, length = _arc_length_param(path)
    careful = rng.random() < 0.35
    v_mean = np.exp(rng.normal(np.log(0.28 if careful else 0.42), 0.08))
    v_mean /= 1.0 + 1.5 * (height - 0.117)
    t = _times(length / v_mean, rate_hz)
    s = _progress(rng, t, warp=rng.uniform(-0.25, 0.25))
    true = _along(path, frac, s)
    true[0], true[-1] = start, end
    # y is exactly the graph's parameter, so the progress keeps it strictly increasing.
    hand = true.copy()
    hand[:, [0, 2]] += rng.normal(0.0, _NOISE_M, size=(t.shape[0], 2))
    robot = true + np.asarray(CELL.covering_robot_offset)
    return t, hand, robot


def synth_ocwc(seed: int = 0, n_per_env: int = 10,
               grid: Sequence[tuple[float, float]] = OBSTACLE_GRID,
               rate_hz: float = 30.0) -> DemoSet:
    """The covering task OCWC on the paper's Table 1 grid (Qian et al., §5.2, Table 1).

    Parameters
    ----------
    seed : int
        Seed of every random draw.
    n_per_env : int
        Demonstrations per obstacle size (the paper: 10, so 90 in all).
    grid : sequence of (width, height)
        Obstacle sizes in metres, env1, env2, ... (default :data:`OBSTACLE_GRID`).
    rate_hz : float
        Sampling rate.

    Returns
    -------
    DemoSet
        Task ``"OCWC"``; demos ordered env1 demos 1..n, env2 n+1..2n, ...; human columns
        hand_x/y/z, robot ee_x/y/z, env ``[width, height]``, phase axis ``hand_y``.
    """
    if n_per_env < 1:
        raise ValueError("n_per_env must be at least 1")
    demos = []
    n = 0
    for e, (w, h) in enumerate(grid, start=1):
        for k in range(n_per_env):
            n += 1
            t, hand, robot = _ocwc_demo(seed, e, k, float(w), float(h), rate_hz)
            name = f"ocwc_env{e}_{n:02d}"
            demos.append(Demo(name=name, t=t, human=hand, robot=robot,
                              env=np.array([w, h], dtype=float), task="OCWC", csv=name + ".csv"))
    return DemoSet(task="OCWC", human_columns=HUMAN_COLUMNS, robot_columns=ROBOT_COLUMNS,
                   env_names=("width", "height"), demos=tuple(demos), phase_axis="hand_y")


# ----------------------------------------------------------------------------- assembly

def _assembly_layout(task: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(hand start, nominal hand end, robot start, median duration) of an assembly task."""
    z0 = CELL.table_top_z
    hx, hy, hz = CELL.handover_xyz
    if task == "handover_screwdriver":
        # The person reaches from the rest position to take the screwdriver, on the
        # screwdriver's side of the usual handover point.
        return (CELL.on_table(CELL.hand_rest_xy, 0.03), np.array([hx, hy + 0.10, hz]),
                CELL.on_table(CELL.screwdriver_xy, 0.12), 1.35)
    if task == "handover_screw":
        return (CELL.on_table(CELL.hand_rest_xy, 0.03), np.array([hx, hy - 0.10, hz - 0.03]),
                CELL.on_table(CELL.screw_box_xy, 0.10), 1.35)
    if task == "fetch_screwdriver":
        # The person holds the screwdriver at the work spot and hands it back, higher and
        # nearer the robot; the robot comes from above the screwdriver's empty place.
        return (np.array([0.50, 0.18, z0 + 0.10]), np.array([hx - 0.02, hy + 0.08, hz + 0.02]),
                CELL.on_table(CELL.screwdriver_xy, 0.15), 1.55)
    raise ValueError(f"unknown assembly task {task!r}; expected one of {ASSEMBLY_TASKS}")


def _reach(start: np.ndarray, end: np.ndarray, side_bow: float, up_bow: float) -> np.ndarray:
    """Dense straight reach with bows along world ``y`` and ``z`` only, so ``x`` stays
    strictly monotone between ends that differ in ``x``."""
    u = np.linspace(0.0, 1.0, 2001)[:, None]
    bump = np.sin(np.pi * u)
    return start + (end - start) * u + np.array([0.0, side_bow, up_bow]) * bump


ASSEMBLY_BOX_CLEARANCE = 0.06
"""Tool-centre-point clearance (m) a taught robot path keeps from the box on the table
(Table 1 env 5, in every assembly scenario's world): the gripper reaches ~3 cm around its
tool centre point, and the plan checks want 2 cm more."""


def _clear_of_box(path: np.ndarray, margin: float = ASSEMBLY_BOX_CLEARANCE) -> np.ndarray:
    """``path`` raised by the smallest bow ``dz sin(pi u)`` (1 cm steps) that keeps it
    ``margin`` from the box where it is not within ``margin`` at its ends already: the
    person teaching the robot lifts it over the box's corner rather than past it."""
    box = obstacle_box(*OBSTACLE_GRID[4])
    u = np.linspace(0.0, 1.0, len(path))
    inner = (u > 0.05) & (u < 0.95)
    bump = np.sin(np.pi * u)[:, None] * np.array([0.0, 0.0, 1.0])
    for k in range(31):
        lifted = path + 0.01 * k * bump
        if box.distance(lifted[inner]).min() >= margin:
            return lifted
    return lifted


def _assembly_demo(seed: int, task: str, k: int, rate_hz: float):
    rng = np.random.default_rng([seed, _FAMILY[task], 0, k])
    h_start, h_end_nominal, r_start, median_T = _assembly_layout(task)
    h_end = h_end_nominal + rng.normal(0.0, 0.025, size=3)
    path = _reach(h_start, h_end, rng.normal(0.0, 0.02), rng.uniform(0.02, 0.06))
    frac, _ = _arc_length_param(path)
    t = _times(np.exp(rng.normal(np.log(median_T), 0.15)), rate_hz)
    s = _progress(rng, t, warp=rng.uniform(-0.25, 0.25))
    true = _along(path, frac, s)
    true[0], true[-1] = h_start, h_end
    hand = true.copy()
    hand[:, 1:] += rng.normal(0.0, _NOISE_M, size=(t.shape[0], 2))  # x is the phase axis
    r_path = _clear_of_box(_reach(r_start, h_end, rng.normal(0.0, 0.02), rng.uniform(0.03, 0.08)))
    r_frac, _ = _arc_length_param(r_path)
    robot = _along(r_path, r_frac, _min_jerk(t / t[-1]))
    robot[-1] = h_end
    return t, hand, robot


def synth_assembly(task: str, seed: int = 0, n_demos: int = 10, rate_hz: float = 30.0) -> DemoSet:
    """One push-button assembly task (Qian et al., §5.4; DESIGN.md Tables 3-4).

    ``task`` is ``"handover_screwdriver"`` (OHTH_screwdriver), ``"handover_screw"``
    (OHTH_screw) or ``"fetch_screwdriver"`` (OHTR_screwdriver).  The hand reaches towards
    the robot, so ``hand_x`` strictly decreases in every demo and is the phase axis
    (SUII handles a decreasing axis).  The robot moves from above the tool's place to
    where the hand ends.  ``env_names`` is empty.
    """
    if task not in ASSEMBLY_TASKS:
        raise ValueError(f"unknown assembly task {task!r}; expected one of {ASSEMBLY_TASKS}")
    if n_demos < 1:
        raise ValueError("n_demos must be at least 1")
    demos = []
    for k in range(n_demos):
        t, hand, robot = _assembly_demo(seed, task, k, rate_hz)
        name = f"{task}_{k + 1:02d}"
        demos.append(Demo(name=name, t=t, human=hand, robot=robot, env=np.zeros(0),
                          task=task, csv=name + ".csv"))
    return DemoSet(task=task, human_columns=HUMAN_COLUMNS, robot_columns=ROBOT_COLUMNS,
                   env_names=(), demos=tuple(demos), phase_axis="hand_x")


def synth_assembly_all(seed: int = 0, n_demos: int = 10, rate_hz: float = 30.0) -> DemoSet:
    """All three assembly tasks in one set (task ``"assembly"``), each demo labelled."""
    demos = []
    for task in ASSEMBLY_TASKS:
        demos.extend(synth_assembly(task, seed=seed, n_demos=n_demos, rate_hz=rate_hz).demos)
    return DemoSet(task="assembly", human_columns=HUMAN_COLUMNS, robot_columns=ROBOT_COLUMNS,
                   env_names=(), demos=tuple(demos), phase_axis="hand_x")
