"""`pickassist up`'s launcher: embedded router, child services, restart with backoff, clean stop."""

from __future__ import annotations

import io
import json
import os
import re
import signal
import sys
import textwrap

import pytest

from pickassist.bus.testing import wait_until
from pickassist.cell import CELL_SERVICES, REPO, CellOptions, service_command
from pickassist.cli import main
from pickassist.demos.format import demo_set_hash
from pickassist.demos.synth import synth_ocwc
from pickassist.forecast import ForecastConfig
from pickassist.launcher import Launcher
from pickassist.models import save_model, train
from pickassist.realtime import ZENOH_THREAD_PREFIXES, thread_ids, thread_name, thread_policy

pytestmark = pytest.mark.router


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    ds = synth_ocwc(seed=1, n_per_env=2)
    path = tmp_path_factory.mktemp("m") / "model.msgpack"
    save_model(path, train({"ocwc": ds}), ForecastConfig(), {"ocwc": demo_set_hash(ds)})
    return str(path)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_services_come_up_restart_and_stop(model_path, tmp_path):
    out = io.StringIO()
    opts = CellOptions(model=model_path, runs_dir=str(tmp_path / "runs"))
    launcher = Launcher(["predictor", "recorder"], opts, port=0, out=out, stable_s=60.0)
    launcher.start()
    try:
        ok, seconds, seen = launcher.wait_alive(timeout_s=15.0)
        assert ok, (seen, out.getvalue()[-2000:])
        predictor = launcher.children[0]
        first_pid = predictor.proc.pid
        os.kill(first_pid, signal.SIGKILL)  # a crash
        assert wait_until(lambda: (launcher.poll() or True) and predictor.proc is not None
                          and predictor.proc.pid != first_pid, timeout_s=10.0)
        assert predictor.restarts == 1 and predictor.exit_codes == [-signal.SIGKILL]
        ok, _, _ = launcher.wait_alive(timeout_s=15.0)
        assert ok
        pids = [c.proc.pid for c in launcher.children]
    finally:
        launcher.stop()
    assert not any(_alive(p) for p in pids)
    text = out.getvalue()
    assert "[predictor]" in text and "[recorder]" in text and "restarting in 0.5 s" in text
    assert list((tmp_path / "runs").glob("*.mcap"))  # the recorder wrote its file and closed it
    # SIGTERM stops a service cleanly: exit code 0, not a kill.
    assert launcher.children[1].exit_codes[-1] == 0, text[-3000:]


def test_a_recorder_killed_mid_run_goes_on_in_a_second_part_and_the_first_is_kept(tmp_path):
    """A scenario's recorder (``--out run.mcap``) that dies and is restarted writes
    ``run-2.mcap``: what it recorded before is kept (was: the restart wrote ``run.mcap``
    again, and the run's start was lost), and the launcher counts the exit."""
    from pickassist.bus.examples import example
    from pickassist.bus.runtime import Service
    from pickassist.bus.session import load_config
    from pickassist.recording.reader import iter_messages, recording_parts

    out = io.StringIO()
    run = tmp_path / "run.mcap"
    launcher = Launcher(["recorder"], CellOptions(record_file=str(run)), port=0, out=out, stable_s=60.0)
    launcher.start()  # (stops what it started if it fails)
    src = None
    seq = [0]

    def publish_until(cond, timeout_s=15.0):
        def step():
            diag.publish(example("diagnostic", seq=seq[0]))
            seq[0] += 1
            launcher.poll()
            return cond()
        return wait_until(step, timeout_s, 0.05)

    def recorded(path):
        return {m.message["seq"] for m in iter_messages(path, skip_invalid=True)} if path.exists() else set()

    try:
        src = Service("src", load_config("client", connect=[launcher.endpoint]))
        diag = src.publisher("diagnostic", service="probe")
        src.start()
        recorder = launcher.children[0]
        assert launcher.wait_alive(timeout_s=15.0)[0], out.getvalue()[-2000:]
        assert publish_until(lambda: len(recorded(run)) >= 3), out.getvalue()[-2000:]  # flushed at 0.5 s
        before = recorded(run)
        first_pid = recorder.proc.pid
        os.kill(first_pid, signal.SIGKILL)
        second = tmp_path / "run-2.mcap"
        assert publish_until(lambda: recorder.proc is not None and recorder.proc.pid != first_pid
                             and len(recorded(second)) >= 3), out.getvalue()[-2000:]
    finally:
        if src is not None:
            src.stop()
        launcher.stop()
    assert recorded(run) >= before, "the first part lost what it had recorded"
    assert recording_parts(run) == [run, second]
    assert not recorded(run) & recorded(second)
    assert recorder.exits_while_running == 1 and recorder.restarts == 1


