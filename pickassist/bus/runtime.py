"""The service runtime every PickAssist service uses: a thin layer over one Zenoh session.

DESIGN.md sections 1 and 7.  A service's core is a pure class that knows nothing of
Zenoh; its module wires the core to the bus through a :class:`Service`::

    svc = Service("tracker", namespace=args.namespace)
    out = svc.publisher("hand_observation", side="right")
    svc.subscribe("camera_frame", lambda msg, key: out.publish(core.step(msg)), name="hand")
    svc.run()                       # until SIGINT / SIGTERM

What the runtime guarantees:

- Zenoh callbacks only copy the payload into a per-subscription buffer and wake the
  service thread; they never block and never call Zenoh.  Latest-value streams use a
  ring of ``depth`` (default 1): a slow consumer sees the newest message and the bus
  never waits for it.  Other streams use a bounded FIFO; overflow drops the oldest.
  Either way drops are counted.
- Decoding, validation and the user's callbacks run on the service's own thread.
- A payload that fails to decode or validate is dropped, counted, logged and reported on
  ``diag/<service>`` (once per key, then at most once per ``diag_interval_s`` with the
  running count); an exception in a user callback likewise.  The service keeps running.
  So is a message stamped more than ``max_future_s`` after its arrival by this host's
  clock (:data:`MAX_FUTURE_S`): the cores order their inputs by stamp, and one such stamp
  would make every later, correctly stamped message look stale to them.
- Liveliness: ``<ns>/pickassist/alive/<service>`` while the service runs, plus one
  ``<ns>/pickassist/pub/<service>/<key>`` token per publisher (``pickassist topics``).
- A status queryable ``<ns>/pickassist/status/<service>`` answers JSON: uptime and
  messages in, out, rejected, dropped.
- SIGINT and SIGTERM stop it cleanly (when :meth:`Service.run` runs in the main thread).
- The session opens in :meth:`Service.run` (after any fork); a client started before its
  router waits for it, and after a router restart publishers and subscribers resume by
  themselves (Zenoh re-declares them when the client reconnects).
"""

from __future__ import annotations

import collections
import faulthandler
import heapq
import itertools
import json
import logging
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

import zenoh

from pickassist.bus import access, keys
from pickassist.bus.codec import DecodeError, EncodeError, decode, encode
from pickassist.bus.schemas import SCHEMA_VERSION, compile_all
from pickassist.bus.session import credentials_hint, endpoints, load_config, open_session
from pickassist.signal_flag import SignalFlag

#: FIFO depth of streams that are not latest-value streams.
DEFAULT_FIFO_DEPTH = 1024

MAX_FUTURE_S = 2.0
"""A received message stamped further than this (s) after its arrival, by this host's
wall clock, is bad input: dropped and reported, never handed to a callback.  The cores
order their inputs by ``stamp_ns`` (DESIGN section 3), so one stamp an hour ahead froze
them: the predictor took every later hand sample for a stale one and published nothing;
the executor kept the far-future hand sample as the fresh hand (its watchdog fed) while
dropping every real one; the obstacle's robot-state history dropped every real state as
older than its horizon.  Stamps are capture times, so a correct one is never later than
its arrival, beyond the clock offset between hosts (milliseconds under NTP)."""
LOG_FORMAT = "%(asctime)s %(levelname)s [%(service)s] %(message)s"


def stamped_too_far_ahead(stamp_ns: int, received_ns: int, max_future_s: float | None = MAX_FUTURE_S) -> bool:
    """Whether a message stamped ``stamp_ns`` that arrived at ``received_ns`` is dropped as
    stamped in the future (:data:`MAX_FUTURE_S`; None: never)."""
    return max_future_s is not None and stamp_ns - received_ns > int(round(max_future_s * 1e9))


def stale_reason(msg: dict, latest_ns: int) -> str:
    """The reason of a ``stale_input`` :meth:`Service.discard`: ``msg`` is stamped no later
    than ``latest_ns``, the newest sample of its key the core has taken."""
    return (f"seq {msg['seq']}: stamp_ns {msg['stamp_ns']} is {(latest_ns - int(msg['stamp_ns'])) / 1e6:.1f} ms "
            "older than the newest sample's: dropped (samples are taken in stamp order; two publishers "
            "on one key, or one whose clock went back?)")


_TRACKED_HAND_KEY = keys.key_for("hand_observation", side=keys.TRACKED_SIDE)


def taken_in(m) -> bool:
    """Whether a cell service took in the recorded message ``m``
    (:class:`~pickassist.recording.reader.RecordedMessage`, its log time the arrival): a
    hand sample only of the tracked hand (:data:`~pickassist.bus.keys.TRACKED_SIDE`), and
    none the runtime drops as stamped too far ahead."""
    if m.msg_type == "hand_observation" and not m.key.endswith(_TRACKED_HAND_KEY):
        return False
    stamp = None if m.message is None else m.message.get("stamp_ns")
    return not (isinstance(stamp, int) and stamped_too_far_ahead(stamp, m.log_time_ns))


