"""``pickassist scenario``: stopping it stops every service it started; bad arguments are usage errors."""

import os
import re
import signal
import subprocess
import sys

import pytest

from pickassist.bus.testing import REPO, wait_until
from pickassist.cli import main


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _start(tmp_path):
    out = tmp_path / "sc"
    proc = subprocess.Popen([sys.executable, "-m", "pickassist.cli", "scenario", "OHTR_screwdriver",
                             "--out", str(out)], cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    log = out / "OHTR_screwdriver-s0" / "cell.log"
    pids: list[int] = []

    def started_all():
        if not log.exists():
            return False
        pids[:] = [int(p) for p in re.findall(r"started \w+ \(pid (\d+)", log.read_text())]
        return len(pids) == 7

    assert wait_until(started_all, 60), log.read_text() if log.exists() else "no cell.log"
    assert all(_alive(p) for p in pids)
    return proc, pids


def _cleanup(proc, pids):
    if proc.poll() is None:
        proc.kill()
    for p in pids:
        if _alive(p):
            os.kill(p, signal.SIGKILL)


def test_sigterm_stops_the_cell_it_started(tmp_path):
    proc, pids = _start(tmp_path)
    try:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
        assert wait_until(lambda: not any(_alive(p) for p in pids), 10), [p for p in pids if _alive(p)]
    finally:
        _cleanup(proc, pids)


def test_services_stop_when_their_launcher_is_killed(tmp_path):
    """SIGKILL leaves the launcher no chance to stop anything: each service notices its
    parent is gone (within about a second of its service loop; a service still starting up,
    e.g. grasp warming up open3d at a low priority, notices once it gets there) and stops."""
    proc, pids = _start(tmp_path)
    try:
        proc.kill()
        proc.wait(timeout=10)
        assert wait_until(lambda: not any(_alive(p) for p in pids), 45), [p for p in pids if _alive(p)]
    finally:
        _cleanup(proc, pids)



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
