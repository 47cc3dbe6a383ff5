"""``python -m services.world``: the simulated cell on the bus, standing in for reality.

Plays the scenario's person (hand trajectory at its recorded timing), follows
``robot/state`` (joints, gripper opening, held object), renders the two RGB-D cameras and
publishes ``camera/hand/rgbd`` and ``camera/scene/rgbd`` (JPEG colour, 16-bit PNG depth in
mm, intrinsics, camera pose) and ``sim/truth`` (for evaluation only).  Frames are stamped
with the wall-clock time of the world state they show.  Each camera runs on its own clock
(:mod:`pickassist.world_core.frame_clock`): a slow scene frame does not hold up the hand
camera.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from pickassist.bus.runtime import Service
from pickassist.bus.service_main import add_bus_arguments, start
from pickassist.errors import UserError
from pickassist.world_core.frame_clock import FrameClock
from pickassist.world_core.render_pool import RenderWorkerError
from pickassist.world_core.scenario import load_scenario
from pickassist.world_core.sim import WorldSim

__all__ = ["DEFAULT_CAMERA_FPS", "WorldService", "main"]

DEFAULT_SCENARIO = Path(__file__).resolve().parents[2] / "scenarios" / "ohth_screwdriver.json"

DEFAULT_CAMERA_FPS: dict[str, float] = {"hand": 25.0, "scene": 5.0}
"""Frame rate asked of each camera.  The scene camera's consumers need no more than 5 Hz:
the obstacle service fits a box every 0.2 s of frames and the grasp service detects only
when the scene has changed.  Rendering it at the hand camera's rate took cores from the
hand camera: in alternated scenario runs (OHTR and OHTH_screwdriver, seeds 0-2) a hand
frame left the world 52-62 ms after its state, one every 49-58 ms, at scene 5 Hz, against
47-74 ms and 50-77 ms at 25 Hz."""


class WorldService:
    """:class:`~pickassist.world_core.sim.WorldSim` on a :class:`~pickassist.bus.runtime.Service`.

    Parameters
    ----------
    scenario : str or Path
        Scenario JSON file.
    fps : float, optional
        Frame rate of every camera (default: :data:`DEFAULT_CAMERA_FPS`).
    camera_fps : dict of str to float, optional
        Frame rate of single cameras (``{"scene": 10}``), over ``fps``.
    renderer : {"auto", "egl", "tiny"}
    workers : bool
        Render the two cameras in parallel worker processes (:mod:`pickassist.world_core.render_pool`),
        started here, before the bus session opens.
    clock : callable
        Current time in ns (default ``time.time_ns``).
    """

    def __init__(self, scenario=DEFAULT_SCENARIO, config=None, namespace: str | None = None, connect=None,
                 fps: float | None = None, renderer: str = "auto", clock=time.time_ns, workers: bool = True,
                 camera_fps: dict[str, float] | None = None):
        from pickassist.world_core.sim import default_cameras

        cams = default_cameras()
        rates = {name: DEFAULT_CAMERA_FPS.get(name, 25.0) if fps is None else float(fps) for name in cams}
        for name, f in (camera_fps or {}).items():
            if name not in cams:
                raise UserError(f"--camera-fps: no camera {name!r} (the cameras are {', '.join(cams)})")
            rates[name] = float(f)
        for name, f in rates.items():
            if not 1.0 <= f <= 120.0:
                raise UserError(f"frame rate {f:g} of camera {name} outside 1..120")
        self.frame_clock = FrameClock(rates)
        self.clock = clock
        self.scenario = load_scenario(scenario)
        self.renderer = renderer
        # The simulation is made on the service's own thread at the first tick: the EGL
        # renderer's OpenGL context belongs to the thread that loaded it.
        self.sim: WorldSim | None = None
        self._state: dict | None = None
        svc = self.service = Service("world", config, namespace, connect=connect)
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
        # The runtime's timers restart their period after a late call; the frame clock
        # keeps each camera's own schedule, so a slow frame is made up for by the next one.
        self._pending: dict[str, tuple[int, list]] = {}  # camera -> (stamp, inputs) being rendered
        svc.every(0.002, self._poll)
        self.frames = 0
        self._last_event = 0
        self.failed = False  # a render worker died: the service stops (exit status 1)

    def _on_state(self, msg: dict, key: str) -> None:
        self._state = msg
        if self.sim is not None:
            self.sim.on_robot_state(msg)

    def _poll(self) -> None:
        if self.failed:
            return
        try:
            self._poll_cameras()
        except RenderWorkerError as exc:
            # The world cannot go on without a camera it is configured for, and its frame
            # never comes: stop with exit status 1, and the launcher restarts the process
            # (workers and all).  (Raising on here stopped the simulation, its truth and
            # every camera, the process still up, a traceback logged every 2 ms.)
            self.failed = True
            self.service.fail("render_worker_died", f"{exc}: the world cannot go on without that camera")

    def _poll_cameras(self) -> None:
        if self.pool is not None:
            for name in list(self._pending):
                encoded = self.pool.poll(name)
                if encoded is not None:
                    stamp, inputs = self._pending.pop(name)
                    self.pubs[name].publish(self.sim.encoded_camera_message(name, *encoded, stamp, inputs))
        now = self.clock()
        due = self.frame_clock.due(now, lambda name: name not in self._pending)
        if due:
            self.tick(now, due)

    def tick(self, now: int, cameras: list[str]) -> None:
        """Step the world to ``now`` and take a frame of each of ``cameras`` there."""
        if self.sim is None:
            self.sim = WorldSim(self.scenario, now, renderer=self.renderer)
            if self._state is not None:
                self.sim.on_robot_state(self._state)
            self.service.log.info("scenario %s (%s), renderer %d", self.scenario.name, self.scenario.task,
                                  self.sim.scene.renderer)
        sim = self.sim
        sim.step(now)
        if self.pool is not None:
            snapshot, inputs = sim.scene.snapshot(), sim.rendered_inputs()
            for name in cameras:
                self.pool.submit(name, snapshot)
                self._pending[name] = (now, inputs)
        else:
            for name in cameras:
                self.pubs[name].publish(sim.camera_message(name, sim.render(name), now))
        self.pub_truth.publish(sim.truth(now))
        for t, ev, obj in sim.events[self._last_event:]:
            self.service.log.info("%s %s", ev, obj)
        self._last_event = len(sim.events)
        self.frames += len(cameras)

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


def _camera_rate(text: str) -> tuple[str, float]:
    name, sep, rate = text.partition("=")
    try:
        if not sep or not name:
            raise ValueError
        return name, float(rate)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NAME=FPS (scene=10), got {text!r}") from None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.world", description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(DEFAULT_SCENARIO), help="scenario JSON file (scenarios/*.json)")
    ap.add_argument("--fps", type=float, default=None,
                    help="frame rate of every camera (default: hand 25, scene 5)")
    ap.add_argument("--camera-fps", action="append", default=[], metavar="NAME=FPS", type=_camera_rate,
                    help="frame rate of one camera (hand, scene), repeatable; overrides --fps")
    ap.add_argument("--renderer", choices=("auto", "egl", "tiny"), default="auto")
    ap.add_argument("--no-workers", action="store_true",
                    help="render both cameras in the service process instead of two worker processes")
    add_bus_arguments(ap)
    args = ap.parse_args(argv)
    svc: WorldService | None = None

    def build():
        nonlocal svc
        svc = WorldService(args.scenario, args.config, args.namespace, args.connect, fps=args.fps,
                           renderer=args.renderer, workers=not args.no_workers,
                           camera_fps=dict(args.camera_fps))
        return svc

    return start("world", build, lambda: {"scenario": svc.scenario.name, "task": svc.scenario.task,
                                          "renderer": args.renderer})