def test_backoff_doubles_for_a_service_that_keeps_dying(tmp_path):
    out = io.StringIO()
    # A predictor with a missing model exits at once with status 2.
    launcher = Launcher(["predictor"], CellOptions(model=str(tmp_path / "none.msgpack")), port=0,
                        out=out, max_backoff_s=1.0)
    launcher.start()
    try:
        assert wait_until(lambda: (launcher.poll() or True) and launcher.children[0].restarts >= 2,
                          timeout_s=20.0)
    finally:
        launcher.stop()
    child = launcher.children[0]
    assert child.exit_codes[:2] == [2, 2]
    assert "restarting in 0.5 s" in out.getvalue() and "restarting in 1.0 s" in out.getvalue()


def test_a_run_in_which_a_service_died_ends_with_status_1_naming_it(tmp_path):
    """``up`` over a predictor that could only crash-loop exited 0."""
    out = io.StringIO()
    launcher = Launcher(["predictor"], CellOptions(model=str(tmp_path / "none.msgpack")), port=0,
                        out=out, max_backoff_s=0.5).start()
    assert launcher.run(until=lambda: launcher.children[0].restarts >= 1) == 1
    assert "died while the cell ran: predictor x" in out.getvalue()


def test_service_commands_are_the_cell_services():
    opts = CellOptions(model="m.msgpack", scenario="s.json")
    for name in CELL_SERVICES:
        cmd = service_command(name, opts, connect="tcp/127.0.0.1:7447", namespace="c1", python="python")
        assert cmd[:3] == ["python", "-m", f"services.{name}"] and cmd[-4:] == [
            "--connect", "tcp/127.0.0.1:7447", "--namespace", "c1"]
    with pytest.raises(KeyError):
        service_command("nope", opts)


def test_up_refuses_bad_arguments(tmp_path, capsys):
    assert main(["up", "--port", "0", "--services", "world,warp"]) == 2
    assert "unknown ['warp']" in capsys.readouterr().err
    assert main(["up", "--port", "0", "--services", "world", "--scenario", str(tmp_path / "no.json")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["up", "--port", "0", "--services", "predictor", "--model", str(tmp_path / "no.msgpack")]) == 2
    assert "pickassist train" in capsys.readouterr().err
    # read at launch: refused with the file's own fault, not by a service restarted for good
    (tmp_path / "bad.json").write_text("{not json")
    assert main(["up", "--port", "0", "--services", "world", "--scenario", str(tmp_path / "bad.json")]) == 2
    assert "bad.json: line 1, column 2: not valid JSON" in capsys.readouterr().err
    (tmp_path / "nope.json").write_text('{"task": "NOPE"}')
    assert main(["up", "--port", "0", "--services", "world", "--scenario", str(tmp_path / "nope.json")]) == 2
    assert "task 'NOPE' is not one of" in capsys.readouterr().err
    (tmp_path / "bad.msgpack").write_bytes(b"garbage")
    assert main(["up", "--port", "0", "--services", "predictor", "--model", str(tmp_path / "bad.msgpack")]) == 2
    assert "bad.msgpack: not a PickAssist model file" in capsys.readouterr().err
    assert main(["run", "world", "--connect", "tcp/127.0.0.1:9", "--scenario", str(tmp_path / "nope.json")]) == 2
    assert "task 'NOPE' is not one of" in capsys.readouterr().err


def test_up_on_a_taken_port_says_so_in_one_line_as_the_router_process_does(capsys):
    """The launcher's message carried Zenoh's Rust source paths; it is now the router
    process's (test_bus_config), with what to do."""
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["up", "--services", "recorder", "--port", str(port), "--duration", "1"]) == 2
    err = capsys.readouterr().err
    assert f"error: cannot listen on 127.0.0.1:{port}: " in err, err
    assert "choose another --port" in err and ".rs:" not in err and "Traceback" not in err, err


