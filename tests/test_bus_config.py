"""Zenoh configurations from files and options: a bad one is one line naming the file
(or option) and the field, before any session opens; no router runs here."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import pytest

from pickassist.bus.session import load_config
from pickassist.bus.testing import REPO
from pickassist.cli import main
from pickassist.errors import UserError


@pytest.mark.parametrize("text, expected", [
    ('{mode: "client", connect: ["tcp/127.0.0.1:7447"]}',
     'connect must be an object {endpoints: ["tcp/127.0.0.1:7447"]}, got a list'),
    ('{mode: "client", connect: {endpoints: "tcp/127.0.0.1:7447"}}',
     'connect.endpoints must be a list of strings like ["tcp/127.0.0.1:7447"], got a string'),
    ('{connect: {endpoints: {client: ["tcp/127.0.0.1:7447", 5]}}}',
     "connect.endpoints.client must be a list of strings like [\"tcp/127.0.0.1:7447\"], got a list holding 5"),
    ('{mode: "router", listen: null}', "listen must be an object"),
    ('{mode: "client", scouting: 5}', "scouting must be an object {multicast: {enabled: false}}, got a number"),
    ('{scouting: {multicast: true}}', "scouting.multicast must be an object {enabled: false}, got true"),
])
def test_a_field_of_the_wrong_type_is_named_with_the_file(tmp_path, text, expected):
    """The fields overrides and the scouting switch go into: a list or a number there ended
    in a TypeError or an AttributeError before Zenoh saw the file."""
    path = tmp_path / "bad.json5"
    path.write_text(text)
    with pytest.raises(UserError) as e:
        load_config(path, connect="tcp/127.0.0.1:7447")
    assert str(e.value).startswith(f"Zenoh configuration {path}: ") and expected in str(e.value)


@pytest.mark.parametrize("text", ['{mode: "peer", connect: {endpoints: []}}', '{mode: "router"}', "{}"])
def test_a_peer_or_router_must_name_where_it_listens(tmp_path, text):
    """Without listen endpoints Zenoh's default listens on every interface (a standards
    audit: nothing refused it; tests and local runs use 127.0.0.1 only)."""
    path = tmp_path / "c.json5"
    path.write_text(text)
    with pytest.raises(UserError, match="must name its listen endpoints .* every network interface"):
        load_config(path)
    assert load_config(path, listen="tcp/127.0.0.1:7447")["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    path.write_text(text[:-1] + (", " if text != "{}" else "") + "listen: {endpoints: []}}")
    assert load_config(path)["listen"]["endpoints"] == []  # none: it only connects


def test_a_binary_file_is_not_a_configuration(tmp_path, capsys):
    """A recording given as --config ended in a UnicodeDecodeError traceback."""
    path = tmp_path / "run.mcap"
    path.write_bytes(b"\x89MCAP0\r\n\x00\xff")
    for argv in (["topics", "--wait", "0.1"], ["record", "-o", str(tmp_path / "out.mcap")]):
        assert main(argv + ["--config", str(path)]) == 2
        err = capsys.readouterr().err
        assert f"error: Zenoh configuration {path}: not UTF-8 text" in err and "Traceback" not in err
    assert not (tmp_path / "out.mcap").exists()


@pytest.mark.parametrize("text, expected", [
    ('{\n  mode: "client",\n  connect: {\n    endpoints:',
     "line 4, column 15: not valid JSON5 (Unexpected end of input)"),
    ('{\n  mode: "bogus",\n}', "line 2, column 9: unknown variant `bogus`, expected one of `router`, `peer`, `client`"),
    ('{\n  mode: "client", frobnicate: 3,\n}', "line 2, column 19: unknown field `frobnicate`, expected one of"),
    ('{\n  mode: "client",\n  connect: { timeout_ms: "soon" },\n}',
     'line 3, column 26: invalid type: string "soon", expected i64'),
])
def test_zenohs_and_json5s_errors_name_the_file_and_line(tmp_path, text, expected):
    """JSON5 said ``<string>:4``, and Zenoh's refusals (when the session opened, inside a
    service's run) named no file at all."""
    path = tmp_path / "bad.json5"
    path.write_text(text)
    with pytest.raises(UserError) as e:
        load_config(path)
    assert str(e.value).startswith(f"Zenoh configuration {path}: {expected}")
    assert " at /" not in str(e.value)  # no Rust source line


