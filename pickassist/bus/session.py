"""Zenoh sessions opened from the JSON5 files in ``config/``.

DESIGN.md section 7: sessions open from ``config/*.json5``; multicast scouting is off
everywhere (this module forces it off even if a file forgets); every endpoint in local
use and in tests is on 127.0.0.1; a client waits for its router instead of exiting.

Overrides, so a test or launcher can point a service at its router without a new file:

- ``PICKASSIST_ZENOH_CONFIG``: configuration name (``client``, ``router``, ``compose``) or path;
- ``PICKASSIST_ZENOH_CONNECT``: comma-separated connect endpoints (e.g. ``tcp/127.0.0.1:7448``);
- ``PICKASSIST_ZENOH_CREDENTIALS``: a credentials file (``user:password``) the client
  authenticates to an access-controlled router with (:mod:`pickassist.bus.access`).

A configuration is checked where it is loaded (:func:`load_config`), by this module and by
Zenoh's own parser: a mistake is one :class:`~pickassist.errors.UserError` naming the file
(line and column where known) or the option, before any session opens.

Sessions are opened lazily, by the process that uses them, after any fork.
"""

from __future__ import annotations

import copy
import json
import os
import re
import socket
import threading
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import json5
import zenoh

from pickassist.bus import access
from pickassist.errors import UserError
from pickassist.paths import read_text

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
ENV_CONFIG = "PICKASSIST_ZENOH_CONFIG"
ENV_CONNECT = "PICKASSIST_ZENOH_CONNECT"
DEFAULT_PORT = 7447


def config_path(name: str | os.PathLike) -> Path:
    """Path of a configuration: a name in ``config/`` (``client`` -> ``config/client.json5``) or a path."""
    p = Path(name)
    if p.suffix in (".json5", ".json") or p.exists():
        return p
    return CONFIG_DIR / f"{name}.json5"


_JSON5_AT = re.compile(r"<string>:(\d+) (.*) at column (\d+)$")
_RUST_SOURCE = re.compile(r" at /[^\s\]]+\.rs:\d+\.?")
_ZENOH_AT = re.compile(r"location: Some\(Location \{ line: (\d+), column: (\d+) \}\)")

#: The objects this module reads or sets fields in, with what belongs there.
_OBJECTS = {
    "connect": '{endpoints: ["tcp/127.0.0.1:7447"]}',
    "listen": '{endpoints: ["tcp/127.0.0.1:7447"]}',
    "scouting": "{multicast: {enabled: false}}",
    "scouting/multicast": "{enabled: false}",
}


def _kind(value: Any) -> str:
    """What a JSON value is, for a message."""
    if isinstance(value, bool):
        return "true" if value else "false"
    names = {dict: "an object", list: "a list", str: "a string", int: "a number", float: "a number"}
    return names.get(type(value), "null" if value is None else type(value).__name__)


def _check_shape(cfg: dict, where: str) -> None:
    """UserError naming ``where`` and the field if one this module reads or sets (the
    endpoints, where the overrides go, multicast scouting) has the wrong type: Zenoh would
    say so too, but :func:`_set` and :func:`endpoints` fail on it first (``connect: [...]``
    ended in a TypeError, ``scouting: 5`` in an AttributeError); or if an endpoint is bad
    (:func:`check_endpoint`)."""
    for path, example in _OBJECTS.items():
        parent, _, field = path.rpartition("/")
        node = cfg.get(parent, {}) if parent else cfg
        if field in node and not isinstance(node[field], dict):
            raise UserError(f"{where}: {path.replace('/', '.')} must be an object {example}, "
                            f"got {_kind(node[field])}")
    for which in ("connect", "listen"):
        eps = cfg.get(which, {}).get("endpoints", [])
        # a list, or the per-mode form {router: [...], peer: [...], client: [...]}
        for mode, listed in (eps.items() if isinstance(eps, dict) else [(None, eps)]):
            field = f"{which}.endpoints" + (f".{mode}" if mode else "")
            others = [e for e in listed if not isinstance(e, str)] if isinstance(listed, list) else None
            if others is None or others:
                got = _kind(listed) if others is None else f"a list holding {json.dumps(others[0])}"
                raise UserError(f'{where}: {field} must be a list of strings like ["tcp/127.0.0.1:7447"], '
                                f"got {got}")
            for endpoint in listed:
                check_endpoint(endpoint, f"{where}: {field}", listen=which == "listen")


