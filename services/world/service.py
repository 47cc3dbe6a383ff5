"""``python -m services.world``: the simulated cell on the bus, standing in for reality.

Plays the scenario's person (hand trajectory at its recorded timing), follows
``robot/state`` (joints, gripper opening, held object), renders the two RGB-D cameras and
publishes ``camera/hand/rgbd`` and ``camera/scene/rgbd`` (JPEG colour, 16-bit PNG depth in
mm, intrinsics, camera pose) and ``sim/truth`` (for evaluation only).  Frames are stamped
with the wall-clock time of the world state they show.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from pickassist.bus.runtime import Service
from pickassist.bus.service_main import add_bus_arguments, start
from pickassist.errors import UserError
from pickassist.world_core.scenario import load_scenario
from pickassist.world_core.sim import WorldSim

__all__ = ["WorldService", "main"]

DEFAULT_SCENARIO = Path(__file__).resolve().parents[2] / "scenarios" / "ohth_screwdriver.json"


class WorldService:
    """:class:`~pickassist.world_core.sim.WorldSim` on a :class:`~pickassist.bus.runtime.Service`.

    Parameters
    ----------
    scenario : str or Path
        Scenario JSON file.
    fps : float
        Camera frame rate asked for (each tick steps the world and renders both cameras).
    renderer : {"auto", "egl", "tiny"}
    workers : bool
        Render the two cameras in parallel worker processes (:mod:`pickassist.world_core.render_pool`),
        started here, before the bus session opens.
    clock : callable
        Current time in ns (default ``time.time_ns``).
    """

    def __init__(self, scenario=DEFAULT_SCENARIO, config=None, namespace: str | None = None, connect=None,
                 fps: float = 25.0, renderer: str = "auto", clock=time.time_ns, workers: bool = True):
        if not 1.0 <= fps <= 120.0:
            raise UserError(f"--fps {fps} outside 1..120")
        self.clock = clock
        self.scenario = load_scenario(scenario)
        self.renderer = renderer
        # The simulation is made on the service's own thread at the first tick: the EGL
        # renderer's OpenGL context belongs to the thread that loaded it.
        self.sim: WorldSim | None = None
        self._state: dict | None = None
        svc = self.service = Service("world", config, namespace, connect=connect)
        from pickassist.world_core.sim import default_cameras

        cams = default_cameras()
        self.pubs = {name: svc.publisher("camera_frame", name=name) for name in cams}
        self.pool = None
        if workers:
            from pickassist.world_core.render_pool import RenderPool

            self.pool = RenderPool(self.scenario.obstacle, cams, renderer=renderer)
        # Ground truth is for evaluation only: under congestion it is dropped, never waited
        # for.  A blocking publisher here lets a slow recorder hold up the simulated world
        # itself (a covering run: no frame and no truth for 9.3 s, the whole reach unseen;
        # the truth publisher was the world's only blocking one).
        self.pub_truth = svc.publisher("sim_truth", block=False)
        svc.subscribe("robot_state", self._on_state)
        # The runtime's timers restart their period after a late call; the world keeps its
        # own schedule so a slow frame is made up for by the next one (no drift).
        self.period_ns = int(round(1e9 / fps))
        self._next_ns: int | None = None
        svc.every(0.002, self._maybe_tick)
        self.frames = 0
        self._last_event = 0

    def _on_state(self, msg: dict, key: str) -> None:
        self._state = msg
        if self.sim is not None:
            self.sim.on_robot_state(msg)

    def _maybe_tick(self) -> None:
        now = self.clock()
        if self._next_ns is not None and now < self._next_ns:
            return
        nxt = (now if self._next_ns is None else self._next_ns) + self.period_ns
        self._next_ns = nxt if nxt > now else now + self.period_ns // 4
        self.tick()

    def tick(self) -> None:
        now = self.clock()
        if self.sim is None:
            self.sim = WorldSim(self.scenario, now, renderer=self.renderer)
            if self._state is not None:
                self.sim.on_robot_state(self._state)
            self.service.log.info("scenario %s (%s), renderer %d", self.scenario.name, self.scenario.task,
                                  self.sim.scene.renderer)
        sim = self.sim
        sim.step(now)
        if self.pool is not None:
            encoded = self.pool.render(sim.scene.snapshot())
            for name, pub in self.pubs.items():
                pub.publish(sim.encoded_camera_message(name, *encoded[name], now))
        else:
            for name, pub in self.pubs.items():
                pub.publish(sim.camera_message(name, sim.render(name), now))
        self.pub_truth.publish(sim.truth(now))
        for t, ev, obj in sim.events[self._last_event:]:
            self.service.log.info("%s %s", ev, obj)
        self._last_event = len(sim.events)
        self.frames += 1

    def close(self) -> None:
        """Close the simulation and the render workers (after the service has stopped)."""
        if self.pool is not None:
            self.pool.close()
            self.pool = None
        if self.sim is not None:
            self.sim.close()
            self.sim = None

    def run(self) -> int:
        try:
            return self.service.run()
        finally:
            self.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.world", description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(DEFAULT_SCENARIO), help="scenario JSON file (scenarios/*.json)")
    ap.add_argument("--fps", type=float, default=25.0, help="camera frame rate (default 25)")
    ap.add_argument("--renderer", choices=("auto", "egl", "tiny"), default="auto")
    ap.add_argument("--no-workers", action="store_true",
                    help="render both cameras in the service process instead of two worker processes")
    add_bus_arguments(ap)
    args = ap.parse_args(argv)
    svc: WorldService | None = None

    def build():
        nonlocal svc
        svc = WorldService(args.scenario, args.config, args.namespace, args.connect, fps=args.fps,
                           renderer=args.renderer, workers=not args.no_workers)
        return svc

    return start("world", build, lambda: {"scenario": svc.scenario.name, "task": svc.scenario.task,
                                          "renderer": args.renderer})