def test_up_from_another_directory_gives_the_services_absolute_paths(tmp_path, monkeypatch, capsys):
    """The services run in the repository: the cell's own scenarios are found from any
    directory, and the user's relative paths (a scenario, the runs folder) are the user's."""
    import shutil

    import pickassist.launcher
    from pickassist.cell import REPO
    from pickassist.errors import UserError

    seen = []

    class Stop(pickassist.launcher.Launcher):
        def __init__(self, names, opts, **kwargs):
            seen.append(opts)
            raise UserError("stopped before starting")

    monkeypatch.setattr(pickassist.launcher, "Launcher", Stop)
    monkeypatch.chdir(tmp_path)
    assert main(["up", "--port", "0", "--services", "world,recorder"]) == 2
    assert seen[-1].scenario == str(REPO / "scenarios" / "ocwc_env5.json")
    assert seen[-1].runs_dir == str(tmp_path / "runs")
    shutil.copy(REPO / "scenarios" / "ocwc_env5.json", tmp_path / "mine.json")
    assert main(["up", "--port", "0", "--services", "world", "--scenario", "mine.json", "--runs", "rec"]) == 2
    assert seen[-1].scenario == str(tmp_path / "mine.json") and seen[-1].runs_dir == str(tmp_path / "rec")
    assert "stopped before starting" in capsys.readouterr().err


def _thread_niceness(pid: int) -> set[int]:
    """Niceness of every thread of ``pid`` (field 19 of /proc/<pid>/task/<tid>/stat)."""
    out = set()
    for stat in (f"/proc/{pid}/task/{tid}/stat" for tid in os.listdir(f"/proc/{pid}/task")):
        try:
            with open(stat) as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except FileNotFoundError:  # a thread that just ended
            continue
        out.add(int(fields[16]))  # fields after "comm)": state is field 3, nice field 19
    return out


def _thread_policies(pid: int) -> set[tuple[int, int]]:
    """(scheduling policy, real-time priority) of every thread of ``pid``."""
    out = set()
    for tid in thread_ids(pid):
        try:
            out.add(thread_policy(tid))
        except ProcessLookupError:  # a thread that just ended
            continue
    return out


def test_services_run_at_their_niceness_and_priority_also_after_a_restart(model_path, tmp_path):
    from pickassist.realtime import fifo_permitted

    out = io.StringIO()
    opts = CellOptions(model=model_path, runs_dir=str(tmp_path / "runs"))
    base = os.getpriority(os.PRIO_PROCESS, 0)
    fifo = fifo_permitted()
    launcher = Launcher(["predictor", "recorder"], opts, port=0, out=out, niceness={"recorder": 7},
                        realtime={"predictor": 20, "router": 21})
    launcher.start()
    try:
        ok, _, seen = launcher.wait_alive(timeout_s=15.0)
        assert ok, (seen, out.getvalue()[-2000:])
        predictor, recorder = launcher.children
        # Alive means its Zenoh session (its threads) is up: every thread carries the niceness.
        assert _thread_niceness(recorder.proc.pid) == {min(base + 7, 19)}
        assert _thread_niceness(predictor.proc.pid) == {base}
        # The predictor raises itself just after its session opened: every thread, none left over.
        want = {(os.SCHED_FIFO, 20)} if fifo else {(os.SCHED_OTHER, 0)}
        assert wait_until(lambda: _thread_policies(predictor.proc.pid) == want, timeout_s=5.0), \
            (_thread_policies(predictor.proc.pid), out.getvalue()[-2000:])
        assert _thread_policies(recorder.proc.pid) == {(os.SCHED_OTHER, 0)}
        if fifo:  # the router's Zenoh threads, and only those, in this process
            zenoh = [t for t in thread_ids() if (thread_name(t) or "").startswith(ZENOH_THREAD_PREFIXES)]
            assert zenoh and {thread_policy(t) for t in zenoh} == {(os.SCHED_FIFO, 21)}
            assert os.sched_getscheduler(0) == os.SCHED_OTHER
        first = recorder.proc.pid
        os.kill(first, signal.SIGKILL)
        assert wait_until(lambda: (launcher.poll() or True) and recorder.proc is not None
                          and recorder.proc.pid != first, timeout_s=10.0)
        assert launcher.wait_alive(timeout_s=15.0)[0]
        assert _thread_niceness(recorder.proc.pid) == {min(base + 7, 19)}
    finally:
        launcher.stop()
    assert "started recorder (pid" in out.getvalue() and ", nice 7)" in out.getvalue()
    if fifo:
        assert ", SCHED_FIFO 20)" in out.getvalue() and "threads at SCHED_FIFO 20" in out.getvalue()
    else:
        assert "not permitted" in out.getvalue()