#: Zenoh's link protocols (zenoh-link's ALL_SUPPORTED_LINKS): Zenoh takes an endpoint on
#: any other one too, and then never connects.
LINK_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")
_IP_LINKS = ("tcp", "udp", "tls", "quic", "ws")


def check_endpoint(endpoint: str, where: str, *, listen: bool = False) -> str:
    """``endpoint`` if it is ``<protocol>/<address>`` on a link Zenoh has, with a host and a
    port in range on the IP links; else UserError naming ``where`` and the endpoint.

    Zenoh takes ``tcp/127.0.0.1:99999`` or ``tcp/127.0.0.1`` and then never connects: the
    tools said no router was reachable, a service waited forever.

    Parameters
    ----------
    endpoint : str
        E.g. ``tcp/127.0.0.1:7447`` (``?metadata`` and ``#config`` after it are Zenoh's).
    where : str
        What gave it, for the message: ``--connect``, or a file and its field.
    listen : bool
        An endpoint to listen on, where port 0 (any free port) is allowed.
    """
    locator = endpoint.split("#", 1)[0].split("?", 1)[0]
    protocol, _, address = locator.partition("/")
    lowest = 0 if listen else 1
    host, colon, port = address.rpartition(":")
    if not protocol or not address:
        problem = "not <protocol>/<address>"
    elif protocol not in LINK_PROTOCOLS:
        problem = f"no Zenoh link {protocol!r}; the links are {', '.join(LINK_PROTOCOLS)}"
    elif protocol not in _IP_LINKS:
        return endpoint
    elif not colon or not host.strip("[]"):
        problem = f"{protocol} needs <host>:<port>"
    elif not port.isdigit():
        problem = f"port {port!r} is not a number"
    elif not lowest <= int(port) <= 65535:
        problem = f"port {port} outside {lowest}..65535"
    else:
        return endpoint
    raise UserError(f"{where} {endpoint}: {problem} (e.g. tcp/127.0.0.1:{DEFAULT_PORT})")


def _endpoint_list(endpoints: list[str] | str, where: str, *, listen: bool = False) -> list[str]:
    """Override endpoints (a list or comma-separated), each checked."""
    if isinstance(endpoints, str):
        endpoints = [e.strip() for e in endpoints.split(",") if e.strip()]
    return [check_endpoint(e, where, listen=listen) for e in endpoints]


def _set(cfg: dict, path: str, value: Any) -> None:
    parts = path.split("/")
    node = cfg
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value


