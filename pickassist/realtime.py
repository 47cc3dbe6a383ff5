"""Real-time scheduling (``SCHED_FIFO``) for the cell's hand sample → plan path.

Why: on a small machine the cell's services share the cores, and the predictor waits for
one.  Niceness (:data:`pickassist.cell.CELL_NICENESS`) only reweights Linux's fair
scheduler: a woken nice-0 predictor still queues behind a CPU-bound world for a time
slice.  A ``SCHED_FIFO`` thread preempts every fair-scheduled one the moment it wakes, as
a robot controller's threads do (ROS 2's real-time guidance, PREEMPT_RT cells).  Measured
by ``benchmarks/bench_cell_latency.py`` (a hand sample to its plan at the router, whole
cell running, this 2-core machine at load 5-7, 2 runs per task and setting alternated):
p50 10.4 / p90 15.7 / p99 21.2 ms (n 134) with the niceness table alone, p50 4.4 / p90
5.7 / p99 15.6 ms (n 126) with the router's and the predictor's threads at FIFO 20; the
camera → hand rate stayed the same (a hand sample every 88.5 / 90.7 ms, median).

Who runs at it (:data:`pickassist.cell.CELL_REALTIME`): the launcher's own Zenoh threads
(the embedded router routes every sample) and every thread of the services on the path.
A service raises itself once its session is open (:meth:`Service.run
<pickassist.bus.runtime.Service.run>`), so its start-up (imports, model load) does not
hold a core at real-time priority; threads it starts later inherit the policy.  The
launcher asks for it through :data:`PRIORITY_ENV`, which ``compose.yaml`` sets too.

Needs CAP_SYS_NICE (root, or a container with ``cap_add: [SYS_NICE]``) or an
``RLIMIT_RTPRIO`` allowance (``/etc/security/limits.conf``: ``@realtime - rtprio 99``).
Without it the process says so once and keeps running at its normal priority.  The
kernel's real-time throttling (``sched_rt_runtime_us``, 95 % of each second by default)
keeps a runaway real-time thread from starving the machine.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterable

__all__ = ["NICENESS_ENV", "PRIORITY_ENV", "ZENOH_THREAD_PREFIXES", "RealtimeNotPermitted",
           "check_priority", "child_processes", "fifo_permitted", "niceness_from_env",
           "priority_from_env", "raise_threads", "renice_threads", "thread_ids", "thread_name",
           "thread_policy"]

PRIORITY_ENV = "PICKASSIST_REALTIME_PRIORITY"
"""Environment variable: a service started with it raises its threads to ``SCHED_FIFO``
at this priority (1..99) once its session is open."""

NICENESS_ENV = "PICKASSIST_NICENESS"
"""Environment variable: a service started with it adds this much (-20..19) to the
niceness of every thread of its process once its session is open (the launcher's
:data:`pickassist.cell.CELL_NICENESS`); its start-up runs at the launcher's priority."""

ZENOH_THREAD_PREFIXES = ("app-", "net-", "acc-", "rx-", "tx-")
"""Names of Zenoh's runtime threads (zenoh-python 1.x: application, network, acceptor,
receive and transmit pools), the only threads the launcher raises in its own process."""


class RealtimeNotPermitted(OSError):
    """The process may not use ``SCHED_FIFO`` (no CAP_SYS_NICE, no RLIMIT_RTPRIO)."""


def check_priority(value, where: str) -> int:
    """``value`` as a ``SCHED_FIFO`` priority (an integer 1..99); ValueError naming ``where``."""
    if isinstance(value, bool):
        raise ValueError(f"{where}: {value!r} is not a real-time priority (an integer 1..99)")
    try:
        prio = int(str(value).strip()) if isinstance(value, str) else value
    except ValueError:
        raise ValueError(f"{where}: {value!r} is not a real-time priority (an integer 1..99)") from None
    if not isinstance(prio, int) or not 1 <= prio <= 99:
        raise ValueError(f"{where}: {value!r} is not a real-time priority (an integer 1..99)")
    return prio


def priority_from_env(environ=os.environ) -> int | None:
    """The priority :data:`PRIORITY_ENV` asks for, None when unset or empty; ValueError if bad."""
    raw = environ.get(PRIORITY_ENV, "")
    return None if raw.strip() == "" else check_priority(raw, PRIORITY_ENV)


def thread_ids(pid: int | None = None) -> list[int]:
    """Thread ids of process ``pid`` (default this one), from ``/proc/<pid>/task``."""
    try:
        return sorted(int(t) for t in os.listdir(f"/proc/{pid or os.getpid()}/task"))
    except OSError:
        return []


