"""``python -m services.executor``: the robot controller, wiring ExecutorCore to the bus.

Subscribes ``task/intent``, ``plan/robot``, ``grasp/pose``, ``env/obstacle`` and
``hands/<side>`` (default ``hands/right``: the person's tracked hand, one side only); every control period (default 10 ms, 100 Hz) steps
:class:`~pickassist.executor_core.core.ExecutorCore` at the wall clock and publishes
``robot/state``; status events go to ``task/status``, rejected plans, watchdog stops and
protective stops to ``diag/executor``.

Joint accelerations are limited to 5 rad/s^2 by default (``--acceleration-scale``, see
:data:`pickassist.executor_core.config.DEFAULT_ACCELERATION_SCALE`); joint speeds to the URDF's 3.14 rad/s.

The protective stop never clears itself: an operator resets it by sending SIGUSR1 to the
process (``kill -USR1 <pid>``), which is accepted only with the arm at rest.
"""

from __future__ import annotations

import argparse
import signal
import threading
import time
from dataclasses import replace

from pickassist.bus import keys
from pickassist.bus.runtime import Service, stale_reason
from pickassist.bus.service_main import add_bus_arguments, start
from pickassist.errors import UserError
from pickassist.executor_core.config import DEFAULT_ACCELERATION_SCALE, ExecutorConfig, cell_config
from pickassist.executor_core.core import ExecutorCore
from pickassist.executor_core.tasks import OBJECTS
from pickassist.signal_flag import SignalFlag

__all__ = ["DEFAULT_ACCELERATION_SCALE", "ExecutorService", "main"]



class ExecutorService:
    """The executor's core on a :class:`~pickassist.bus.runtime.Service`.

    Parameters
    ----------
    config, namespace, connect
        Passed to :class:`~pickassist.bus.runtime.Service`.
    rate_hz : float
        Control and ``robot/state`` rate (>= 50 Hz per issue 4).
    clock : callable, optional
        Returns the current time in ns (default ``time.time_ns``).
    side : {"right", "left"}
        The person's hand the core follows (``hands/<side>``): one side only, or the
        samples of two hands, interleaved, would make one hand that jumps between them.
    """

    def __init__(self, config=None, namespace: str | None = None, connect=None, rate_hz: float = 100.0,
                 core_config: ExecutorConfig | None = None, clock=time.time_ns, side: str = keys.TRACKED_SIDE):
        if not 50.0 <= rate_hz <= 1000.0:
            raise UserError(f"--rate-hz {rate_hz} outside 50..1000")
        self.clock = clock
        # the blend check predicts the arm at the control loop's own period
        core_config = replace(core_config or ExecutorConfig(), control_step_ns=int(round(1e9 / rate_hz)))
        self.core = ExecutorCore(config=core_config)
        self.service = Service("executor", config, namespace, connect=connect)
        svc = self.service
        self.pub_state = svc.publisher("robot_state")
        self.pub_status = svc.publisher("task_status", block=True)
        self._inputs: dict[str, dict] = {}
        svc.subscribe("task_intent", self._cb(self.core.on_intent, "task_intent"))
        svc.subscribe("robot_plan", self._cb(self.core.on_plan, "robot_plan"))
        svc.subscribe("grasp_set", self._cb(self.core.on_grasp, "grasp_set"))
        svc.subscribe("obstacle", self._cb(self.core.on_obstacle, "obstacle"))
        self._hand = self._cb(self.core.on_hand, "hand_observation")
        svc.subscribe("hand_observation", self._on_hand, side=side)
        svc.every(1.0 / rate_hz, self.tick)
        self._reset_requested = SignalFlag()  # raised by SIGUSR1: its handler must take no lock
        self.ticks = 0

    def _cb(self, fn, name):
        def callback(msg: dict, key: str) -> None:
            self._inputs[name] = {"key": key,
                                  "seq": int(msg["seq"])}
            fn(msg, self.clock())
        return callback

    def _on_hand(self, msg: dict, key: str) -> None:
        """hands/<side>: the core keeps the newest hand and drops a detected sample older
        than it (:meth:`ExecutorCore.on_hand`), which is reported (``stale_input``, counted
        ``discarded``) and not named in robot/state's ``inputs``."""
        latest, named = self.core.hand_stamp, self._inputs.get("hand_observation")
        self._hand(msg, key)
        if msg.get("detected", False) and latest is not None and self.core.hand_stamp != int(msg["stamp_ns"]):
            if named is not None:
                self._inputs["hand_observation"] = named
            self.service.discard(key, "stale_input", stale_reason(msg, latest))

    def request_reset(self) -> None:
        """Operator reset of a latched protective stop (done on the next tick); from the
        SIGUSR1 handler."""
        self._reset_requested.raise_from_signal()

    def tick(self) -> None:
        now = self.clock()
        core = self.core
        if self._reset_requested.is_set():
            self._reset_requested.clear()
            if not core.reset(now):
                self.service.report("warning", "reset_refused",
                                    "reset refused: no protective stop latched, or the arm still moving",
                                    stamp_ns=now)
        core.step(now)
        msg = core.state_message(now)
        if self._inputs:
            msg["inputs"] = [dict(v) for v in self._inputs.values()][:64]
        self.pub_state.publish(msg)
        for kind, m in core.drain():
            if kind == "task_status":
                self.pub_status.publish(m)
            else:
                self.service.report(m["level"], m["code"], m["message"], stamp_ns=m["stamp_ns"])
        self.ticks += 1

    def run(self) -> int:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGUSR1, lambda s, f: self.request_reset())
        return self.service.run()


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m services.executor", description=__doc__.splitlines()[0])
    add_bus_arguments(ap)
    ap.add_argument("--rate-hz", type=float, default=100.0, help="control and robot/state rate (default 100)")
    ap.add_argument("--acceleration-scale", type=float, default=DEFAULT_ACCELERATION_SCALE,
                    help="multiply the URDF's joint acceleration limits (2.5 rad/s^2) for the plan checks "
                         f"and the follower (default {DEFAULT_ACCELERATION_SCALE:g}: 5 rad/s^2, see the "
                         "module docstring)")
    ap.add_argument("--prepare", default=None, choices=OBJECTS,
                    help="pick up and hold this object before any task (covering: the cloth's edge, "
                         "so that robot and person hold it together when the person starts)")
    ap.add_argument("--no-hedge", action="store_true",
                    help="move only for a decided task: by default an intent sure of a hand-over but "
                         "not yet of which tool starts the arm toward the tools (ExecutorConfig.hedge_mass)")
    return ap


def core_config(args: argparse.Namespace) -> ExecutorConfig:
    """The core's configuration from the command line."""
    cfg = cell_config(args.acceleration_scale, args.prepare)
    return replace(cfg, hedge_mass=None) if args.no_hedge else cfg


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)

    def build():
        return ExecutorService(args.config, args.namespace, args.connect, rate_hz=args.rate_hz,
                               core_config=core_config(args))

    return start("executor", build, {"rate_hz": args.rate_hz, "prepare": args.prepare,
                                     "acceleration_scale": args.acceleration_scale,
                                     "hedge": not args.no_hedge})