def load_config(name: str | os.PathLike | dict | None = None, *, connect: list[str] | str | None = None,
                listen: list[str] | str | None = None, mode: str | None = None) -> dict:
    """A Zenoh configuration as a dict, from ``config/`` plus overrides.

    Parameters
    ----------
    name : str, path or dict, optional
        Configuration name or file (default: ``$PICKASSIST_ZENOH_CONFIG`` or ``client``);
        a dict is taken as the configuration itself (copied).
    connect, listen : list of str or comma-separated str, optional
        Replace the connect / listen endpoints (default connect: ``$PICKASSIST_ZENOH_CONNECT``
        when set, for clients and peers); each is checked (:func:`check_endpoint`), a bad
        connect endpoint named as ``--connect``'s.
    mode : str, optional
        Replace the mode (``client``, ``peer``, ``router``).

    Raises
    ------
    UserError
        The file is missing, not valid JSON5, has a field this module reads or sets of the
        wrong type, or is refused by Zenoh; the message names the file, and the line and
        column where known.
    """
    if isinstance(name, dict):
        cfg = copy.deepcopy(name)
        where = "Zenoh configuration"
    else:
        path = config_path(name or os.environ.get(ENV_CONFIG) or "client")
        where = f"Zenoh configuration {path}"
        try:
            text = read_text(path, where)
        except FileNotFoundError:
            raise UserError(f"{where} not found (configurations live in {CONFIG_DIR})") from None
        try:
            cfg = json5.loads(text)
        except ValueError as exc:
            raise UserError(f"{where}: {json5_reason(exc)}") from None
        if not isinstance(cfg, dict):
            raise UserError(f"{where}: top level must be an object")
    _check_shape(cfg, where)
    if mode:
        cfg["mode"] = mode
    connect_from = "--connect"
    if connect is None and cfg.get("mode", "peer") != "router" and os.environ.get(ENV_CONNECT):
        connect, connect_from = os.environ[ENV_CONNECT], ENV_CONNECT
    if connect is not None:
        _set(cfg, "connect/endpoints", _endpoint_list(connect, connect_from))
    if listen is not None:
        _set(cfg, "listen/endpoints", _endpoint_list(listen, "listen endpoint", listen=True))
    mode = cfg.get("mode", "peer")  # (Zenoh's default)
    if mode in ("peer", "router") and "endpoints" not in cfg.get("listen", {}):
        # Zenoh's default would listen on every interface (tcp/[::]:7447 for a router)
        raise UserError(f'{where}: a {mode} must name its listen endpoints (listen: {{endpoints: '
                        f'["tcp/127.0.0.1:{DEFAULT_PORT}"]}}, or [] for none); without them Zenoh '
                        f"listens on every network interface")
    if cfg.get("mode", "peer") != "router" and os.environ.get(access.CREDENTIALS_ENV):
        path = os.environ[access.CREDENTIALS_ENV]
        user, password = access.read_credentials(path, f"{access.CREDENTIALS_ENV} {path}")
        _set(cfg, "transport/auth/usrpwd", {"user": user, "password": password})
    # Never scout the LAN, whatever a file says.
    _set(cfg, "scouting/multicast/enabled", False)
    _check_with_zenoh(cfg, where, None if isinstance(name, dict) else path)
    return cfg


def json5_reason(exc: ValueError) -> str:
    """json5's error as the line and column of the file (json5 names the text ``<string>``:
    ``<string>:1 Unexpected "h" at column 1``)."""
    at = _JSON5_AT.match(str(exc))
    return f"line {at[1]}, column {at[3]}: not valid JSON5 ({at[2]})" if at else str(exc)


def public_config(cfg: dict) -> dict:
    """A copy of a configuration fit to be written down (a recording's metadata, a log):
    the password of ``transport/auth/usrpwd`` left out."""
    out = copy.deepcopy(cfg)
    usrpwd = out.get("transport", {}).get("auth", {}).get("usrpwd")
    if isinstance(usrpwd, dict) and "password" in usrpwd:
        usrpwd["password"] = "(not recorded)"
    return out


def zenoh_reason(exc: BaseException) -> str:
    """What a Zenoh error says, without where in Zenoh's Rust source it was raised."""
    return _RUST_SOURCE.sub("", str(exc))


def router_refused(port: int, exc: BaseException) -> str:
    """The message for a router that cannot listen on ``port`` (``pickassist up`` and the
    router process say the same)."""
    return (f"cannot listen on 127.0.0.1:{port}: {zenoh_reason(exc)}; "
            "is another cell or router running? choose another --port")


