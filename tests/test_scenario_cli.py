"""``pickassist scenario``: stopping it stops every service it started; bad arguments are usage errors."""

import contextlib
import os
import re
import signal
import subprocess
import sys

import pytest

from pickassist.bus.testing import REPO, wait_until
from pickassist.cli import main


def _stat(pid: int) -> tuple[str, int] | None:
    """(state, start time) of a process from /proc/<pid>/stat (fields 3 and 22), or None."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            stat = f.read()
    except (FileNotFoundError, ProcessLookupError):
        return None
    fields = stat[stat.rindex(")") + 2:].split()  # (the name, in parentheses, may hold spaces)
    return fields[0], int(fields[19])


class _Cell:
    """The service PIDs a cell's launcher wrote to its cell.log, each with the start time
    its process had when the test first read it: a PID counts as one of ours only while
    the process that holds it started then (a PID can be reused once its service is gone)."""

    def __init__(self):
        self.started: dict[int, int | None] = {}

    def saw(self, pid: int) -> None:
        if pid not in self.started:
            st = _stat(pid)
            self.started[pid] = st[1] if st else None

    def alive(self, pid: int) -> bool:
        st = _stat(pid)
        return st is not None and st[0] != "Z" and st[1] == self.started.get(pid)

    def running(self) -> list[int]:
        return [p for p in self.started if self.alive(p)]

    def kill(self) -> None:
        for p in self.running():
            os.kill(p, signal.SIGKILL)


@contextlib.contextmanager
def _scenario(tmp_path):
    """``pickassist scenario`` once its launcher has started all 7 services: yields the
    launcher's Popen and the services' :class:`_Cell`.  On the way out (also when the cell
    never came up) the launcher and every service still running are killed, by PID."""
    out = tmp_path / "sc"
    log = out / "OHTR_screwdriver-s0" / "cell.log"
    cell = _Cell()
    proc = None

    def started_all():
        if not log.exists():
            return False
        pids = [int(p) for p in re.findall(r"started \w+ \(pid (\d+)", log.read_text())]
        for p in pids:
            cell.saw(p)
        return len(pids) == 7

    try:
        proc = subprocess.Popen([sys.executable, "-m", "pickassist.cli", "scenario", "OHTR_screwdriver",
                                 "--out", str(out)], cwd=REPO, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        assert wait_until(started_all, 60), log.read_text() if log.exists() else "no cell.log"
        assert all(cell.alive(p) for p in cell.started)
        yield proc, cell
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(10)
        cell.kill()


def test_sigterm_stops_the_cell_it_started(tmp_path):
    with _scenario(tmp_path) as (proc, cell):
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
        assert wait_until(lambda: not cell.running(), 10), cell.running()


def test_services_stop_when_their_launcher_is_killed(tmp_path):
    """SIGKILL leaves the launcher no chance to stop anything: each service notices its
    parent is gone (within about a second of its service loop; a service still starting up,
    e.g. grasp warming up open3d at a low priority, notices once it gets there) and stops."""
    with _scenario(tmp_path) as (proc, cell):
        proc.kill()
        proc.wait(timeout=10)
        assert wait_until(lambda: not cell.running(), 45), cell.running()


@pytest.mark.parametrize("value,says", [("1,2,3", "expected WIDTH,HEIGHT"), ("wide,0.2", "expected WIDTH,HEIGHT"),
                                        ("0.5,0.2", "0.02..0.4 m")])
def test_a_bad_obstacle_is_a_usage_error_naming_the_option(capsys, value, says):
    """``scenario --obstacle``: a malformed or out-of-range size is refused while the
    arguments are parsed, one line naming the option, exit 2, no traceback, no cell."""
    from pickassist.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["scenario", "OCWC", "--obstacle", value])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "argument --obstacle" in err and says in err and "Traceback" not in err


@pytest.mark.parametrize("successes,status", [((True, True), 0), ((True, False), 1)])
def test_the_exit_status_says_whether_every_run_succeeded(tmp_path, monkeypatch, capsys, successes, status):
    """The runs themselves are replaced here (each brings a whole cell up); what is tested
    is that a failed run is not reported as success by the exit status, which `make run`
    passes on, and that the summary still names it."""
    from pickassist.cli import cell_cmds, main, scenario_cmd

    outcomes = iter(successes)

    def fake_run(name, seed, args, out):
        return {"task": name, "seed": seed, "success": next(outcomes), "checks": {"completed": True},
                "recording": str(out / f"{name}-s{seed}" / "run.mcap")}

    monkeypatch.setattr(scenario_cmd, "run_once", fake_run)
    monkeypatch.setattr(cell_cmds, "ensure_model", lambda path: path)
    assert main(["scenario", "OCWC", "--runs", "2", "--out", str(tmp_path / "o")]) == status
    assert f"{sum(successes)}/2 runs succeeded" in capsys.readouterr().out
    assert (tmp_path / "o" / "summary.md").read_text().count("| OCWC |") == 2


def test_env_takes_the_table_name_and_excludes_obstacle(capsys):
    """The help said env1..env9 and the option wanted 5 ("invalid int value: 'env5'");
    --env with --obstacle ran the obstacle under the env's name."""
    from pickassist.cli import build_parser, main

    for given in ("env5", "5", "ENV5"):
        assert build_parser().parse_args(["scenario", "OCWC", "--env", given]).env == 5
    for argv, says in ((["--env", "env10"], "argument --env: Table 1 has env1..env9 (or 1..9); got 'env10'"),
                       (["--env", "5", "--obstacle", "0.1,0.2"], "argument --obstacle: not allowed with argument --env")):
        with pytest.raises(SystemExit) as exc:
            main(["scenario", "OCWC", *argv])
        assert exc.value.code == 2 and says in capsys.readouterr().err


def test_a_taken_port_is_refused_before_the_earlier_run_is_replaced(tmp_path, capsys):
    import socket

    earlier = tmp_path / "sc" / "OCWC-s0"
    earlier.mkdir(parents=True)
    (earlier / "run.mcap").write_bytes(b"the earlier run")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["scenario", "OCWC", "--port", str(port), "--out", str(tmp_path / "sc")]) == 2
    assert f"--port {port}: cannot listen on 127.0.0.1:{port}" in capsys.readouterr().err
    assert (earlier / "run.mcap").read_bytes() == b"the earlier run"


@pytest.mark.parametrize("services,says", [("recorder,tracker,recorder", "recorder given more than once"),
                                           ("recorder --no-record", "nothing to start")])
def test_up_refuses_a_service_twice_or_none_left(services, says, capsys):
    argv = ["up", "--port", "0", "--duration", "1", "--no-realtime", "--services", *services.split()]
    assert main(argv) == 2
    assert says in capsys.readouterr().err