def as_received(messages: Iterable) -> list:
    """Of recorded messages, those a cell service took in (:func:`taken_in`): what a
    replay through a core feeds it, so that it gets what the live service got."""
    return [m for m in messages if taken_in(m)]


class _StopOrOrphaned:
    """``is_set()`` of a stop flag, or of the launcher being gone (what
    :func:`~pickassist.bus.session.open_session` polls while it waits for the router)."""

    def __init__(self, stop, launcher_gone: Callable[[], bool]):
        self._stop, self._launcher_gone = stop, launcher_gone

    def is_set(self) -> bool:
        return self._stop.is_set() or self._launcher_gone()


class _ServiceTag(logging.Filter):
    def __init__(self, service: str):
        super().__init__()
        self.service = service

    def filter(self, record: logging.LogRecord) -> bool:
        if not hasattr(record, "service"):
            record.service = self.service
        return True


def service_logger(name: str, level: int | str | None = None) -> logging.Logger:
    """Logger ``pickassist.service.<name>`` whose records carry ``service=<name>``.

    If the root logger has no handler yet, one is added printing ``LOG_FORMAT`` on stderr
    (level from ``PICKASSIST_LOG_LEVEL``, default INFO).
    """
    log = logging.getLogger(f"pickassist.service.{name}")
    if not any(isinstance(f, _ServiceTag) for f in log.filters):
        log.addFilter(_ServiceTag(name))
    root = logging.getLogger()
    if not root.handlers:
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter(LOG_FORMAT))
        handler.addFilter(_ServiceTag("-"))
        root.addHandler(handler)
        root.setLevel(os.environ.get("PICKASSIST_LOG_LEVEL", "INFO").upper())
    if level is not None:
        log.setLevel(level)
    return log


@dataclass
class KeyCounters:
    """Message counters of one key."""

    received: int = 0
    accepted: int = 0
    rejected: int = 0
    dropped: int = 0
    discarded: int = 0
    """Taken in by the bus, then not used by the service (:meth:`Service.discard`: a
    sample older than one it has)."""
    published: int = 0
    publish_errors: int = 0
    last_reason: str = ""


@dataclass
class Counters:
    """Message counters of a service (all keys)."""

    per_key: dict[str, KeyCounters] = field(default_factory=lambda: collections.defaultdict(KeyCounters))
    callback_errors: int = 0

    def total(self, name: str) -> int:
        return sum(getattr(c, name) for c in list(self.per_key.values()))

    def as_dict(self) -> dict:
        return {
            "in": self.total("accepted"),
            "received": self.total("received"),
            "out": self.total("published"),
            "rejected": self.total("rejected"),
            "dropped": self.total("dropped"),
            "discarded": self.total("discarded"),
            "publish_errors": self.total("publish_errors"),
            "callback_errors": self.callback_errors,
            "per_key": {k: {n: v for n, v in vars(c).items() if v} for k, c in sorted(self.per_key.items())},
        }


class Publisher:
    """Publishes messages of one type on one key.  Made by :meth:`Service.publisher`."""

    def __init__(self, service: "Service", msg_type: str, key: str, local_key: str, express: bool, block: bool):
        self.service = service
        self.msg_type = msg_type
        self.key = key
        self.local_key = local_key
        self._express = express
        self._block = block
        self._seq = itertools.count()
        self._zpub: zenoh.Publisher | None = None
        self._lock = threading.Lock()

    def _declare(self, session: zenoh.Session) -> None:
        self._zpub = session.declare_publisher(
            self.key,
            encoding=zenoh.Encoding(f"application/msgpack;{self.msg_type}/{SCHEMA_VERSION}"),
            congestion_control=zenoh.CongestionControl.BLOCK if self._block else zenoh.CongestionControl.DROP,
            express=self._express,
        )

    def next_seq(self) -> int:
        """The ``seq`` the next message gets when it has none."""
        with self._lock:
            return next(self._seq)

    def publish(self, msg: dict) -> bool:
        """Validate, encode and put one message; True if it was sent.

        ``schema_version`` and ``seq`` are filled in when missing (``seq`` counts per
        publisher from 0).  ``stamp_ns`` must be given: it is the capture time of the
        data, which only the caller knows.  An invalid message (a bug in the service) is
        not sent: it is counted, logged and reported on ``diag/<service>``.
        """
        counters = self.service.counters.per_key[self.key]
        if "seq" not in msg:
            msg["seq"] = self.next_seq()
        msg.setdefault("schema_version", SCHEMA_VERSION)
        try:
            payload = encode(self.msg_type, msg)
        except EncodeError as exc:
            counters.publish_errors += 1
            self.service._problem(self.key, "invalid_output", str(exc))
            return False
        zpub = self._zpub
        if zpub is None:
            counters.dropped += 1
            return False
        try:
            zpub.put(payload)
        except zenoh.ZError:
            if self._zpub is zpub:
                raise
            counters.dropped += 1  # undeclared meanwhile: the service is closing
            return False
        counters.published += 1
        return True

    put = publish


