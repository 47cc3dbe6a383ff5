"""Republish a recording on the bus with its original spacing (``pickassist replay``).

Messages go out in log-time order; message ``i`` is put at
``t_wall(i) = t_wall(0) + (log_time(i) - log_time(0)) / rate`` (``rate=None``: as fast as
possible).  Payloads are republished byte for byte on their recorded keys, optionally
moved to another namespace.
"""

from __future__ import annotations

import os
import threading
import time
from typing import Callable, Collection, Iterable

from pickassist.bus import keys as bus_keys
from pickassist.recording.reader import iter_messages


def remap_namespace(key: str, namespace: str | None) -> str:
    """``key`` with its namespace replaced by ``namespace`` (None: unchanged, "" : no namespace)."""
    if namespace is None:
        return key
    parsed = bus_keys.parse_key(key)
    local = key[len(parsed.namespace) + 1:] if parsed and parsed.namespace else key
    return bus_keys.with_namespace(local, namespace)


def replay(path: str | os.PathLike, put: Callable[[str, bytes], object], *, keys: Iterable[str] | None = None,
           topics: Collection[str] | None = None, rate: float | None = 1.0, namespace: str | None = None, stop: threading.Event | None = None,
           sleep: Callable[[float], None] = time.sleep, clock: Callable[[], float] = time.monotonic) -> dict:
    """Put every message of ``path`` through ``put(key, payload)`` with the recorded spacing.

    Parameters
    ----------
    put : callable
        ``put(key, payload)``; e.g. a Zenoh session's ``put``.
    keys : iterable of str, optional
        Key expressions selecting channels.
    topics : collection of str, optional
        Only the channels of these topics (those that hold bus messages, say).
    rate : float or None
        Playback speed (1 = real time, 2 = twice as fast); None = as fast as possible.
    namespace : str, optional
        Republish under this namespace instead of the recorded one.
    stop : threading.Event, optional
        Set to end the replay early.

    Returns
    -------
    dict
        ``messages`` published, ``duration_s`` of the recording, ``wall_s`` taken and the
        largest lateness ``max_late_s`` of a message behind its schedule.
    """
    if rate is not None and rate <= 0:
        raise ValueError("rate must be > 0 (or None for as fast as possible)")
    n = 0
    t0_log = None
    t0_wall = clock()
    last_log = None
    max_late = 0.0
    for rm in iter_messages(path, keys=keys, decode=False):
        if stop is not None and stop.is_set():
            break
        if topics is not None and rm.key not in topics:
            continue
        if t0_log is None:
            t0_log = rm.log_time_ns
        if rate is not None:
            due = t0_wall + (rm.log_time_ns - t0_log) / 1e9 / rate
            now = clock()
            if due > now:
                sleep(due - now)
            else:
                max_late = max(max_late, now - due)
        put(remap_namespace(rm.key, namespace), rm.payload)
        last_log = rm.log_time_ns
        n += 1
    return {"messages": n, "duration_s": ((last_log - t0_log) / 1e9) if n else 0.0,
            "wall_s": clock() - t0_wall, "max_late_s": max_late}
