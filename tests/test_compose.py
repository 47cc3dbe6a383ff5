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


ACCESS = REPO / "compose.access.yaml"


@pytest.fixture(scope="module")
def compose_access() -> dict:
    return yaml.safe_load(ACCESS.read_text())


@pytest.mark.skipif(shutil.which("docker-compose") is None,
                    reason="Debian's docker-compose is installed by scripts/system-deps.sh")
def test_docker_compose_accepts_the_access_control_override():
    proc = subprocess.run(["docker-compose", "-f", str(COMPOSE), "-f", str(ACCESS), "config"],
                          capture_output=True, text=True, timeout=60, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    merged = yaml.safe_load(proc.stdout)
    predictor = merged["services"]["predictor"]
    # merged over the base file's: the command and real-time priority stay, the role is added
    assert predictor["command"] == service_command("predictor", IN_CONTAINER, python="python")
    assert predictor["environment"] == {"PICKASSIST_REALTIME_PRIORITY": "20",
                                        "PICKASSIST_ZENOH_CREDENTIALS": "/run/secrets/predictor"}


def test_access_control_override_gives_every_service_its_own_role(compose_access):
    from pickassist.bus import access, compose_access as ca

    assert set(compose_access["services"]) == {"zenoh", *CELL_SERVICES}
    for name in CELL_SERVICES:
        svc = compose_access["services"][name]
        assert name in access.ROLES
        assert svc["secrets"] == [name], name
        assert svc["environment"] == {access.CREDENTIALS_ENV: ca.secret_path(name)}, name
        assert set(svc) == {"secrets", "environment"}, name  # nothing of the base file replaced
    router = compose_access["services"]["zenoh"]
    assert router["command"] == ["-c", f"/config/{ca.ACCESS_CONFIG}.json5"]
    assert router["secrets"] == [ca.ROUTER_SECRET]
    assert {k: v["file"] for k, v in compose_access["secrets"].items()} == ca.credentials_secrets(CELL_SERVICES)
    # where access.write_credentials puts them
    assert ca.credentials_secrets(["tracker"])["tracker"] == f"./{ca.SECRETS_DIR}/tracker.credentials"
    assert ca.credentials_secrets([])[ca.ROUTER_SECRET] == f"./{ca.SECRETS_DIR}/{access.DICTIONARY_FILE}"


def test_the_access_control_router_config_is_up_to_date():
    import json5

    from pickassist.bus import compose_access as ca
    from pickassist.bus.session import config_path

    path = config_path(ca.ACCESS_CONFIG)
    assert path.read_text() == ca.router_config_text(), \
        f"{path.name} is out of date: run `pickassist access compose-config`"
    cfg, base = json5.loads(path.read_text()), json5.loads(config_path(ca.BASE_CONFIG).read_text())
    assert cfg["transport"]["auth"]["usrpwd"]["dictionary_file"] == ca.secret_path(ca.ROUTER_SECRET)
    assert cfg["access_control"]["default_permission"] == "deny"
    del cfg["access_control"], cfg["transport"]["auth"]
    assert cfg == base  # the compose router's configuration otherwise
    assert cfg["scouting"]["multicast"]["enabled"] is False
