"""Access control on the bus (pickassist.bus.access): each process held to its role.

The integration tests run a router in this process on 127.0.0.1 with the cell's access
control, and clients that authenticate as one role each."""

from __future__ import annotations

import io
import json
import os
import re
import stat
import time

import pytest
import zenoh

from pickassist.bus import access, compose_access, keys
from pickassist.bus.runtime import Service
from pickassist.bus.session import (client_config, config_path, free_port, load_config, open_router, open_session,
                                    router_config, to_zenoh)
from pickassist.bus.testing import wait_until
from pickassist.cell import CELL_SERVICES, CellOptions
from pickassist.cli import main
from pickassist.errors import UserError
from pickassist.launcher import Launcher
from pickassist.recording.reader import metadata, summary


def test_every_cell_service_has_a_role_of_known_message_types():
    assert set(CELL_SERVICES) <= set(access.ROLES)
    for name, role in access.ROLES.items():
        for t in role.publishes + role.subscribes:
            assert t == access.EVERY_KEY or t in keys.MESSAGE_TYPES, (name, t)
    # DESIGN section 2: one producer per key, and no service reads the ground truth
    producers = {}
    for name, role in access.ROLES.items():
        for t in role.publishes:
            if t != access.EVERY_KEY:
                producers.setdefault(t, []).append(name)
    assert all(len(p) == 1 for p in producers.values()), producers
    readers = [n for n, r in access.ROLES.items() if "sim_truth" in r.subscribes]
    assert readers == []


def test_the_routers_configuration_is_zenohs_and_denies_by_default(tmp_path):
    cfg = router_config(free_port(), access_dir=tmp_path / "creds", namespace="site/cell1")
    acl = cfg["access_control"]
    assert acl["enabled"] and acl["default_permission"] == "deny"
    zenoh.Config.from_json5(json.dumps(cfg))  # Zenoh's own parser takes it
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["tracker/put"]["key_exprs"] == ["site/cell1/hands/*", "site/cell1/diag/tracker"]
    assert rules["predictor/receive"]["key_exprs"] == ["site/cell1/hands/*", "site/cell1/env/obstacle"]
    assert {p["subjects"][0] for p in acl["policies"]} == set(access.ROLES)
    assert cfg["transport"]["auth"]["usrpwd"]["dictionary_file"].endswith("creds/router.dictionary")
    with pytest.raises(UserError, match="linked to others .--connect. is not supported"):
        router_config(free_port(), connect="tcp/127.0.0.1:9", access_dir=tmp_path / "creds")


def test_credentials_are_private_kept_across_calls_and_checked(tmp_path):
    (tmp_path / "creds").mkdir(mode=0o755)
    (tmp_path / "creds" / "router.dictionary").write_text("old\n")
    os.chmod(tmp_path / "creds" / "router.dictionary", 0o644)
    d = access.write_credentials(tmp_path / "creds")  # a directory that was there: made private
    assert stat.S_IMODE(os.stat(d).st_mode) == 0o700
    assert stat.S_IMODE(os.stat(d / access.DICTIONARY_FILE).st_mode) == 0o600
    first = access.read_credentials(d / "tracker.credentials")
    assert first[0] == "tracker" and len(first[1]) >= 24
    assert stat.S_IMODE(os.stat(d / "tracker.credentials").st_mode) == 0o600
    access.write_credentials(d)  # a second host's router from the same files: same passwords
    assert access.read_credentials(d / "tracker.credentials") == first
    lines = (d / access.DICTIONARY_FILE).read_text().split()
    assert f"tracker:{first[1]}" in lines and len(lines) == len(access.ROLES)
    (tmp_path / "bad").write_text("no colon here\n")
    with pytest.raises(UserError, match="bad: not one line of user:password"):
        access.read_credentials(tmp_path / "bad")
    with pytest.raises(UserError, match="missing.credentials: no such file"):
        access.read_credentials(tmp_path / "missing.credentials")


def test_a_service_is_held_to_its_role_when_it_declares():
    tracker = Service("tracker")
    tracker.publisher("hand_observation", side="right")
    tracker.subscribe("camera_frame", lambda m, k: None, name="hand")
    with pytest.raises(UserError, match="service tracker publishes robot_plan .plan/robot., which its access role"):
        tracker.publisher("robot_plan")
    with pytest.raises(UserError, match="service tracker subscribes to sim_truth"):
        tracker.subscribe("sim_truth", lambda m, k: None)
    with pytest.raises(UserError, match="subscribes to camera/hand/rgbd"):
        tracker.subscribe("camera/hand/rgbd", lambda m, k: None)  # a raw key: only the all-seeing roles
    Service("recorder").subscribe("**", lambda p, k, t: None, raw=True)
    Service("some-test-tool").publisher("robot_plan")  # no role: not checked


COMPOSE_ROUTER = ("compose.access.yaml",)
"""A ``secured`` parameter (not a namespace): the router of config/compose-router-access.json5."""


