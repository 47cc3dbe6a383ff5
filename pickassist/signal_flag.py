"""A flag that a signal handler can raise without taking a lock.

A Python signal handler runs on the main thread between two bytecodes, wherever that
thread is, also inside ``threading.Event.wait()`` or ``Event.set()`` with the event's
(non-reentrant) lock held.  A handler that calls ``Event.set()`` there waits for a lock
its own thread holds, forever: a world service hung that way at a stop, its traceback in
the handler's ``set()`` called from inside the loop's ``wait()``.  :class:`SignalFlag` is
set from a handler by assigning a bool, which takes no lock; threads set it through an
event, which also wakes a waiter at once.
"""

from __future__ import annotations

import threading
import time

__all__ = ["SignalFlag"]

POLL_S = 0.05
"""How often :meth:`SignalFlag.wait` looks at the flag a handler raised (no one is woken
by it)."""


class SignalFlag:
    """Raised by a signal handler (:meth:`raise_from_signal`) or set by a thread (:meth:`set`)."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self._raised = False

    def raise_from_signal(self) -> None:
        """From a signal handler: takes no lock; :meth:`wait` sees it within :data:`POLL_S`."""
        self._raised = True

    def set(self) -> None:
        """From a thread (never from a signal handler): also wakes :meth:`wait` at once."""
        self._event.set()

    def clear(self) -> None:
        self._raised = False
        self._event.clear()

    def is_set(self) -> bool:
        return self._raised or self._event.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        """Until set or raised, or ``timeout`` seconds; returns :meth:`is_set`."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._raised:
            left = POLL_S if deadline is None else min(POLL_S, deadline - time.monotonic())
            if left <= 0 or self._event.wait(left):
                break
        return self.is_set()
