"""Scenario files: which task the person does, which demonstration they play, which box.

A scenario is a JSON object::

    {
      "name": "ohth_screwdriver",
      "task": "OHTH_screwdriver",                 # a task of DESIGN section 5
      "obstacle": {"width": 0.14, "height": 0.185},   # or {"env": 5} (Table 1: env1..env9)
      "demo": {"source": "synth", "seed": 0, "index": 3},
      "start_delay_s": 2.0,                       # the hand waits this long, then moves
      "seed": 0,
      "robot": {"prepare": "cloth"}               # optional, see below
    }

``robot.prepare`` names an object the robot picks up and holds before the person starts
(the executor's ``--prepare``; the launcher passes it): for covering, the robot takes its
edge of the cloth, so that robot and person hold the cloth together when the person
starts (DESIGN section 5, "robot and person cover a box with a cloth together").

``demo.source`` is ``"synth"`` (the seeded sets of :mod:`pickassist.demos.synth`: OCWC
on the obstacle's Table 1 cell, the assembly tasks by name) or a path to a
``pickassist-demos/1`` folder, relative to the scenario file, with ``"name"`` choosing
the demonstration.  Mistakes raise :class:`~pickassist.errors.UserError` naming the
file and the field.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pickassist.errors import UserError
from pickassist.executor_core.tasks import TASKS
from pickassist.geometry import OBSTACLE_GRID
from pickassist.paths import read_text

__all__ = ["HandTrajectory", "Scenario", "SYNTH_TASK", "load_scenario"]

#: The demonstration generators' names for the tasks of DESIGN section 5.
SYNTH_TASK = {
    "OHTH_screwdriver": "handover_screwdriver",
    "OHTH_screw": "handover_screw",
    "OHTR_screwdriver": "fetch_screwdriver",
    "OCWC": "OCWC",
}


@dataclass(frozen=True)
class HandTrajectory:
    """The person's hand motion: times (s, from 0) and positions (N, 3) in the world."""

    t: np.ndarray
    positions: np.ndarray
    name: str

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    def at(self, t_s: float) -> np.ndarray:
        """Position at ``t_s`` seconds after the motion starts (held before and after)."""
        tt = self.t - self.t[0]
        return np.array([np.interp(t_s, tt, self.positions[:, k]) for k in range(3)])


@dataclass(frozen=True)
class Scenario:
    name: str
    task: str
    obstacle: tuple[float, float]
    hand: HandTrajectory
    start_delay_s: float
    seed: int
    path: str | None = None
    robot_prepare: str | None = None


def _err(where: str, msg: str) -> UserError:
    return UserError(f"{where}: {msg}")


def _demo(task: str, obstacle: tuple[float, float], spec: dict, where: str, base: Path | None) -> HandTrajectory:
    src = spec.get("source", "synth")
    if src == "synth":
        seed = spec.get("seed", 0)
        index = spec.get("index", 0)
        if not isinstance(seed, int) or seed < 0:
            raise _err(where, f"demo.seed must be a non-negative integer, got {seed!r}")
        if not isinstance(index, int) or not 0 <= index < 50:
            raise _err(where, f"demo.index must be an integer in 0..49, got {index!r}")
        from pickassist.demos.synth import synth_assembly, synth_ocwc

        if task == "OCWC":
            grid = [tuple(round(v, 6) for v in g) for g in OBSTACLE_GRID]
            key = tuple(round(v, 6) for v in obstacle)
            if key in grid:  # the standard Table 1 set: env e's demos e*n .. e*n + n - 1
                ds = synth_ocwc(seed=seed, n_per_env=index + 1)
                index = grid.index(key) * (index + 1) + index
            else:
                ds = synth_ocwc(seed=seed, n_per_env=index + 1, grid=[obstacle])
        else:
            ds = synth_assembly(SYNTH_TASK[task], seed=seed, n_demos=index + 1)
        d = ds.demos[index]
    elif not isinstance(src, str) or not src:
        raise _err(where, f'demo.source must be "synth" or the path of a demonstration folder, got {src!r}')
    else:
        from pickassist.demos import load_demo_set

        folder = Path(src)
        if not folder.is_absolute() and base is not None:
            folder = base / folder
        try:
            ds = load_demo_set(folder)
        except UserError as exc:  # it names the folder or its file, not the scenario
            raise _err(where, f"demo.source: {exc}") from None
        name = spec.get("name")
        by_name = {d.name: d for d in ds.demos}
        if not isinstance(name, str) or name not in by_name:
            raise _err(where, f"demo.name {name!r} is not in {folder} (has {', '.join(list(by_name)[:5])}...)")
        d = by_name[name]
    cols = list(ds.human_columns)
    try:
        idx = [cols.index(c) for c in ("hand_x", "hand_y", "hand_z")]
    except ValueError:
        raise _err(where, f"demonstration set has no hand_x/hand_y/hand_z columns ({cols})") from None
    return HandTrajectory(np.asarray(d.t, float), np.asarray(d.human, float)[:, idx], d.name)