def test_default_niceness_is_the_cells_table_and_bad_values_are_refused():
    from pickassist.cell import CELL_NICENESS
    from pickassist.errors import UserError

    launcher = Launcher(list(CELL_SERVICES), CellOptions(model="m.msgpack"), port=0)
    assert {c.name: c.niceness for c in launcher.children} == {n: CELL_NICENESS.get(n, 0) for n in CELL_SERVICES}
    # The latency path runs at full priority, the world and the slow perception below it.
    assert {c.name for c in launcher.children if c.niceness == 0} == {"tracker", "predictor", "executor"}
    assert all(c.niceness == 0 for c in Launcher(["world", "grasp"], port=0, niceness={}).children)
    with pytest.raises(UserError, match="unknown service 'warp'"):
        Launcher(["world"], port=0, niceness={"warp": 3})
    with pytest.raises(UserError, match="-20..19"):
        Launcher(["world"], port=0, niceness={"world": 20})
    with pytest.raises(UserError, match="-20..19"):
        Launcher(["world"], port=0, niceness={"world": 2.5})


def test_default_realtime_is_the_cells_table_and_bad_values_are_refused():
    from pickassist.cell import CELL_REALTIME
    from pickassist.errors import UserError

    launcher = Launcher(list(CELL_SERVICES), CellOptions(model="m.msgpack"), port=0)
    assert {c.name: c.realtime for c in launcher.children} == {n: CELL_REALTIME.get(n) for n in CELL_SERVICES}
    # Only the hand path: the world, the slow perception and the recorder stay fair-scheduled.
    assert {c.name for c in launcher.children if c.realtime} == {"predictor"}
    assert launcher.realtime["router"] == CELL_REALTIME["router"]
    assert all(c.realtime is None for c in Launcher(["tracker", "predictor"], port=0, realtime={}).children)
    with pytest.raises(UserError, match="unknown service 'warp'"):
        Launcher(["world"], port=0, realtime={"warp": 3})
    for bad in (0, 100, 2.5, "x"):
        with pytest.raises(UserError, match="realtime priority of predictor: .* 1..99"):
            Launcher(["world"], port=0, realtime={"predictor": bad})


def test_where_real_time_is_refused_the_cell_says_so_and_runs_fair(monkeypatch, tmp_path):
    from pickassist import realtime

    monkeypatch.setattr(realtime, "fifo_permitted", lambda priority=1: False)
    out = io.StringIO()
    launcher = Launcher(["tracker"], CellOptions(runs_dir=str(tmp_path)), port=0, out=out,
                        realtime={"tracker": 10, "router": 20}).start()  # (not the cell's table)
    try:
        tracker = launcher.children[0]
        with open(f"/proc/{tracker.proc.pid}/environ", "rb") as f:
            env = f.read().split(b"\0")
        assert not any(e.startswith(realtime.PRIORITY_ENV.encode() + b"=") for e in env)
        assert _thread_policies(tracker.proc.pid) == {(os.SCHED_OTHER, 0)}
    finally:
        launcher.stop()
    assert "SCHED_FIFO) is not permitted here (needs CAP_SYS_NICE" in out.getvalue()
    assert "SCHED_FIFO 10" not in out.getvalue()


@pytest.mark.parametrize("flag, want", [([], None), (["--no-realtime"], {})])
def test_up_runs_the_hand_path_at_real_time_priority_unless_told_not_to(monkeypatch, flag, want, capsys):
    import pickassist.launcher
    from pickassist.errors import UserError

    seen = {}

    class Stop(pickassist.launcher.Launcher):
        def __init__(self, *args, **kwargs):
            seen.update(kwargs)
            raise UserError("stopped before starting")

    monkeypatch.setattr(pickassist.launcher, "Launcher", Stop)
    assert main(["up", "--services", "tracker", "--port", "0", *flag]) == 2
    assert seen["realtime"] == want and "stopped before starting" in capsys.readouterr().err


