"""``pickassist up``: a Zenoh router in this process, every service a child process.

DESIGN §7: the router runs inside the launcher (no zenohd needed on a laptop); each
service is ``python -m services.<name>`` as a child, its output prefixed with its name;
a service that dies is restarted with exponential backoff; Ctrl-C (SIGINT) or SIGTERM
stops every child by its PID (SIGTERM, then SIGKILL after a grace period, once the child
has printed its threads' tracebacks) and closes the router.  Liveliness tokens
(``pickassist/alive/<service>``) tell which services are up.

Each child runs at its service's niceness (:data:`pickassist.cell.CELL_NICENESS`: the
world, the slow perception services and the recorder below the hand → plan path; the
reasons are there) from the moment its session is open: the launcher passes it in
:data:`~pickassist.realtime.NICENESS_ENV` and the service lowers every thread it has
(Zenoh's, OpenBLAS's) before it declares itself alive; threads started later inherit
it, and a restarted child does the same again.  Its start-up (imports, model load) runs
at the launcher's priority: exec'd under ``nice -n 10`` from its first instruction, the
obstacle service's start-up was starved by the others' and a cell run had every service
alive only after 15.4 s.

The hand path runs under ``SCHED_FIFO`` (:data:`pickassist.cell.CELL_REALTIME`,
:mod:`pickassist.realtime`): the launcher raises its own Zenoh threads (the router) as
soon as they appear, and tells each service on the path its priority through
:data:`~pickassist.realtime.PRIORITY_ENV`, which the service applies once its session is
open.  Where the kernel refuses, the launcher says so once and every process runs at
its niceness.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Mapping, Sequence, TextIO

import zenoh

from pickassist import realtime as rt
from pickassist.bus import access
from pickassist.bus.session import free_port, open_router, router_refused
from pickassist.cell import (CELL_NICENESS, CELL_REALTIME, CELL_SERVICES, REPO, ROUTER, CellOptions,
                             service_command)
from pickassist.errors import UserError
from pickassist.signal_flag import SignalFlag

__all__ = ["Launcher", "Child"]

TRACEBACK_WAIT_S = 0.5
"""How long a child still running at the end of its grace gets to print its threads'
tracebacks (:data:`~pickassist.bus.runtime.TRACEBACK_SIGNAL`) before its SIGKILL."""


@contextmanager
def _signal_handlers(signals, handler) -> Iterator[None]:
    """Within (main thread only; off it, where there are no signals, nothing): ``handler``
    for each of ``signals``; the handlers before are back afterwards."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, handler) for sig in signals}
    try:
        yield
    finally:
        for sig, before in previous.items():
            signal.signal(sig, before)


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def sigterm_as_interrupt():
    """Within: SIGTERM raises KeyboardInterrupt in the main thread, as Ctrl-C does, so a
    command that runs a cell stops its services on the way out (SIGTERM's default would
    end this process alone and leave them running until they notice).  The handler before
    is back afterwards; off the main thread (no signals there) it does nothing."""
    return _signal_handlers((signal.SIGTERM,), _interrupt)


def _signals_noted(flag: SignalFlag):
    """Within (main thread only): SIGINT and SIGTERM raise ``flag`` instead of
    KeyboardInterrupt, so a second Ctrl-C (or a CI job's second SIGTERM) during
    :meth:`Launcher.stop` cannot cut it short: it aborted the stop in a child's grace, that
    child was never killed, the later ones were not waited for and the router stayed open.
    The handlers before are back afterwards."""
    return _signal_handlers((signal.SIGINT, signal.SIGTERM), lambda signum, frame: flag.raise_from_signal())


@dataclass
class Child:
    """One supervised service process."""

    name: str
    cmd: list[str]
    proc: subprocess.Popen | None = None
    started_mono: float = 0.0
    restarts: int = 0
    backoff_s: float = 0.5
    next_start_mono: float = 0.0
    exit_codes: list[int] = field(default_factory=list)
    exits_while_running: int = 0
    """Exits noticed before the cell was stopped (each restarted, or due to be)."""
    niceness: int = 0
    """Niceness increment the service runs at once its session is open (0: the launcher's
    own priority throughout)."""
    realtime: int | None = None
    """``SCHED_FIFO`` priority the service raises itself to (None: none)."""