def scenario_from_dict(obj: dict, where: str = "scenario", base: Path | None = None) -> Scenario:
    """Build a :class:`Scenario` from its JSON object (see the module docstring)."""
    if not isinstance(obj, dict):
        raise _err(where, "a scenario must be a JSON object")
    known = {"name", "task", "obstacle", "demo", "start_delay_s", "seed", "description", "robot"}
    extra = set(obj) - known
    if extra:
        raise _err(where, f"unknown field(s) {sorted(extra)}; known: {sorted(known)}")
    task = obj.get("task")
    if not isinstance(task, str) or task not in TASKS:
        raise _err(where, f"task {task!r} is not one of {', '.join(TASKS)}")
    ob = obj.get("obstacle", {"env": 5})
    if not isinstance(ob, dict):
        raise _err(where, "obstacle must be an object {width, height} or {env}")
    if "env" in ob:
        env = ob["env"]
        if not isinstance(env, int) or not 1 <= env <= len(OBSTACLE_GRID):
            raise _err(where, f"obstacle.env must be 1..{len(OBSTACLE_GRID)} (Table 1), got {env!r}")
        obstacle = OBSTACLE_GRID[env - 1]
    else:
        try:
            obstacle = (float(ob["width"]), float(ob["height"]))
        except (KeyError, TypeError, ValueError):
            raise _err(where, "obstacle needs numeric width and height (m)") from None
        if not (0.01 <= obstacle[0] <= 0.5 and 0.01 <= obstacle[1] <= 0.5):
            raise _err(where, f"obstacle width/height {obstacle} outside 0.01..0.5 m")
    delay = obj.get("start_delay_s", 2.0)
    if not isinstance(delay, (int, float)) or not 0 <= delay <= 600:
        raise _err(where, f"start_delay_s must be a number in 0..600, got {delay!r}")
    seed = obj.get("seed", 0)
    if not isinstance(seed, int) or seed < 0:
        raise _err(where, f"seed must be a non-negative integer, got {seed!r}")
    demo = obj.get("demo", {"source": "synth"})
    if not isinstance(demo, dict):
        raise _err(where, "demo must be an object")
    hand = _demo(task, obstacle, demo, where, base)
    name = obj.get("name", task)
    return Scenario(str(name), task, (float(obstacle[0]), float(obstacle[1])), hand, float(delay), seed,
                    None if base is None else where, robot_prepare(obj, where))


def robot_prepare(obj: dict, where: str = "scenario") -> str | None:
    """The scenario's ``robot.prepare`` object (None if absent); UserError if malformed."""
    from pickassist.executor_core.tasks import OBJECTS

    robot = obj.get("robot", {})
    if not isinstance(robot, dict) or set(robot) - {"prepare"}:
        raise _err(where, f"robot must be an object with only 'prepare', got {robot!r}")
    prep = robot.get("prepare")
    if prep is not None and prep not in OBJECTS:
        raise _err(where, f"robot.prepare {prep!r} is not one of {', '.join(OBJECTS)}")
    return prep


def load_scenario(path) -> Scenario:
    """Read a scenario JSON file; UserError naming the file (and line) on any mistake."""
    p = Path(path)
    try:
        text = read_text(p, f"{p}: not a scenario")
    except FileNotFoundError:
        raise UserError(f"{p}: no such scenario file") from None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UserError(f"{p}: line {exc.lineno}, column {exc.colno}: not valid JSON ({exc.msg})") from None
    return scenario_from_dict(obj, str(p), p.parent)