@pytest.fixture(params=[None])
def secured(request, tmp_path, monkeypatch):
    """A router with the cell's access control (for the namespace ``request.param``), and a
    maker of sessions by role."""
    port = free_port()
    creds = tmp_path / "creds"
    if request.param == COMPOSE_ROUTER:
        # the committed file compose.access.yaml gives the router container, on 127.0.0.1 and
        # with this test's dictionary in place of the secret
        cfg = load_config(config_path(compose_access.ACCESS_CONFIG), listen=[f"tcp/127.0.0.1:{port}"])
        dictionary = access.write_credentials(creds) / access.DICTIONARY_FILE
        cfg["transport"]["auth"]["usrpwd"]["dictionary_file"] = str(dictionary)
        router = zenoh.open(to_zenoh(cfg))
    else:
        router = open_router(port, access_dir=creds, namespace=request.param)
    sessions = []

    def as_role(role, password=None):
        if role is None:
            monkeypatch.delenv(access.CREDENTIALS_ENV, raising=False)
        else:
            path = creds / f"{role}.credentials"
            if password is not None:
                path = creds.parent / f"{role}-wrong"
                path.write_text(f"{role}:{password}\n")
            monkeypatch.setenv(access.CREDENTIALS_ENV, str(path))
        s = open_session(client_config(port), wait_s=2.0)
        sessions.append(s)
        return s

    yield router, as_role
    for s in sessions:
        s.close()
    router.close()


def _received(session, key_expr):
    got = []
    session.declare_subscriber(key_expr, lambda s: got.append((str(s.key_expr), s.payload.to_bytes())))
    return got


@pytest.mark.parametrize("secured", [None, pytest.param(COMPOSE_ROUTER, id="compose-router")], indirect=True)
def test_each_role_puts_and_receives_only_its_keys(secured):
    _, as_role = secured
    tracker, world = as_role("tracker"), as_role("world")
    predictor, executor, recorder = as_role("predictor"), as_role("executor"), as_role("recorder")
    to_predictor, truth_to_predictor = _received(predictor, "hands/*"), _received(predictor, "sim/truth")
    # (the predictor's sim/truth subscription is refused: only the recorder's ``**`` asks for it)
    to_executor, to_recorder = _received(executor, "plan/robot"), _received(recorder, "**")
    forged = tracker.declare_publisher("plan/robot")  # the tracker is not the predictor
    hands = tracker.declare_publisher("hands/right")
    plans = predictor.declare_publisher("plan/robot")
    truth = world.declare_publisher("sim/truth")
    # (the subscriptions reach the publishers through the router: send until they have)
    assert wait_until(lambda: forged.put(b"forged") or truth.put(b"truth") or hands.put(b"hand")
                      or plans.put(b"plan") or (to_predictor and to_executor and
                                                (b"truth" in {p for _, p in to_recorder})), timeout_s=10.0)
    time.sleep(0.3)  # anything denied that was on its way has arrived by now
    assert {p for _, p in to_predictor} == {b"hand"}
    assert {p for _, p in to_executor} == {b"plan"}  # never the tracker's
    assert truth_to_predictor == []  # the ground truth reaches no service
    assert {p for _, p in to_recorder} == {b"hand", b"plan", b"truth"}


def test_liveliness_tokens_only_under_a_services_own_name(secured):
    router, as_role = secured
    tracker = as_role("tracker")
    mine = tracker.liveliness().declare_token(keys.alive_key("tracker"))
    forged = tracker.liveliness().declare_token(keys.alive_key("executor"))
    observer = as_role("observer")

    def tokens(session):
        return {str(r.ok.key_expr) for r in session.liveliness().get("**", timeout=1.0) if r.ok}

    assert wait_until(lambda: keys.alive_key("tracker") in tokens(observer), timeout_s=5.0)
    assert keys.alive_key("executor") not in tokens(observer)
    assert keys.alive_key("executor") not in tokens(router)  # (the launcher's view)
    mine.undeclare()
    forged.undeclare()


@pytest.mark.parametrize("secured", ["cell1"], indirect=True)
def test_in_a_namespace_the_tools_see_every_token_and_query_every_status(secured):
    _, as_role = secured
    tracker = as_role("tracker")
    token = tracker.liveliness().declare_token(keys.alive_key("tracker", "cell1"))  # (kept: dropped, undeclared)
    status = tracker.declare_queryable(keys.status_key("tracker", "cell1"),  # (as Service replies: on its own key)
                                       lambda q: q.reply(keys.status_key("tracker", "cell1"), b"ok"))
    hands = tracker.declare_publisher("cell1/hands/right")
    observer = as_role("observer")
    seen = _received(observer, keys.data_wildcard("cell1"))
    assert wait_until(lambda: hands.put(b"1") or seen, timeout_s=5.0)  # what `pickassist echo/hz` see
    def tokens():  # what `pickassist topics` asks
        return {str(r.ok.key_expr) for r in observer.liveliness().get("**", timeout=1.0) if r.ok}

    assert wait_until(lambda: keys.alive_key("tracker", "cell1") in tokens(), timeout_s=5.0)
    replies = [r.ok.payload.to_bytes() for r in observer.get("cell1/pickassist/status/*", timeout=2.0) if r.ok]
    assert replies == [b"ok"]
    token.undeclare()
    status.undeclare()