def thread_name(tid: int, pid: int | None = None) -> str | None:
    """A thread's name (``comm``), None if it is gone."""
    try:
        with open(f"/proc/{pid or os.getpid()}/task/{tid}/comm") as f:
            return f.read().strip()
    except OSError:
        return None


def thread_policy(tid: int) -> tuple[int, int]:
    """(scheduling policy, real-time priority) of a thread; ProcessLookupError if it is gone."""
    return os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority


def fifo_permitted(priority: int = 1) -> bool:
    """Whether this process may use ``SCHED_FIFO`` at ``priority``: tried on a throwaway
    thread (pid 0 is the calling thread), which then ends."""
    result = []

    def attempt():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except PermissionError:
            result.append(False)
            return
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        result.append(True)

    t = threading.Thread(target=attempt, name="fifo-probe")
    t.start()
    t.join()
    return bool(result and result[0])


def raise_threads(priority: int, pid: int | None = None,
                  name_prefixes: Iterable[str] | None = None) -> list[int]:
    """Put the threads of ``pid`` (default this process) under ``SCHED_FIFO`` at ``priority``.

    Only threads whose name starts with one of ``name_prefixes`` (all when None) and that
    are not at that policy and priority already; returns the ids it changed.  A thread
    that ends meanwhile is skipped.

    Raises
    ------
    RealtimeNotPermitted
        The kernel refused (EPERM): no CAP_SYS_NICE and no RLIMIT_RTPRIO for ``priority``.
    """
    prio = check_priority(priority, "real-time priority")
    prefixes = None if name_prefixes is None else tuple(name_prefixes)
    changed = []
    for tid in thread_ids(pid):
        if prefixes is not None:
            name = thread_name(tid, pid)
            if name is None or not name.startswith(prefixes):
                continue
        try:
            if thread_policy(tid) == (os.SCHED_FIFO, prio):
                continue
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(prio))
        except ProcessLookupError:
            continue  # the thread ended
        except PermissionError as exc:
            raise RealtimeNotPermitted(
                exc.errno, f"SCHED_FIFO {prio} not permitted (needs CAP_SYS_NICE or an RLIMIT_RTPRIO "
                           f"of at least {prio})") from None
        changed.append(tid)
    return changed


def niceness_from_env(environ=os.environ) -> int | None:
    """The niceness increment :data:`NICENESS_ENV` asks for, None when unset, empty or 0;
    ValueError naming the variable if it is not an integer in -20..19."""
    raw = environ.get(NICENESS_ENV, "").strip()
    if raw == "":
        return None
    try:
        value = int(raw)
    except ValueError:
        value = None
    if value is None or not -20 <= value <= 19:
        raise ValueError(f"{NICENESS_ENV}: {raw!r} is not a niceness (an integer -20..19)")
    return value or None


def child_processes(pid: int | None = None) -> list[int]:
    """Processes started by ``pid`` (default this one) and by them, in turn, from
    ``/proc/<pid>/task/<tid>/children``."""
    out, todo = [], [pid or os.getpid()]
    while todo:
        p = todo.pop()
        for tid in thread_ids(p):
            try:
                with open(f"/proc/{p}/task/{tid}/children") as f:
                    kids = [int(k) for k in f.read().split()]
            except OSError:
                continue
            out.extend(kids)
            todo.extend(kids)
    return out


def renice_threads(increment: int, pid: int | None = None) -> int:
    """Set every thread of ``pid`` (default this process) and of the processes it has
    started to the niceness of its main thread plus ``increment`` (within -20..19);
    returns that niceness.

    Linux keeps a niceness per thread and a new thread or process takes its creator's,
    so this covers the threads that exist (Zenoh's, OpenBLAS's), the child processes
    started before (the world's render workers, which do most of its work), and every
    thread and process started later.  One that ends meanwhile is skipped;
    PermissionError if the kernel refuses (a negative increment without CAP_SYS_NICE).
    """
    pid = pid or os.getpid()
    target = max(-20, min(19, os.getpriority(os.PRIO_PROCESS, pid) + int(increment)))
    for proc in [pid, *child_processes(pid)]:
        for tid in thread_ids(proc):
            try:
                os.setpriority(os.PRIO_PROCESS, tid, target)  # PRIO_PROCESS of a tid: that thread
            except ProcessLookupError:
                continue
    return target