class Subscription:
    """One subscription: a key expression, a buffer and a callback (see :meth:`Service.subscribe`)."""

    def __init__(self, service: "Service", key_expr: str, msg_type: str | None, callback: Callable,
                 depth: int, raw: bool, channel: int | None = None):
        self.service = service
        self.key_expr = key_expr
        self.msg_type = msg_type
        self.callback = callback
        self.depth = depth
        self.raw = raw
        self.channel = channel
        self.buffer: collections.deque = collections.deque(maxlen=depth)
        self._zsub = None
        self._pump: threading.Thread | None = None

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Runs on a Zenoh thread: copy, enqueue, wake. Nothing that blocks, no Zenoh calls.
        try:
            item = (time.time_ns(), str(sample.key_expr), sample.payload.to_bytes())
            buf = self.buffer
            if len(buf) >= self.depth:
                # Evict the oldest here, not by the deque's maxlen, to count the drop on
                # the evicted message's key (another key, on a wildcard subscription),
                # and only if the service thread has not taken it meanwhile.
                try:
                    evicted = buf.popleft()
                except IndexError:
                    pass
                else:
                    self.service.counters.per_key[evicted[1]].dropped += 1
            buf.append(item)
            self.service._wake.set()
        except Exception:  # noqa: BLE001 - never let anything escape into Zenoh
            self.service.counters.callback_errors += 1

    def _declare(self, session: zenoh.Session) -> None:
        if self.channel is None:
            self._zsub = session.declare_subscriber(self.key_expr, self._on_sample)
            return
        # High-rate mode: Zenoh queues samples in its own (Rust) FIFO, so its network
        # threads never wait for the GIL; a pump thread moves them to the buffer in batches.
        self._zsub = session.declare_subscriber(self.key_expr, zenoh.handlers.FifoChannel(self.channel))
        self._pump = threading.Thread(target=self._run_pump, args=(self._zsub.handler,),
                                      name=f"pump-{self.key_expr}", daemon=True)
        self._pump.start()

    def _run_pump(self, handler) -> None:
        on_sample = self._on_sample
        try:
            while True:
                on_sample(handler.recv())  # recv blocks without holding the GIL
                while (sample := handler.try_recv()) is not None:
                    on_sample(sample)
        except zenoh.ZError:  # "channel is empty and closed": the subscriber is undeclared
            return

    def _join_pump(self, timeout_s: float) -> None:
        # After the undeclare the pump drains the channel and returns.  A daemon thread
        # still inside ``recv`` when the interpreter finalises is ended by pthread_exit in
        # Rust frames, which aborts the process ("FATAL: exception not rethrown", exit -6).
        pump, self._pump = self._pump, None
        if pump is not None:
            pump.join(timeout_s)


STOP_DEADLINE_S = 4.0
"""A service process still running this long after its SIGINT / SIGTERM prints every
thread's traceback to stderr and exits (``faulthandler``), inside the launcher's 5 s
grace (:class:`~pickassist.launcher.Launcher` ``grace_s``) before its SIGKILL.  In cell
runs a world or an executor now and then logged ``stopped`` (its session closed) and
was still running 5 s later; the dump says where the next one is."""

TRACEBACK_SIGNAL = signal.SIGUSR2
"""On this signal a service process prints every thread's traceback to stderr and goes on
(``faulthandler``, in C: also while the main thread is inside a C call that holds the
GIL, where no Python signal handler runs, so SIGTERM cannot arm :data:`STOP_DEADLINE_S`).
The launcher sends it to a child still running at the end of its grace, before SIGKILL.
Registered by :meth:`Service.run` (in the main thread) for the rest of the process: also
after ``run()`` returns and through the interpreter's exit.  A cell run's executor was killed that way without a line after SIGTERM.  Not SIGUSR1:
that is the executor's protective-stop reset."""

LAUNCHER_PID_ENV = "PICKASSIST_LAUNCHER_PID"
"""Set by the launcher for its children: a service whose parent is no longer that process
stops (see :meth:`Service.run`)."""


