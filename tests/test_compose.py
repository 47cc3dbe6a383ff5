"""compose.yaml: parses, runs exactly the launcher's services with the launcher's commands."""

from __future__ import annotations

import shutil
import subprocess

import pytest
import yaml

from pickassist.cell import CELL_SERVICES, REPO, CellOptions, service_command

COMPOSE = REPO / "compose.yaml"
IN_CONTAINER = CellOptions(runs_dir="/app/runs")


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


@pytest.mark.skipif(shutil.which("docker-compose") is None,
                    reason="Debian's docker-compose is installed by scripts/system-deps.sh")
def test_docker_compose_accepts_the_file():
    proc = subprocess.run(["docker-compose", "-f", str(COMPOSE), "config", "--quiet"],
                          capture_output=True, text=True, timeout=60, cwd=REPO)
    assert proc.returncode == 0, proc.stderr


def test_services_are_exactly_the_launchers_plus_the_router(compose):
    assert set(compose["services"]) == {"zenoh", *CELL_SERVICES}
    assert compose["services"]["zenoh"]["image"].startswith("eclipse/zenoh:")


def test_each_container_runs_the_launchers_command(compose):
    for name in CELL_SERVICES:
        launcher = service_command(name, IN_CONTAINER, python="python")  # no --connect: config
        assert compose["services"][name]["command"] == launcher, name
        assert "zenoh" in compose["services"][name]["depends_on"]


def test_router_uses_the_compose_config_and_publishes_on_loopback_only(compose):
    router = compose["services"]["zenoh"]
    assert router["command"] == ["-c", "/config/compose-router.json5"]
    assert all(p.startswith("127.0.0.1:") for p in router["ports"])
    assert (REPO / "config" / "compose-router.json5").exists()
    assert "runs:/app/runs" in compose["services"]["recorder"]["volumes"]


def test_image_points_services_at_the_compose_config():
    dockerfile = (REPO / "Dockerfile").read_text()
    assert "PICKASSIST_ZENOH_CONFIG=compose" in dockerfile
    for path in ("pickassist", "services", "schemas", "config", "scenarios"):
        assert f"COPY {path} " in dockerfile


def test_cpu_shares_mirror_the_launchers_niceness(compose):
    """Each container's CPU weight is the CFS weight of the service's niceness under the
    launcher (1024 / 1.25^nice), so the hand -> plan path has the same precedence."""
    from pickassist.cell import service_niceness

    for name in CELL_SERVICES:
        n = service_niceness(name)
        want = None if n == 0 else round(1024 / 1.25 ** n)
        assert compose["services"][name].get("cpu_shares") == want, name


def test_the_hand_path_asks_for_the_launchers_real_time_priority(compose):
    """The same SCHED_FIFO priorities as under the launcher (CELL_REALTIME), asked the same
    way (PRIORITY_ENV) and allowed by SYS_NICE; the others run fair-scheduled."""
    from pickassist.cell import service_realtime
    from pickassist.realtime import PRIORITY_ENV

    for name in CELL_SERVICES:
        svc, prio = compose["services"][name], service_realtime(name)
        if prio is None:
            assert PRIORITY_ENV not in svc.get("environment", {}) and "cap_add" not in svc, name
        else:
            assert svc["environment"][PRIORITY_ENV] == str(prio), name
            assert svc["cap_add"] == ["SYS_NICE"], name
