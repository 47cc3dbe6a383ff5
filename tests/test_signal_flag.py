"""SignalFlag: what a signal handler may raise without taking a lock."""

from __future__ import annotations

import os
import signal
import threading

from pickassist.signal_flag import POLL_S, SignalFlag


def test_raised_inside_its_own_wait_it_ends_the_wait():
    # the handler runs on the waiting thread itself, inside Event.wait(): the case that
    # hung a service when its handler called Event.set()
    flag = SignalFlag()
    old = signal.signal(signal.SIGUSR2, lambda s, f: flag.raise_from_signal())
    try:
        threading.Timer(0.1, os.kill, (os.getpid(), signal.SIGUSR2)).start()
        assert flag.wait(30.0)  # True: raised, not timed out
    finally:
        signal.signal(signal.SIGUSR2, old)


def test_set_from_a_thread_wakes_at_once_and_clear_resets_both():
    flag = SignalFlag()
    threading.Timer(0.05, flag.set).start()
    assert flag.wait(5.0) and flag.is_set()
    flag.clear()
    assert not flag.is_set()
    flag.raise_from_signal()
    assert flag.is_set()
    flag.clear()
    assert not flag.is_set()


def test_wait_times_out_unset():
    assert SignalFlag().wait(2 * POLL_S) is False
