"""The cell's processes, defined once: the launcher, ``pickassist run`` and compose use this.

Every service runs as ``python -m services.<name> [its arguments] --connect ENDPOINT
[--namespace NS]``.  :func:`service_command` builds that command line; the launcher runs
it as a child process, ``compose.yaml`` runs the same command in a container (a test
checks that they agree).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

__all__ = ["CELL_SERVICES", "CELL_NICENESS", "CELL_REALTIME", "ROUTER", "CellOptions", "service_command",
           "service_niceness", "service_realtime", "REPO"]

REPO = Path(__file__).resolve().parent.parent

CELL_SERVICES: tuple[str, ...] = ("world", "tracker", "obstacle", "grasp", "predictor", "executor",
                                  "recorder")
"""Start order: sensors before their consumers, the recorder last (it records everyone)."""

CELL_NICENESS: dict[str, int] = {"world": 5, "obstacle": 10, "grasp": 5, "recorder": 5}
"""Niceness (``nice(2)`` increment, 0..19) each service runs at under the local launcher;
services not named run at the launcher's own priority (0).

Why: on one small machine every service shares the cores, and the hand sample → plan/robot
path (``tracker`` → ``predictor`` → ``executor``) is the latency-critical one (issue target:
p99 ≤ 5 ms through the router).  The predictor is idle between samples and needs ~2-3 ms
per sample; what delays it is waiting for a core held by a CPU-bound neighbour.  Linux's
CFS scheduler gives a woken nice-0 task precedence over nice-5/10 ones and weights their
shares 1024 : 335 : 110, so the latency path runs first while the others still get every
idle cycle (a nice process is not slowed when the machine is not full).

* ``world`` (5): stands in for physical reality and the camera drivers, which on a real
  cell run on their own hardware; it is not part of the cell's computing budget.  Only
  5: its frame rate is the cameras' rate, so it still gets a fair share.
* ``obstacle`` (10): slow perception (an RGB-D point-cloud fit every 0.2 s of frames,
  ~30 % of a core); its result is a latest-value stream used seconds later, so a few ms
  more per frame costs nothing.
* ``grasp`` (5): detects only when the scene changed (~10 % of a core over a run, was
  ~40 %), but the pick-up waits for its first result: at 10 it came up 20 s after the
  world under load (a cell run at load 6-14), hence only 5.
* ``recorder`` (5): writes everything to the MCAP file; its subscriptions buffer, but it
  must keep up with the camera frames on average or blocking publishers would wait for
  it, hence only 5.
* ``tracker``, ``predictor``, ``executor`` (0): the hand path and the robot controller.

Lowering a priority needs no privileges.  ``compose.yaml`` runs each service in its own
container, where the equivalent is the container's CPU shares, not this table.

Measured (``benchmarks/bench_cell_latency.py``, hand sample → plan/robot at the router,
all four tasks, 2 seeds, runs alternating, 2 cores at load 12-18 from other work):
every service at one priority p50 21 / p90 46 / p99 74 ms (n 116); with this table
p50 9 / p90 24 / p99 87 ms (n 120).  The table halves the typical delay; the tail is
set by the load from outside the cell, which only a raised priority of the router (the
launcher) and the predictor shortens (both at -10, needs CAP_SYS_NICE: p50 4 / p99 26 ms,
n 42), hence no negative value here: the hand path's raised priority is real-time
scheduling instead (:data:`CELL_REALTIME`)."""


ROUTER = "router"
"""The name :data:`CELL_REALTIME` gives the launcher's embedded router (its Zenoh threads)."""

CELL_REALTIME: dict[str, int] = {ROUTER: 20, "predictor": 20}
"""``SCHED_FIFO`` priority (1..99) of the hand path's threads under the local launcher and
in ``compose.yaml`` (:mod:`pickassist.realtime`; needs CAP_SYS_NICE or an rtprio limit,
else they run at their niceness):

* ``router`` (20): the launcher's Zenoh threads; every sample goes through them.
* ``predictor`` (20): a hand sample to its plan (issue target p99 <= 5 ms); ~2 ms of
  work per sample, ~8 % of a core.

Both are light, so real-time priority costs the others almost nothing.  Not the
executor and the tracker: measured with them too (tracker 10, executor 20;
``benchmarks/bench_cell_latency.py``, 2 runs per task, load 6-7), the executor's plan
checks (tens of ms each, several per hand sample in a covering) took a core at
real-time priority, the world's cameras starved (hand samples 150-260 ms after capture
instead of ~80, every 0.16 s instead of 0.09), the cell saw 84 plans instead of 140,
and p99 went from 45 to 84 ms."""


def service_realtime(name: str) -> int | None:
    """``SCHED_FIFO`` priority of service ``name`` (:data:`CELL_REALTIME`), None if it has none."""
    if name not in CELL_SERVICES:
        raise KeyError(f"unknown service {name!r}; the cell's services are {', '.join(CELL_SERVICES)}")
    return CELL_REALTIME.get(name)


@dataclass(frozen=True)
class CellOptions:
    """What a cell run needs beyond the bus: the scenario, the model, where runs go."""

    scenario: str = "scenarios/ocwc_env5.json"
    model: str = "out/model.msgpack"
    runs_dir: str = "runs"
    record_file: str | None = None
    seed: int = 0


def service_args(name: str, opts: CellOptions) -> list[str]:
    """The service-specific arguments of ``name`` (everything but the bus options)."""
    if name == "world":
        return ["--scenario", opts.scenario]
    if name == "predictor":
        return ["--model", opts.model]
    if name == "executor":
        prep = _scenario_prepare(opts.scenario)
        return ["--prepare", prep] if prep else []
    if name == "recorder":
        # --next-free: a recorder the launcher restarts goes on in run-2.mcap (and on), so the
        # part it wrote before it died is kept (recording_parts reads them in turn)
        out = ["--out", opts.record_file, "--next-free"] if opts.record_file else ["--dir", opts.runs_dir]
        return out + ["--seed", f"cell={opts.seed}", "--meta", f"scenario={opts.scenario}",
                      "--meta", f"model={opts.model}"]
    if name in CELL_SERVICES:
        return []
    raise KeyError(f"unknown service {name!r}; the cell's services are {', '.join(CELL_SERVICES)}")


def _scenario_prepare(scenario: str) -> str | None:
    """The scenario's ``robot.prepare`` (what the robot holds before the person starts), or
    None; an unreadable scenario gives None here (the world service reports it)."""
    import json

    from pickassist.errors import UserError
    from pickassist.world_core.scenario import robot_prepare

    p = Path(scenario)
    if not p.is_absolute() and not p.exists():
        p = REPO / p
    try:
        return robot_prepare(json.loads(p.read_text()), str(p))
    except (OSError, ValueError, UserError, AttributeError):
        return None


def service_niceness(name: str) -> int:
    """Niceness of service ``name`` under the local launcher (:data:`CELL_NICENESS`, else 0)."""
    if name not in CELL_SERVICES:
        raise KeyError(f"unknown service {name!r}; the cell's services are {', '.join(CELL_SERVICES)}")
    return CELL_NICENESS.get(name, 0)


def service_command(name: str, opts: CellOptions, connect: str | None = None,
                    namespace: str | None = None, python: str | None = None) -> list[str]:
    """The full command line that runs service ``name``."""
    cmd = [python or sys.executable, "-m", f"services.{name}", *service_args(name, opts)]
    if connect:
        cmd += ["--connect", connect]
    if namespace:
        cmd += ["--namespace", namespace]
    return cmd