def test_a_services_start_up_runs_at_the_launchers_priority_then_every_thread_is_lowered(tmp_path):
    """renice_threads, as a service applies NICENESS_ENV once its session is open: the
    threads that exist, the ones started afterwards and the processes it had started
    end at base + increment."""
    import subprocess
    import sys

    script = (
        "import json, os, subprocess, sys, threading\n"
        "from pickassist.realtime import renice_threads, thread_ids\n"
        "stop = threading.Event()\n"
        "early = threading.Thread(target=stop.wait); early.start()\n"
        "worker = subprocess.Popen([sys.executable, '-c', 'import sys; sys.stdin.read()'],\n"
        "                          stdin=subprocess.PIPE)  # like the world's render workers\n"
        "before = {os.getpriority(os.PRIO_PROCESS, t) for t in thread_ids()}\n"
        "value = renice_threads(3)\n"
        "late = threading.Thread(target=stop.wait); late.start()\n"
        "after = {os.getpriority(os.PRIO_PROCESS, t) for t in thread_ids()}\n"
        "child = {os.getpriority(os.PRIO_PROCESS, t) for t in thread_ids(worker.pid)}\n"
        "stop.set(); early.join(); late.join(); worker.stdin.close(); worker.wait()\n"
        "print(json.dumps([sorted(before), value, sorted(after), sorted(child)]))\n")
    base = os.getpriority(os.PRIO_PROCESS, 0)
    before, value, after, child = json.loads(subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=60, cwd=REPO,
        check=True).stdout)
    want = min(base + 3, 19)
    assert before == [base]  # the start-up: every thread at the launcher's priority
    assert value == want and after == [want]
    assert child == [want]  # and the process it had started


def test_a_bad_niceness_variable_is_named_and_refused():
    from pickassist.realtime import NICENESS_ENV, niceness_from_env

    assert niceness_from_env({}) is None and niceness_from_env({NICENESS_ENV: "0"}) is None
    assert niceness_from_env({NICENESS_ENV: " 7 "}) == 7
    for bad in ("ten", "20", "-21", "1.5"):
        with pytest.raises(ValueError, match=NICENESS_ENV):
            niceness_from_env({NICENESS_ENV: bad})


STUCK_IN_C_SCRIPT = textwrap.dedent("""
    import re, sys
    from pickassist.bus.runtime import Service
    from pickassist.bus.session import load_config
    svc = Service("predictor", load_config("client", connect=[sys.argv[1]]))

    def stuck_in_c():
        print("entering the C call", flush=True)
        # one C call that holds the GIL for as long as it runs: no Python signal handler
        # (so no SIGTERM, no stop deadline) gets a turn
        re.fullmatch(r"(a+)+b", "a" * 64)

    svc.every(0.05, stuck_in_c)
    sys.exit(svc.run())
""")


def test_a_child_stuck_past_its_grace_prints_where_before_it_is_killed(tmp_path):
    out = io.StringIO()
    launcher = Launcher(["predictor"], CellOptions(runs_dir=str(tmp_path)), port=0, out=out, grace_s=1.0,
                        niceness={}, realtime={})
    child = launcher.children[0]
    child.cmd = [sys.executable, "-c", STUCK_IN_C_SCRIPT, launcher.endpoint]
    launcher.start()
    try:
        ok, _, seen = launcher.wait_alive(timeout_s=15.0)
        assert ok, (seen, out.getvalue()[-2000:])
        assert wait_until(lambda: "entering the C call" in out.getvalue(), 10.0), out.getvalue()[-2000:]
        pid = child.proc.pid
    finally:
        launcher.stop()
    assert not _alive(pid)
    text = out.getvalue()
    assert "predictor did not stop in 1 s" in text, text[-2000:]
    # faulthandler's dump, through the child's pipe: the frame it is stuck in
    assert "in stuck_in_c" in text, text[-3000:]
    assert launcher.children[0].exit_codes[-1] == -signal.SIGKILL


def test_interrupted_while_the_services_come_up_it_stops_those_it_started(tmp_path, monkeypatch):
    """Ctrl-C (or SIGTERM, raised as KeyboardInterrupt) between two services' starts: the
    one started is stopped and the router closed before the interrupt goes on (they used
    to run on until they noticed their launcher had gone)."""
    real, calls = Launcher._spawn, []

    def spawn(self, child):
        calls.append(child.name)
        if len(calls) == 2:
            raise KeyboardInterrupt
        real(self, child)

    monkeypatch.setattr(Launcher, "_spawn", spawn)
    out = io.StringIO()
    launcher = Launcher(["recorder", "tracker"], CellOptions(runs_dir=str(tmp_path / "runs")), port=0,
                        out=out, realtime={})
    with pytest.raises(KeyboardInterrupt):
        launcher.start()
    first = launcher.children[0]
    assert calls == ["recorder", "tracker"] and first.exit_codes, out.getvalue()
    pid = int(re.search(r"started recorder \(pid (\d+)", out.getvalue())[1])
    assert not _alive(pid) and launcher.router is None