def _check_niceness(table: Mapping[str, int]) -> dict[str, int]:
    """Validate a service → niceness table (known services, integers -20..19).

    A negative value (a higher priority) needs CAP_SYS_NICE or an RLIMIT_NICE allowance
    (``/etc/security/limits.conf``, as robot controller PCs grant it); without it the
    service says so and runs at the launcher's priority.
    """
    out = {}
    for name, value in table.items():
        if name not in CELL_SERVICES:
            raise UserError(f"niceness: unknown service {name!r}; the cell's services are "
                            f"{', '.join(CELL_SERVICES)}")
        if isinstance(value, bool) or not isinstance(value, int) or not -20 <= value <= 19:
            raise UserError(f"niceness of {name}: {value!r} is not an integer in -20..19")
        out[name] = value
    return out


def _check_realtime(table: Mapping[str, int]) -> dict[str, int]:
    """Validate a service (or ``router``) → SCHED_FIFO priority table (integers 1..99)."""
    out = {}
    for name, value in table.items():
        if name not in CELL_SERVICES and name != ROUTER:
            raise UserError(f"realtime: unknown service {name!r}; the cell's services are "
                            f"{', '.join(CELL_SERVICES)} (and {ROUTER})")
        try:
            out[name] = rt.check_priority(value, f"realtime priority of {name}")
        except ValueError as exc:
            raise UserError(str(exc)) from None
    return out