def test_without_valid_credentials_no_session_opens(secured):
    _, as_role = secured
    with pytest.raises(UserError, match="no Zenoh router reachable .* wants credentials"):
        as_role(None)
    with pytest.raises(UserError, match="refused the credentials"):
        as_role("tracker", password="guessed")


def test_the_launcher_runs_its_services_under_their_roles(tmp_path, monkeypatch):
    out = io.StringIO()
    monkeypatch.chdir(tmp_path)  # a directory given relative to here (the services run in the repository)
    creds = access.write_credentials("creds").resolve()
    launcher = Launcher(["recorder"], CellOptions(runs_dir=str(tmp_path / "runs")), port=0, out=out,
                        access_dir="creds", realtime={})
    launcher.start()
    try:
        ok, _, seen = launcher.wait_alive(timeout_s=15.0)
        assert ok, (seen, out.getvalue()[-2000:])
        assert f"{access.CREDENTIALS_ENV}={creds / 'observer.credentials'}" in out.getvalue()
    finally:
        launcher.stop()
    assert launcher.children[0].exit_codes[-1] == 0, out.getvalue()[-2000:]


def test_access_control_options_refuse_what_is_not_a_credentials_directory(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    assert main(["up", "--services", "recorder", "--port", "0", "--duration", "1",
                 "--access-control", str(tmp_path / "file")]) == 2
    assert "--access-control" in capsys.readouterr().err
    assert main(["run", "recorder", "--connect", "tcp/127.0.0.1:9", "--access-control", str(tmp_path)]) == 2
    assert "recorder.credentials: no such file" in capsys.readouterr().err


def test_the_whole_cell_does_a_covering_under_access_control(tmp_path, capsys):
    """Every service held to its role, end to end: the world's frames reach the perception
    services, the predictor's plans the executor, and the recorder records it all."""
    out = tmp_path / "sc"
    assert main(["scenario", "OCWC", "--access-control", "--out", str(out)]) == 0, capsys.readouterr().out[-3000:]
    assert "replacing the earlier run" not in capsys.readouterr().out  # (there was none)
    report = json.loads((out / "OCWC-s0" / "report.json").read_text())
    assert report["success"] and report["access_control"]
    assert report["recognised"] is not None and report["proactivity"] is not None
    recorded = {c["key"] for c in summary(out / "OCWC-s0" / "run.mcap")["channels"]}
    # every key reached the recorder, asked for by it alone or not
    assert {"sim/truth", "task/status", "predict/human", "plan/robot", "robot/state", "hands/right"} <= recorded
    assert any(k.startswith("diag/") for k in recorded), recorded
    meta = metadata(out / "OCWC-s0" / "run.mcap")["pickassist.run"]
    usrpwd = json.loads(meta["zenoh_config"])["transport"]["auth"]["usrpwd"]
    assert usrpwd == {"user": "recorder", "password": "(not recorded)"}  # no password in a recording
    log = (out / "OCWC-s0" / "cell.log").read_text()
    assert "access control on" in log
    received = {m[2]: json.loads(m[3])["received"] for m in re.finditer(r"\[(\w+)\] .* \[(\w+)\] stopped: (\{.*\})", log)}
    assert set(received) == set(CELL_SERVICES) and all(received.values()), received  # each got its inputs


def test_access_commands_write_the_credentials_and_the_compose_routers_configuration(tmp_path, capsys):
    secrets_dir = tmp_path / "secrets"
    assert main(["access", "credentials", str(secrets_dir)]) == 0
    out = capsys.readouterr().out
    user, password = access.read_credentials(secrets_dir / "tracker.credentials")
    assert user == "tracker" and password not in out  # (the passwords stay in the files)
    assert stat.S_IMODE(os.stat(secrets_dir).st_mode) == 0o700
    assert {p.name for p in secrets_dir.iterdir()} == \
        {f"{r}.credentials" for r in access.ROLES} | {access.DICTIONARY_FILE}
    assert main(["access", "credentials", str(secrets_dir)]) == 0  # again: the same passwords
    assert access.read_credentials(secrets_dir / "tracker.credentials") == (user, password)
    (tmp_path / "a-file").write_text("x")
    assert main(["access", "credentials", str(tmp_path / "a-file")]) == 2
    assert "access credentials" in capsys.readouterr().err and (tmp_path / "a-file").read_text() == "x"

    made = tmp_path / "router.json5"
    assert main(["access", "compose-config", "-o", str(made)]) == 0
    assert made.read_text() == config_path(compose_access.ACCESS_CONFIG).read_text()
    assert main(["access", "compose-config", "-o", str(made), "--namespace", "cell1"]) == 0
    rules = {r["id"]: r for r in load_config(made)["access_control"]["rules"]}
    assert rules["predictor/receive"]["key_exprs"] == ["cell1/hands/*", "cell1/env/obstacle"]
    assert main(["access", "compose-config", "-o", str(tmp_path)]) == 2  # a folder
    assert "is a folder" in capsys.readouterr().err