def test_a_service_waiting_for_its_router_stops_once_its_launcher_is_gone():
    """The launcher is the router: killed (SIGKILL, OOM) while a service still waited for
    it, the service waited for good (the launcher-gone check was only in the run loop,
    once connected).  Here the launcher PID it is given is not its parent: gone."""
    import subprocess

    from pickassist.bus.runtime import LAUNCHER_PID_ENV
    from pickassist.bus.session import free_port

    child = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(REPO)!r})
        from pickassist.bus.runtime import Service
        Service("tracker", connect=["tcp/127.0.0.1:{free_port()}"]).run()
        print("run returned", flush=True)
    """)
    env = dict(os.environ, **{LAUNCHER_PID_ENV: str(os.getpid() + 1_000_000)})  # (no such parent)
    proc = subprocess.Popen([sys.executable, "-c", child], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        out, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0 and "run returned" in out, out
    assert "is gone: stopping before its router came" in out, out


def _launcher_with(script: str, **kw) -> Launcher:
    """A launcher whose one child runs ``script`` (no router: ``_spawn`` alone)."""
    launcher = Launcher(["recorder"], port=0, out=io.StringIO(), restart=False, **kw)
    launcher.children[0].cmd = [sys.executable, "-c", textwrap.dedent(script)]
    return launcher


def test_a_childs_output_that_is_not_utf8_is_shown_and_its_pipe_kept_draining():
    """One byte that is not UTF-8 (a C library's output) killed the output pump with
    UnicodeDecodeError; the pipe, unread, filled and the child blocked in its next write."""
    launcher = _launcher_with("""
        import sys
        sys.stdout.buffer.write(b"caf\\xe8\\n")
        sys.stdout.flush()
        for i in range(2000):  # ~200 KB: more than a pipe holds
            print("x" * 100, flush=True)
        print("done", flush=True)
    """)
    child = launcher.children[0]
    launcher._spawn(child)
    try:
        assert child.proc.wait(timeout=20) == 0  # (blocked in a write: never)
        launcher._threads[0].join(timeout=5)
    finally:
        if child.proc.poll() is None:
            child.proc.kill()
            child.proc.wait()
    out = launcher.out.getvalue()
    assert "[recorder] caf\\xe8" in out and out.rstrip().endswith("[recorder] done")


def test_a_second_signal_while_stopping_does_not_cut_the_stop_short():
    """Under sigterm_as_interrupt (scenario runs, up's start), a second SIGTERM or Ctrl-C
    while stop() waited out a child's grace raised KeyboardInterrupt there: the child that
    ignored SIGTERM was never killed."""
    import threading

    from pickassist.launcher import sigterm_as_interrupt

    launcher = _launcher_with("""
        import signal, time
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # (a service stuck in a C call)
        print("ready", flush=True)
        time.sleep(60)
    """, grace_s=2.0)
    child = launcher.children[0]
    before = signal.signal(signal.SIGTERM, lambda s, f: None)  # a signal after the stop: harmless here
    try:
        launcher._spawn(child)
        proc = child.proc
        assert wait_until(lambda: "ready" in launcher.out.getvalue(), timeout_s=10.0)
        threading.Timer(0.7, os.kill, (os.getpid(), signal.SIGTERM)).start()  # while it waits
        with sigterm_as_interrupt():
            launcher.stop()  # (raised KeyboardInterrupt)
        # ended after its grace, as without the second signal (by the traceback request's
        # SIGUSR2 here, which a plain Python child does not handle, or the SIGKILL after it)
        assert proc.poll() in (-signal.SIGUSR2, -signal.SIGKILL)
        out = launcher.out.getvalue()
        assert "did not stop in 2 s: killing it" in out and "asked for nothing more" in out
    finally:
        signal.signal(signal.SIGTERM, before)
        if child.proc is not None and child.proc.poll() is None:
            child.proc.kill()
            child.proc.wait()