class Service:
    """A bus-connected service: one session, its publishers, subscriptions, timers.

    Parameters
    ----------
    name : str
        Service name (one key segment): tags logs and names ``diag/<name>``, the
        liveliness token and the status queryable.
    config : str, path or dict, optional
        Zenoh configuration (see :func:`pickassist.bus.session.load_config`).
    namespace : str, optional
        Key prefix for this cell (``PICKASSIST_NAMESPACE`` when not given).
    connect : list of str, optional
        Override the configuration's connect endpoints.
    diag_interval_s : float
        Minimum spacing of repeated diagnostics about one key.
    max_future_s : float or None
        Received messages stamped more than this after their arrival are dropped as bad
        input (:data:`MAX_FUTURE_S`); None takes every stamp.
    """

    def __init__(self, name: str, config: Any = None, namespace: str | None = None, *,
                 connect: list[str] | str | None = None, diag_interval_s: float = 1.0,
                 max_future_s: float | None = MAX_FUTURE_S):
        self.name = keys.check_segment(name, "service name")
        self.namespace = keys.check_namespace(namespace if namespace is not None
                                              else os.environ.get("PICKASSIST_NAMESPACE"))
        self.config = load_config(config, connect=connect)
        self.log = service_logger(self.name)
        self.counters = Counters()
        self.diag_interval_s = diag_interval_s
        self.max_future_s = max_future_s
        launcher = os.environ.get(LAUNCHER_PID_ENV)
        self._launcher_pid = int(launcher) if launcher and launcher.isdigit() else None
        self.session: zenoh.Session | None = None
        self._publishers: list[Publisher] = []
        self._subs: list[Subscription] = []
        self._on_close: list[Callable[[], Any]] = []
        self._timers: list[tuple[float, int, float, Callable[[], Any]]] = []
        self._timer_ids = itertools.count()
        self._queries: collections.deque = collections.deque(maxlen=64)
        self._wake = threading.Event()
        self._stop = SignalFlag()  # raised by SIGINT / SIGTERM, set by stop()
        self._ready = threading.Event()
        self._stopped = threading.Event()
        self._declared: list[Any] = []
        self._declared_outputs: list[Any] = []  # publishers and their tokens: undeclared after the close hooks
        self._last_diag: dict[tuple[str, str], float] = {}
        self._last_failure_log: dict[tuple[str, str], list] = {}  # (what, exception type) -> [when, unlogged]
        self._start_mono = time.monotonic()
        self._thread: threading.Thread | None = None
        self.exit_status = 0  # what run() returns: set by fail()
        self.stop_began_mono: float | None = None  # when stop() was called or the loop saw the stop
        self.scheduling = "normal"  # or "nice <n>" (_lower_priority), "SCHED_FIFO <priority>" (_raise_priority)
        self._diag_pub = self.publisher("diagnostic", service=self.name)
        compile_all()

    # --- declarations (before or during run) ----------------------------------------
    def key(self, msg_type: str, **fields: str) -> str:
        """The namespaced key of ``msg_type`` for this service."""
        return keys.key_for(msg_type, self.namespace, **fields)

    def publisher(self, msg_type: str, *, express: bool = True, block: bool | None = None,
                  **fields: str) -> Publisher:
        """A publisher of ``msg_type`` on its key (placeholders from ``fields``).

        ``express`` sends each message at once instead of batching (lower latency);
        ``block`` makes the publisher wait instead of dropping under congestion.  Default:
        drop for latest-value streams (a newer message replaces it anyway), wait for the
        others (``hands/*``, ``task/status``, ``diag/*``, ``sim/truth``), whose every message
        counts: a consumer's core and the recording must see the same stream for a replay
        to reproduce it (measured: 200 hand samples in a tight loop on a loaded machine lost
        some to Zenoh's drop policy before any subscriber saw them).
        """
        access.check_publish(self.name, msg_type)  # (the router enforces the same table)
        if block is None:
            block = not keys.MESSAGE_TYPES[msg_type].latest
        local = keys.key_for(msg_type, None, **fields)
        pub = Publisher(self, msg_type, keys.with_namespace(local, self.namespace), local, express, block)
        self._publishers.append(pub)
        if self.session is not None:
            self._declare_publisher(pub)
        return pub

    def subscribe(self, what: str, callback: Callable, *, latest: bool | None = None, depth: int | None = None,
                  raw: bool = False, channel: int | None = None, **fields: str) -> Subscription:
        """Subscribe to a message type (all its streams unless ``fields`` pick one) or a key expression.

        Parameters
        ----------
        what : str
            A message type name (``"camera_frame"``) or a key expression without namespace
            (``"camera/hand/rgbd"``, ``"**"``); the service's namespace is prefixed.
        callback : callable
            Typed: ``callback(msg: dict, key: str)`` with a decoded, validated message.
            Raw (``raw=True``): ``callback(payload: bytes, key: str, recv_ns: int)``.
            Runs on the service thread.
        latest : bool, optional
            Ring of ``depth`` (default 1) keeping the newest messages, instead of a FIFO
            of ``depth`` (default 1024).  Default: the message type's ``latest`` flag.
        channel : int, optional
            High-rate mode (the recorder): Zenoh keeps up to ``channel`` samples in its
            own FIFO and a pump thread moves them on, so Zenoh's network threads never
            wait for Python.  When that FIFO is full Zenoh applies back-pressure instead.
        """
        access.check_subscribe(self.name, what)
        if what in keys.MESSAGE_TYPES:
            msg_type = what
            key_expr = keys.subscription_key(what, self.namespace, **fields)
            if latest is None:
                latest = keys.MESSAGE_TYPES[what].latest
        else:
            if fields:
                raise TypeError("fields only apply to a message type")
            msg_type = None
            key_expr = keys.with_namespace(what, self.namespace) if what != "**" or self.namespace else what
        if depth is None:
            depth = 1 if latest else DEFAULT_FIFO_DEPTH
        sub = Subscription(self, key_expr, msg_type, callback, int(depth), raw, channel)
        self._subs.append(sub)
        if self.session is not None:
            sub._declare(self.session)
            self._declared.append(sub._zsub)
        return sub

    def on_close(self, fn: Callable[[], Any]) -> None:
        """Call ``fn()`` when the service stops, once its subscriptions are undeclared and
        before its publishers are (what ``fn`` publishes goes out) and its Zenoh session
        closes (the recorder writes what it still holds and closes its file there: a
        session close that hangs until the launcher's SIGKILL then costs the recording
        nothing)."""
        self._on_close.append(fn)

    def dispatch_pending(self, sub: "Subscription", until_mono: float | None = None) -> int:
        """Hand every sample ``sub`` still holds to its callback (from an :meth:`on_close`
        hook: what came in before the stop), or those it gets to before ``time.monotonic()``
        reaches ``until_mono``; returns how many are left undispatched."""
        until = float("inf") if until_mono is None else until_mono
        while sub.buffer and self._dispatch(sub, until):
            pass
        return len(sub.buffer)

    def every(self, period_s: float, fn: Callable[[], Any]) -> None:
        """Call ``fn()`` on the service thread every ``period_s`` seconds (wall clock)."""
        heapq.heappush(self._timers, (time.monotonic() + period_s, next(self._timer_ids), float(period_s), fn))
        self._wake.set()

    # --- reporting -----------------------------------------------------------------
    def report(self, level: str, code: str, message: str, key: str | None = None, count: int | None = None,
               stamp_ns: int | None = None) -> bool:
        """Publish a diagnostic on ``diag/<service>`` (and log it)."""
        getattr(self.log, {"warning": "warning", "error": "error", "debug": "debug"}.get(level, "info"))(
            "%s%s: %s", f"{key}: " if key else "", code, message)
        msg = {"stamp_ns": stamp_ns if stamp_ns is not None else time.time_ns(), "service": self.name,
               "level": level, "code": code, "message": message[:4000]}
        if key is not None:
            msg["key"] = key[:256]
        if count is not None:
            msg["count"] = int(count)
        return self._diag_pub.publish(msg)

    def discard(self, key: str, code: str, reason: str) -> None:
        """A message on ``key`` that a callback took in and then did not use, since its
        core cannot (``code`` e.g. ``stale_input``: a sample older than the newest it
        has): counted (``discarded``) and reported as bad input is, once on
        ``diag/<service>`` and then at most once per diag interval with the running
        count, never a line per message."""
        self.counters.per_key[key].discarded += 1
        self._problem(key, code, reason, counted="discarded")

    def _problem(self, key: str, code: str, reason: str, counted: str | None = None) -> None:
        """Report a problem about ``key`` once, then at most once per diag interval."""
        now = time.monotonic()
        c = self.counters.per_key[key]
        c.last_reason = reason[:200]
        last = self._last_diag.get((key, code))
        if last is not None and now - last < self.diag_interval_s:
            return
        self._last_diag[(key, code)] = now
        counted = counted or {"bad_input": "rejected", "invalid_output": "publish_errors"}.get(code)
        count = None if counted is None else getattr(c, counted)
        try:
            if key == self._diag_pub.key and code == "invalid_output":
                self.log.error("%s: %s", code, reason)  # never recurse on our own diag publisher
                return
            self.report("warning" if counted in ("rejected", "discarded") else "error", code, reason, key=key,
                        count=count)
        except Exception:  # noqa: BLE001 - reporting must never take the service down
            self.log.exception("could not report %s on %s", code, key)

    def _log_failure(self, what: str, exc: Exception) -> None:
        """Log that a callback or timer raised ``exc``: with its traceback the first time
        (per callback or timer and exception type), then at most once per diag interval one
        line with how many times since.  A timer of the world raising on every 2 ms call
        logged a full traceback each time."""
        now = time.monotonic()
        entry = self._last_failure_log.get((what, type(exc).__name__))
        if entry is None:
            self._last_failure_log[(what, type(exc).__name__)] = [now, 0]
            self.log.error("%s failed", what, exc_info=exc)
            return
        entry[1] += 1
        if now - entry[0] >= self.diag_interval_s:
            self.log.error("%s failed again, %d time(s) since its last report (%s: %s; traceback logged once)",
                           what, entry[1], type(exc).__name__, exc)
            entry[0], entry[1] = now, 0

    def status(self) -> dict:
        """Uptime and message counters (what the status queryable answers)."""
        return {"service": self.name, "namespace": self.namespace, "pid": os.getpid(),
                "uptime_s": round(time.monotonic() - self._start_mono, 3),
                "connected": self.session is not None, "scheduling": self.scheduling,
                **self.counters.as_dict()}

    def _lower_priority(self) -> None:
        """Every thread of this process to the niceness :data:`NICENESS_ENV
        <pickassist.realtime.NICENESS_ENV>` asks for, once the session is open: the
        start-up (imports, model load, the session's threads) runs at the launcher's
        priority.  Exec'd under ``nice -n 10``, the obstacle service's start-up was
        starved by the rest of the cell's and came up 10.6 s after the launcher (a cell
        run that had every service alive after 15.4 s).  Refused or misspelt: one
        warning, and the service runs on at its priority."""
        from pickassist import realtime

        try:
            increment = realtime.niceness_from_env()
            if increment is None:
                return
            value = realtime.renice_threads(increment)
        except (ValueError, PermissionError) as exc:
            self.log.warning("%s; running at the launcher's priority", exc)
            return
        self.scheduling = f"nice {value}"
        self.log.info("threads at nice %d", value)

    def _raise_priority(self) -> None:
        """SCHED_FIFO for every thread of this process if :data:`PRIORITY_ENV
        <pickassist.realtime.PRIORITY_ENV>` asks for it (:mod:`pickassist.realtime`):
        after the session opened, so Zenoh's threads exist and the start-up ran at the
        normal priority; threads started later inherit it.  Refused or misspelt: one
        warning, and the service runs on at its normal priority."""
        from pickassist import realtime

        try:
            prio = realtime.priority_from_env()
        except ValueError as exc:
            self.log.warning("%s; running at normal priority", exc)
            return
        if prio is None:
            return
        try:
            realtime.raise_threads(prio)
        except realtime.RealtimeNotPermitted as exc:
            self.log.warning("%s; running at normal priority", exc.strerror)
            return
        self.scheduling = f"SCHED_FIFO {prio}"
        self.log.info("threads at %s", self.scheduling)

    # --- lifecycle -------------------------------------------------------------------
    def _declare_publisher(self, pub: Publisher) -> None:
        pub._declare(self.session)
        self._declared_outputs.append(pub._zpub)
        self._declared_outputs.append(self.session.liveliness().declare_token(
            keys.publisher_token_key(self.name, pub.local_key, self.namespace)))

    def _open(self) -> bool:
        self.log.info("opening Zenoh session (%s, connect %s)", self.config.get("mode"),
                      self.config.get("connect", {}).get("endpoints"))
        session = open_session(self.config, stop=_StopOrOrphaned(self._stop, self._launcher_gone),
                               on_wait=self._waiting_for_router)
        if session is None:
            if self._launcher_gone():
                self.log.warning("launcher (pid %d) is gone: stopping before its router came", self._launcher_pid)
            return False
        self.session = session
        for pub in self._publishers:
            self._declare_publisher(pub)
        for sub in self._subs:
            sub._declare(session)
            self._declared.append(sub._zsub)
        self._declared.append(session.declare_queryable(keys.status_key(self.name, self.namespace),
                                                        self._on_query))
        self._lower_priority()  # before the token: alive means at the cell's priority
        self._declared.append(session.liveliness().declare_token(keys.alive_key(self.name, self.namespace)))
        self.log.info("running (namespace %r)", self.namespace)
        return True

    def _launcher_gone(self) -> bool:
        """Whether this service's launcher (:data:`LAUNCHER_PID_ENV`) is gone, killed without
        a chance to stop it: a service of a cell nobody supervises any more stops too,
        also while it still waits for the router (which was the launcher: it waited for
        good)."""
        return self._launcher_pid is not None and os.getppid() != self._launcher_pid

    def _waiting_for_router(self, waited_s: float) -> None:
        # a cell's services may start before its router: keep waiting, but say so
        self.log.warning("no Zenoh router at %s after %.0f s%s; still waiting for it",
                         ", ".join(endpoints(self.config)) or "(no connect endpoint)", waited_s,
                         credentials_hint())

    def _on_query(self, query: zenoh.Query) -> None:
        self._queries.append(query)  # answered on the service thread
        self._wake.set()

    def _dispatch(self, sub: Subscription, until: float | None = None) -> bool:
        """Dispatch what ``sub`` holds now; False if it stopped before the end: the service
        is stopping (``until`` None: the loop), or ``time.monotonic()`` reached ``until``."""
        # Only what is queued now, with due timers run between messages: a callback slower
        # than its stream's rate (the executor's plan checks under CPU contention) would
        # otherwise keep this loop busy and starve the timers - a 1.37 s gap in the
        # executor's 100 Hz control loop, measured in a covering run.  And not on past a
        # stop: a recorder's backlog of a million messages held its stop past the deadline.
        buf = sub.buffer
        stop = self._stop
        for _ in range(len(buf)):
            if until is None:
                if stop.is_set():
                    return False
            elif time.monotonic() >= until:
                return False
            try:
                recv_ns, key, payload = buf.popleft()
            except IndexError:
                return True
            c = self.counters.per_key[key]
            c.received += 1
            if sub.raw:
                arg: tuple = (payload, key, recv_ns)
            else:
                msg_type = sub.msg_type
                if msg_type is None:
                    parsed = keys.parse_key(key)
                    msg_type = parsed.msg_type if parsed else None
                if msg_type is None:
                    c.rejected += 1
                    self._problem(key, "bad_input", f"key {key!r} is not a key of any message type")
                    continue
                try:
                    msg = decode(msg_type, payload)
                except DecodeError as exc:
                    c.rejected += 1
                    self._problem(key, "bad_input", exc.reason)
                    continue
                ahead = msg["stamp_ns"] - recv_ns  # (every schema requires an integer stamp_ns)
                if stamped_too_far_ahead(msg["stamp_ns"], recv_ns, self.max_future_s):
                    c.rejected += 1
                    self._problem(key, "bad_input",
                                  f"seq {msg['seq']}: stamp_ns {msg['stamp_ns']} is {ahead / 1e9:.3f} s after the "
                                  f"message arrived (this host's clock; at most {self.max_future_s:g} s "
                                  "allowed): dropped")
                    continue
                arg = (msg, key)
            c.accepted += 1
            try:
                sub.callback(*arg)
            except Exception as exc:  # noqa: BLE001 - a bug in a callback must not stop the service
                self.counters.callback_errors += 1
                self._log_failure(f"callback for {key}", exc)
                self._problem(key, "callback_error", f"{type(exc).__name__}: {exc}")
            if self._timers and self._timers[0][0] <= time.monotonic():
                self._run_timers()  # a due control tick goes before the next message
        return True

    def _answer_queries(self) -> None:
        while self._queries:
            query = self._queries.popleft()
            try:
                # on its own key, not the query's: a query of every status (pickassist/status/*)
                # then says who answered, and access control lets a service reply on its key only
                query.reply(keys.status_key(self.name, self.namespace), json.dumps(self.status()),
                            encoding=zenoh.Encoding.APPLICATION_JSON)
            except Exception:  # noqa: BLE001
                self.log.exception("status reply failed")
            finally:
                query.drop()

    def _run_timers(self) -> float:
        """Run due timers; return seconds until the next one (at most 0.1)."""
        now = time.monotonic()
        while self._timers and self._timers[0][0] <= now:
            due, tid, period, fn = heapq.heappop(self._timers)
            try:
                fn()
            except Exception as exc:  # noqa: BLE001
                self.counters.callback_errors += 1
                self._log_failure(f"timer {fn!r}", exc)
                self._problem(self._diag_pub.key, "callback_error", f"timer: {type(exc).__name__}: {exc}")
            nxt = due + period
            now = time.monotonic()
            heapq.heappush(self._timers, (nxt if nxt > now else now + period, tid, period, fn))
        wait = 0.1
        if self._timers:
            wait = min(wait, max(0.0, self._timers[0][0] - time.monotonic()))
        return wait

    def run(self, install_signals: bool = True) -> int:
        """Open the session, serve until :meth:`stop` (or SIGINT / SIGTERM), clean up;
        returns 0, or the exit status given to :meth:`fail`."""
        old = {}
        if install_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                old[sig] = signal.signal(sig, lambda signum, frame: self._stop_on_signal())
            faulthandler.register(TRACEBACK_SIGNAL, file=sys.stderr, all_threads=True)
        try:
            if not self._open():
                return 0
            self._raise_priority()
            self._ready.set()
            next_parent_check = 0.0
            while not self._stop.is_set():
                if time.monotonic() >= next_parent_check:
                    next_parent_check = time.monotonic() + 1.0
                    if self._launcher_gone():
                        self.log.warning("launcher (pid %d) is gone: stopping", self._launcher_pid)
                        break
                wait = self._run_timers()
                self._wake.wait(wait)
                self._wake.clear()
                for sub in self._subs:
                    if sub.buffer:
                        self._dispatch(sub)
                if self._queries:
                    self._answer_queries()
            return self.exit_status
        finally:
            self._close()
            for sig, handler in old.items():
                signal.signal(sig, handler)
            # TRACEBACK_SIGNAL stays registered: what runs after run() returns (the world
            # closing its render workers) and the interpreter's exit can hang too, and an
            # unregistered SIGUSR2 ended the process without a word.
            self._stopped.set()

    def start(self, wait_ready_s: float | None = 10.0) -> "Service":
        """Run in a background thread (tests, embedding); wait until the session is open."""
        self._thread = threading.Thread(target=self.run, kwargs={"install_signals": False},
                                        name=f"service-{self.name}", daemon=True)
        self._thread.start()
        if wait_ready_s is not None and not self._ready.wait(wait_ready_s):
            raise TimeoutError(f"service {self.name} did not connect within {wait_ready_s} s")
        return self

    def wait_ready(self, timeout_s: float | None = None) -> bool:
        return self._ready.wait(timeout_s)

    def _stop_on_signal(self) -> None:
        """SIGINT / SIGTERM: stop, and exit :data:`STOP_DEADLINE_S` later whatever is
        still running (its threads' tracebacks go to stderr first); the deadline holds
        after :meth:`run` returns and through the interpreter's exit (atexit handlers,
        threads joined, modules torn down) until the interpreter disables faulthandler,
        the last step of its finalisation: a hang after that (in a C or Rust exit
        handler) is not ended by it, and there :data:`TRACEBACK_SIGNAL` ends the process
        (its default action) with no traceback to print.

        Takes no lock (:mod:`pickassist.signal_flag`): ``_wake.set()`` here, inside the
        loop's ``_wake.wait()``, waited for the lock its own thread held (a world at the
        end of a covering run, until the stop deadline ended it).  The loop sees the flag
        at its next wake-up (<= 0.1 s)."""
        if not self._stop.is_set():
            faulthandler.dump_traceback_later(STOP_DEADLINE_S, exit=True, file=sys.stderr)
        self._stop.raise_from_signal()

    def fail(self, code: str, message: str, exit_status: int = 1) -> None:
        """Stop the service because it cannot go on (a render worker of the world died):
        reported once on ``diag/<service>`` (level error), and :meth:`run` returns
        ``exit_status`` instead of 0, so the launcher restarts the process.  Call it on the
        service thread (a timer or callback); later calls only stop."""
        if not self.exit_status:
            self.exit_status = int(exit_status) or 1
            try:
                self.report("error", code, f"{message}; stopping (exit status {self.exit_status})")
            except Exception:  # noqa: BLE001 - the stop must still happen
                self.log.exception("could not report %s", code)
        self.stop()

    def stop(self, join_s: float = 5.0) -> None:
        """Ask the service to stop; from another thread, also wait for it (up to ``join_s``)."""
        if self.stop_began_mono is None:
            self.stop_began_mono = time.monotonic()
        self._stop.set()
        self._wake.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(join_s)

    @property
    def running(self) -> bool:
        return self._ready.is_set() and not self._stopped.is_set()

    @staticmethod
    def _undeclare(objs: list) -> None:
        for obj in reversed(objs):
            try:
                obj.undeclare()
            except Exception:  # noqa: BLE001 - already gone with the session
                pass
        objs.clear()

    def _close(self) -> None:
        if self.stop_began_mono is None:  # (a signal: the loop saw it within 0.1 s)
            self.stop_began_mono = time.monotonic()
        # Input first (liveliness token, status queryable, subscriptions): the close hooks
        # see what came before the stop and nothing after.  The publishers stay declared
        # through the hooks: a hook's diagnostic (the recorder's drain, a callback failing
        # there) goes out, where a put on an undeclared publisher raised ("Undeclared
        # publisher") and the report failed with a traceback.
        self._undeclare(self._declared)
        for sub in self._subs:
            sub._join_pump(timeout_s=2.0)
        for fn in self._on_close:
            try:
                fn()
            except Exception:  # noqa: BLE001 - the session must still close
                self.log.exception("close hook %r failed", fn)
        for pub in self._publishers:
            pub._zpub = None  # (before the undeclare: a publish now is a counted drop)
        self._undeclare(self._declared_outputs)
        session, self.session = self.session, None
        if session is not None:
            t0 = time.monotonic()
            try:
                session.close()
            except Exception:  # noqa: BLE001
                self.log.exception("closing the session failed")
            took = time.monotonic() - t0
            if took > 1.0:  # the launcher kills a child that takes 5 s to stop: say where it went
                self.log.warning("closing the Zenoh session took %.1f s", took)
            self.log.info("stopped: %s", json.dumps({k: v for k, v in self.counters.as_dict().items() if k != "per_key"}))