def _check_with_zenoh(cfg: dict, where: str, path: Path | None) -> None:
    """Zenoh's own check of the whole configuration where it is loaded: an unknown field or
    a bad value is refused naming ``where`` (and the line and column Zenoh finds it at in
    ``path``), not when a service opens its session, with the file long forgotten."""
    try:
        zenoh.Config.from_json5(json.dumps(cfg))
    except zenoh.ZError as exc:
        at = ""
        if path is not None:
            try:  # only Zenoh's reading of the file itself tells where in it
                zenoh.Config.from_file(str(path))
            except zenoh.ZError as in_file:
                found = _ZENOH_AT.search(str(in_file))
                at = f": line {found[1]}, column {found[2]}" if found else ""
        raise UserError(f"{where}{at}: {zenoh_reason(exc)}") from None


def to_zenoh(cfg: dict) -> zenoh.Config:
    """A :class:`zenoh.Config` from a configuration dict."""
    try:
        return zenoh.Config.from_json5(json.dumps(cfg))
    except Exception as exc:  # zenoh.ZError on an unknown or badly typed field
        raise UserError(f"bad Zenoh configuration: {zenoh_reason(exc)}") from None


def endpoints(cfg: dict, which: str = "connect") -> list[str]:
    """The connect or listen endpoints of a configuration dict."""
    ep = cfg.get(which, {}).get("endpoints", [])
    if isinstance(ep, dict):  # per-mode form {router: [...], peer: [...], client: [...]}
        ep = ep.get(cfg.get("mode", "peer"), [])
    return list(ep)


WAIT_NOTICE_S = 5.0
"""A client waiting this long for its router says so (``on_wait`` of :func:`open_session`):
a service's log said only "opening Zenoh session", the same as a hang."""
WAIT_REPEAT_S = 20.0
"""And again this often while it waits."""


def open_session(cfg: dict, *, stop: threading.Event | None = None, wait_s: float | None = None,
                 on_wait: Callable[[float], Any] | None = None) -> zenoh.Session | None:
    """Open a Zenoh session.

    Parameters
    ----------
    cfg : dict
        Configuration (see :func:`load_config`).
    stop : threading.Event, optional
        (or anything with ``is_set()``) While a client waits for its router, setting this
        gives up: the function returns
        ``None``.  The wait itself happens in a helper thread so the caller's thread stays
        responsive to SIGINT / SIGTERM.
    wait_s : float, optional
        For command-line tools: wait at most this long for the router, then raise
        UserError naming the endpoints (instead of waiting forever as services do).
    on_wait : callable, optional
        Without ``wait_s``: called with the seconds waited so far once the session has not
        opened after :data:`WAIT_NOTICE_S`, then every :data:`WAIT_REPEAT_S` (to say that
        it waits for its router).
    """
    if wait_s is not None:
        cfg = copy.deepcopy(cfg)
        if cfg.get("mode") == "client" or (cfg.get("mode") == "peer" and endpoints(cfg)):
            _set(cfg, "connect/timeout_ms", int(wait_s * 1000))
            _set(cfg, "connect/exit_on_failure", True)
        try:
            return zenoh.open(to_zenoh(cfg))
        except zenoh.ZError as exc:
            raise UserError(f"no Zenoh router reachable at {', '.join(endpoints(cfg)) or '(none)'} "
                            f"within {wait_s:g} s ({zenoh_reason(exc)}){credentials_hint()}") from None
    zcfg = to_zenoh(cfg)
    result: dict[str, Any] = {}
    done = threading.Event()

    def _open() -> None:
        try:
            result["session"] = zenoh.open(zcfg)
        except BaseException as exc:  # noqa: BLE001 - handed to the caller's thread
            result["error"] = exc
        finally:
            done.set()

    threading.Thread(target=_open, name="zenoh-open", daemon=True).start()
    started, next_notice = time.monotonic(), WAIT_NOTICE_S
    while not done.wait(0.05):
        if stop is not None and stop.is_set():
            return None  # the helper thread is abandoned; it dies with the process
        waited = time.monotonic() - started
        if on_wait is not None and waited >= next_notice:
            on_wait(waited)
            next_notice += WAIT_REPEAT_S
    if "error" in result:
        links = "; ".join(f"{which} {', '.join(endpoints(cfg, which))}" for which in ("connect", "listen")
                          if endpoints(cfg, which))
        raise UserError(f"cannot open Zenoh session ({links}): {zenoh_reason(result['error'])}")
    return result["session"]