def test_a_session_zenoh_refuses_ends_a_service_with_one_line(capfd):
    """Zenoh refuses some things only when the session opens, inside the service's run(),
    which was outside service_main.start's handling: a UserError traceback, exit 1."""
    from pickassist.bus.runtime import Service
    from pickassist.bus.service_main import start

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        endpoint = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        cfg = load_config("router", listen=[endpoint])
        assert start("probe", lambda: Service("probe", cfg)) == 2
    err = capfd.readouterr().err
    assert err.startswith(f"probe: error: cannot open Zenoh session (listen {endpoint}): ")
    assert "Address already in use" in err and "Traceback" not in err and ".rs:" not in err


@pytest.mark.parametrize("endpoint, problem", [
    ("tcp/127.0.0.1:99999", "port 99999 outside 1..65535"),
    ("tcp/127.0.0.1:0", "port 0 outside 1..65535"),
    ("tcp/127.0.0.1:http", "port 'http' is not a number"),
    ("tcp/127.0.0.1", "tcp needs <host>:<port>"),
    ("tcp/:7447", "tcp needs <host>:<port>"),
    ("garbage", "not <protocol>/<address>"),
    ("tpc/127.0.0.1:7447", "no Zenoh link 'tpc'; the links are tcp, udp"),
])
def test_a_bad_connect_endpoint_is_refused_naming_the_option(capsys, endpoint, problem):
    """Zenoh takes these and never connects: the tools said no router was reachable, and
    ``pickassist run SERVICE --connect tcp/127.0.0.1:99999`` waited forever."""
    for argv in (["topics", "--wait", "0.1"], ["echo", "hands/right", "--wait", "0.1"]):
        assert main(argv + ["--connect", f"tcp/127.0.0.1:9,{endpoint}"]) == 2
        err = capsys.readouterr().err
        assert f"error: --connect {endpoint}: {problem}" in err and "router" not in err


def test_good_endpoints_and_where_a_bad_one_came_from(tmp_path, monkeypatch):
    for endpoint in ("tcp/127.0.0.1:7447", "tcp/[::1]:7447", "udp/localhost:7447#iface=lo",
                     "tcp/127.0.0.1:7447?prio=1-7", "unixsock-stream//tmp/zenoh.sock"):
        assert load_config("client", connect=endpoint)["connect"]["endpoints"] == [endpoint]
    assert load_config("router", listen="tcp/127.0.0.1:0")["listen"]["endpoints"] == ["tcp/127.0.0.1:0"]
    monkeypatch.setenv("PICKASSIST_ZENOH_CONNECT", "tcp/127.0.0.1:77777")
    with pytest.raises(UserError, match=r"^PICKASSIST_ZENOH_CONNECT tcp/127.0.0.1:77777: port 77777 outside"):
        load_config("client")
    path = tmp_path / "c.json5"
    path.write_text('{mode: "client", connect: {endpoints: ["tcp/127.0.0.1:65536"]}}')
    with pytest.raises(UserError, match=rf"^Zenoh configuration {path}: connect.endpoints tcp/127.0.0.1:65536: port"):
        load_config(path)


def test_a_router_links_to_the_routers_it_is_given_as_a_list_or_one_string():
    from pickassist.bus.session import router_config

    assert router_config(7447)["connect"]["endpoints"] == []
    for given in ("tcp/127.0.0.1:7448", ["tcp/127.0.0.1:7448"], ("tcp/127.0.0.1:7448",)):
        assert router_config(7447, connect=given)["connect"]["endpoints"] == ["tcp/127.0.0.1:7448"], given
    assert router_config(7447, connect="tcp/127.0.0.1:7448,tcp/127.0.0.1:7449")["connect"]["endpoints"] == [
        "tcp/127.0.0.1:7448", "tcp/127.0.0.1:7449"]


def test_the_router_process_refuses_a_bad_or_taken_port_or_a_bad_link_in_one_line():
    """``python -m pickassist.bus.router`` ended in a traceback for a bad or taken port."""
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        for args, expected in ((["--port", "99999"], "router: error: --port 99999 outside 0..65535"),
                               (["--port", str(port)], f"router: error: cannot listen on 127.0.0.1:{port}: "),
                               (["--port", "0", "--connect", "tcp/127.0.0.1"],
                                "router: error: --connect tcp/127.0.0.1: ")):
            proc = subprocess.run([sys.executable, "-m", "pickassist.bus.router", *args], cwd=REPO,
                                  env=dict(os.environ, PYTHONPATH=str(REPO)), capture_output=True, text=True,
                                  timeout=60)
            assert proc.returncode == 2 and proc.stderr.startswith(expected), proc.stderr
            assert "Traceback" not in proc.stderr and ".rs:" not in proc.stderr