class Launcher:
    """Runs the router and supervises the services.

    Parameters
    ----------
    services :
        Names from :data:`pickassist.cell.CELL_SERVICES`, in start order.
    port :
        Router port on 127.0.0.1 (0 picks a free one).
    restart :
        Restart a service that exits (backoff 0.5 s doubling to ``max_backoff_s``; a
        service that ran for ``stable_s`` starts again from 0.5 s).
    niceness :
        Service name → niceness increment (-20..19) for its process; default
        :data:`pickassist.cell.CELL_NICENESS`; ``{}`` runs every service at the
        launcher's priority (the benchmark's "before").
    realtime :
        Service name (or ``router``, the launcher's Zenoh threads) → ``SCHED_FIFO``
        priority (1..99); default :data:`pickassist.cell.CELL_REALTIME`; ``{}`` runs
        everything under the fair scheduler.
    access_dir :
        Access control (:mod:`pickassist.bus.access`): the router admits only the roles'
        users of this credentials directory (made there if it has none), and each service
        connects as its own role.  None: no access control.
    """

    def __init__(self, services: Sequence[str], opts: CellOptions = CellOptions(), port: int = 7447,
                 namespace: str | None = None, restart: bool = True, out: TextIO = sys.stdout,
                 max_backoff_s: float = 10.0, stable_s: float = 30.0, grace_s: float = 5.0,
                 niceness: Mapping[str, int] | None = None, realtime: Mapping[str, int] | None = None,
                 access_dir: str | os.PathLike | None = None):
        nice = _check_niceness(CELL_NICENESS if niceness is None else niceness)
        self.realtime = _check_realtime(CELL_REALTIME if realtime is None else realtime)
        self.realtime_permitted = True  # until the kernel refuses
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.namespace = namespace
        self.access_dir = None if access_dir is None else Path(access_dir).resolve()  # (children run in REPO)
        self.children = [Child(n, service_command(n, opts, connect=self.endpoint, namespace=namespace),
                               niceness=nice.get(n, 0), realtime=self.realtime.get(n))
                         for n in services]
        self.restart = restart
        self.out = out
        self.max_backoff_s, self.stable_s, self.grace_s = max_backoff_s, stable_s, grace_s
        self.router = None
        self._stopping = threading.Event()
        self._out_lock = threading.Lock()
        self._threads: list[threading.Thread] = []

    # --- output -------------------------------------------------------------------------

    def say(self, name: str, line: str) -> None:
        with self._out_lock:
            print(f"[{name}] {line}", file=self.out, flush=True)

    def _pump(self, child: Child, stream) -> None:
        # Drains the child's pipe to its end whatever happens to a line: a pump that died
        # left the pipe unread, and the child blocked in its next write once it was full
        # (~64 KiB; an executor blocked in a log line publishes no robot/state).
        try:
            for line in iter(stream.readline, ""):
                try:
                    self.say(child.name, line.rstrip("\n"))
                except (ValueError, OSError):  # our output closed (a scenario's cell.log after its run)
                    pass
        finally:
            stream.close()

    # --- lifecycle ------------------------------------------------------------------------

    def start(self) -> "Launcher":
        """Open the router and start every service.  Interrupted on the way (Ctrl-C, or
        SIGTERM raised as KeyboardInterrupt by the caller), it stops what it started before
        it lets the exception go: the services started so far ran on until they noticed
        their launcher had gone (a scenario run stopped while its cell came up, cell
        services still alive 10 s after it exited)."""
        try:
            self.router = open_router(self.port, access_dir=self.access_dir, namespace=self.namespace)
        except zenoh.ZError as exc:  # a taken port (a bad configuration is a UserError already)
            raise UserError(router_refused(self.port, exc)) from None
        try:
            self._start_services()
        except BaseException:
            self.stop()
            raise
        return self

    def _start_services(self) -> None:
        self.say("launcher", f"router listening on {self.endpoint}")
        if self.access_dir is not None:
            tools = Path(self.access_dir, "observer.credentials")
            self.say("launcher", f"access control on: each service is held to its role (pickassist.bus.access); "
                                 f"tools connect with {access.CREDENTIALS_ENV}={tools}")
        if self.realtime and not rt.fifo_permitted(max(self.realtime.values())):
            self.realtime_permitted = False
            self.say("launcher", "real-time scheduling (SCHED_FIFO) is not permitted here (needs CAP_SYS_NICE "
                                 "or an RLIMIT_RTPRIO allowance): the cell runs under the fair scheduler, "
                                 "at its niceness")
        self._raise_router()
        for child in self.children:
            self._spawn(child)

    def _spawn(self, child: Child) -> None:
        from pickassist.bus.runtime import LAUNCHER_PID_ENV

        env = dict(os.environ, PYTHONUNBUFFERED="1", **{LAUNCHER_PID_ENV: str(os.getpid())})
        env.pop(rt.PRIORITY_ENV, None)  # the table says who runs at real-time priority, not our own env
        if child.realtime is not None and self.realtime_permitted:
            env[rt.PRIORITY_ENV] = str(child.realtime)
        env.pop(rt.NICENESS_ENV, None)
        env.pop(access.CREDENTIALS_ENV, None)
        if self.access_dir is not None:  # each service authenticates as its own role
            env[access.CREDENTIALS_ENV] = str(Path(self.access_dir, f"{child.name}.credentials"))
        if child.niceness:
            env[rt.NICENESS_ENV] = str(child.niceness)  # applied once its session is open
        child.proc = subprocess.Popen(child.cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                      stdin=subprocess.DEVNULL, text=True, errors="backslashreplace",
                                      bufsize=1, cwd=REPO, env=env)
        # (a byte that is not UTF-8, from a C library's output, killed the pump with
        # UnicodeDecodeError: shown as \xe8 instead)
        child.started_mono = time.monotonic()
        niced = f", nice {child.niceness}" if child.niceness else ""
        if rt.PRIORITY_ENV in env:
            niced += f", SCHED_FIFO {child.realtime}"
        self.say("launcher", f"started {child.name} (pid {child.proc.pid}{niced})")
        t = threading.Thread(target=self._pump, args=(child, child.proc.stdout), daemon=True,
                             name=f"out-{child.name}")
        t.start()
        self._threads.append(t)

    def _raise_router(self) -> None:
        """The router's Zenoh threads to their SCHED_FIFO priority (new ones appear as
        links come up, so every poll looks again); a refusal (a limit lowered while we
        run) is said once and turns real-time scheduling off for this cell."""
        prio = self.realtime.get(ROUTER)
        if prio is None or not self.realtime_permitted:
            return
        try:
            rt.raise_threads(prio, name_prefixes=rt.ZENOH_THREAD_PREFIXES)
        except rt.RealtimeNotPermitted as exc:
            self.realtime_permitted = False
            self.say("launcher", f"{exc.strerror}: the cell runs under the fair scheduler, at its niceness")

    def poll(self) -> None:
        """Notice exits and restart with backoff; call periodically."""
        self._raise_router()
        now = time.monotonic()
        for child in self.children:
            if child.proc is None:
                if self.restart and not self._stopping.is_set() and now >= child.next_start_mono:
                    child.restarts += 1
                    self._spawn(child)
                continue
            rc = child.proc.poll()
            if rc is None:
                continue
            child.exit_codes.append(rc)
            child.proc = None
            if self._stopping.is_set():
                continue
            child.exits_while_running += 1
            if now - child.started_mono >= self.stable_s:
                child.backoff_s = 0.5
            if self.restart:
                child.next_start_mono = now + child.backoff_s
                self.say("launcher", f"{child.name} exited with {rc}; restarting in {child.backoff_s:.1f} s")
                child.backoff_s = min(child.backoff_s * 2, self.max_backoff_s)
            else:
                self.say("launcher", f"{child.name} exited with {rc}")

    def alive(self, timeout_s: float = 1.0) -> set[str]:
        """Services whose liveliness token the router sees."""
        from pickassist.bus.keys import parse_token

        names = set()
        prefix = self.namespace or ""
        for reply in self.router.liveliness().get("**", timeout=timeout_s):
            if not reply.ok:
                continue
            parsed = parse_token(str(reply.ok.key_expr))
            if parsed and parsed[0] == "alive" and parsed[1] == prefix:
                names.add(parsed[2])
        return names

    def wait_alive(self, timeout_s: float = 15.0, names: Sequence[str] | None = None) -> tuple[bool, float, set]:
        """Wait until every service is alive; returns (all alive, seconds, alive set)."""
        want = set(names or (c.name for c in self.children))
        t0 = time.monotonic()
        seen: set[str] = set()
        while time.monotonic() - t0 < timeout_s:
            self.poll()
            seen = self.alive(timeout_s=0.5)
            if want <= seen:
                return True, time.monotonic() - t0, seen
            time.sleep(0.2)
        return False, time.monotonic() - t0, seen

    def stop(self) -> None:
        """SIGTERM every child (reverse start order) by PID, SIGKILL after the grace period.
        SIGINT and SIGTERM while it runs are noted, not raised (:func:`_signals_noted`):
        stopping is what they ask for, and it goes on to the end."""
        again = SignalFlag()
        with _signals_noted(again):
            self._stop_children()
        if again.is_set():
            self.say("launcher", "stopped (the signal that came while stopping asked for nothing more)")

    def _stop_children(self) -> None:
        self._stopping.set()
        running = [c for c in reversed(self.children) if c.proc is not None and c.proc.poll() is None]
        for child in running:
            try:
                child.proc.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + self.grace_s
        for child in running:
            try:
                child.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.say("launcher", f"{child.name} did not stop in {self.grace_s:.0f} s: killing it "
                                     "after its threads' tracebacks")
                self._dump_tracebacks(child)
                child.proc.kill()
                child.proc.wait()
        for child in self.children:
            if child.proc is not None:
                child.exit_codes.append(child.proc.returncode)
                child.proc = None
        for t in self._threads:
            t.join(timeout=2.0)
        if self.router is not None:
            self.router.close()
            self.router = None
        self.say("launcher", "stopped")

    @staticmethod
    def _dump_tracebacks(child: Child, wait_s: float = TRACEBACK_WAIT_S) -> None:
        """Ask a stuck child for its threads' tracebacks (it prints them and goes on; they
        reach our output through its pipe) and give it ``wait_s`` to write them."""
        from pickassist.bus.runtime import TRACEBACK_SIGNAL

        try:
            child.proc.send_signal(TRACEBACK_SIGNAL)
            child.proc.wait(timeout=wait_s)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            pass

    def run(self, until: Callable[[], bool] | None = None, period_s: float = 0.2) -> int:
        """Supervise until SIGINT/SIGTERM (or ``until()`` is true), then stop everything.

        Returns 0, or 1 if a service died while the cell ran (restarted or not): ``up`` over
        a service that only crash-looped exited 0, as if all had gone well.
        """
        stop = SignalFlag()  # a handler that set an Event inside stop.wait() would hang
        previous = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous[sig] = signal.signal(sig, lambda s, f: stop.raise_from_signal())
        try:
            while not stop.is_set() and not (until and until()):
                self.poll()
                stop.wait(period_s)
        finally:
            self.stop()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        died = {c.name: c.exits_while_running for c in self.children if c.exits_while_running}
        if not died:
            return 0
        self.say("launcher", "died while the cell ran: " + ", ".join(f"{n} x{k}" for n, k in died.items())
                 + " (exit status 1)")
        return 1