def credentials_hint() -> str:
    """What to add to "no router reachable": an access-controlled router refuses a client
    without valid credentials exactly as an absent one does."""
    given = os.environ.get(access.CREDENTIALS_ENV)
    if given:
        return (f"; or it refused the credentials of {access.CREDENTIALS_ENV}={given}, or it runs without "
                f"access control and refuses every credential: then unset {access.CREDENTIALS_ENV}")
    return (f"; or it runs with access control and wants credentials: set {access.CREDENTIALS_ENV} "
            "to a credentials file of its directory (observer.credentials for the tools)")


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` right now (for a test router)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def router_config(port: int = DEFAULT_PORT, host: str = "127.0.0.1", connect: Sequence[str] | str = (),
                  access_dir: str | os.PathLike | None = None, namespace: str | None = None) -> dict:
    """``config/router.json5`` listening on ``tcp/<host>:<port>``, linked to the routers at
    ``connect`` (another host's: each router then routes between its own clients and the
    other's, and the services on both see each other's liveliness tokens).

    With ``access_dir``, access control (:mod:`pickassist.bus.access`): the router admits
    only the users of that credentials directory (made there if it has none yet), with
    the rules of their roles for the keys of ``namespace``.  Not with ``connect``: a user
    name authenticates the router's clients to it, not the router to the one it links to,
    whose traffic it would then deny (two linked routers passed nothing either way);
    routers that check each other need TLS certificates (``cert_common_names``)."""
    cfg = load_config("router", listen=[f"tcp/{host}:{port}"], connect=connect or None)
    if access_dir is not None:
        if endpoints(cfg, "connect"):
            raise UserError("access control on a router linked to others (--connect) is not supported: "
                            "linked routers would have to authenticate each other with TLS certificates")
        d = access.write_credentials(access_dir)
        cfg = with_access_control(cfg, (d / access.DICTIONARY_FILE).resolve(), namespace)
    return cfg


def with_access_control(cfg: dict, dictionary_file: str | os.PathLike, namespace: str | None = None) -> dict:
    """A copy of the router configuration ``cfg`` with access control
    (:mod:`pickassist.bus.access`): user-password authentication against
    ``dictionary_file`` (the router's, :data:`~pickassist.bus.access.DICTIONARY_FILE`) and
    the rules of every role for the keys of ``namespace``."""
    cfg = copy.deepcopy(cfg)
    _set(cfg, "transport/auth/usrpwd", {"dictionary_file": str(dictionary_file)})
    cfg["access_control"] = access.access_control(namespace)
    return cfg


def client_config(port: int = DEFAULT_PORT, host: str = "127.0.0.1", name: str = "client") -> dict:
    """``config/client.json5`` connecting to ``tcp/<host>:<port>``."""
    return load_config(name, connect=[f"tcp/{host}:{port}"])


def open_router(port: int = DEFAULT_PORT, connect: Sequence[str] | str = (),
                access_dir: str | os.PathLike | None = None, namespace: str | None = None) -> zenoh.Session:
    """Run a Zenoh router inside this process (the local launcher's way), linked to the
    routers at ``connect``, with access control from ``access_dir`` if given
    (:func:`router_config`); close() stops it."""
    return zenoh.open(to_zenoh(router_config(port, connect=connect, access_dir=access_dir, namespace=namespace)))


def wait_for_port(port: int, host: str = "127.0.0.1", timeout_s: float = 10.0) -> bool:
    """True once something accepts TCP connections on host:port (False after timeout)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(0.2)
            if s.connect_ex((host, port)) == 0:
                return True
        time.sleep(0.05)
    return False
