"""Who may publish and receive what on the cell's bus: Zenoh access control per process.

DESIGN.md section 2 gives every key one producer, and ``sim/truth`` is ground truth for
evaluation that no service may read.  With access control on (``pickassist up
--access-control``, ``python -m pickassist.bus.router --access-control DIR``) the router
holds that table and enforces it: each process authenticates with its own user name and
password (Zenoh's ``transport/auth/usrpwd``), and the router's ``access_control`` rules,
made here from :data:`ROLES`, let it put only the keys it produces and receive only the
keys it consumes; everything else is denied (``default_permission: "deny"``).  A tracker
that publishes ``plan/robot`` reaches no one; a predictor that subscribes to
``sim/truth`` receives nothing; a process without a valid password does not connect.

:data:`ROLES` is also what the services are held to when they declare their publishers
and subscriptions (:func:`check_publish`, :func:`check_subscribe`, called by
:class:`~pickassist.bus.runtime.Service`), so the table cannot drift from the code: a
service that starts using a key its role does not list fails at start-up, naming both.

The rules follow Zenoh 1.x's ACL configuration (https://zenoh.io/docs/manual/access-control):
``ingress`` is what a process sends the router (its puts and declarations), ``egress``
what the router sends it (the samples of its subscriptions, the queries to its
queryables).  Pure: no Zenoh here; :mod:`pickassist.bus.session` puts the result into
the router's and the clients' configurations.
"""

from __future__ import annotations

import os
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

from pickassist.bus import keys
from pickassist.errors import UserError

__all__ = ["Role", "ROLES", "EVERY_KEY", "access_control", "check_publish", "check_subscribe",
           "write_credentials", "read_credentials", "CREDENTIALS_ENV"]

EVERY_KEY = "**"
"""A role's ``subscribes`` holding this receives every key (the recorder, the tools)."""

CREDENTIALS_ENV = "PICKASSIST_ZENOH_CREDENTIALS"
"""A client session's credentials file (one line, ``user:password``; written by
:func:`write_credentials`): :func:`pickassist.bus.session.load_config` puts it into the
session's ``transport/auth/usrpwd``."""

DICTIONARY_FILE = "router.dictionary"
"""The router's user-password dictionary (Zenoh's ``dictionary_file``) in a credentials
directory, beside one ``<role>.credentials`` file per role."""


@dataclass(frozen=True)
class Role:
    """What one process may do on the bus.

    Attributes
    ----------
    publishes : tuple of str
        Message types (:data:`pickassist.bus.keys.MESSAGE_TYPES`) it may put, every stream
        of each (``hands/*``); ``(EVERY_KEY,)``: any key (replaying a recording).
    subscribes : tuple of str
        Message types it may subscribe to and receive; ``(EVERY_KEY,)``: every key.
    service : bool
        A :class:`~pickassist.bus.runtime.Service`: it also puts ``diag/<its name>``,
        declares its liveliness tokens (``pickassist/alive/<name>``,
        ``pickassist/pub/<name>/**``) and its status queryable.
    observes : bool
        It may subscribe to and query every liveliness token and query every service's
        status (``pickassist topics``, ``echo``, ``hz``).
    """

    publishes: tuple[str, ...] = ()
    subscribes: tuple[str, ...] = ()
    service: bool = True
    observes: bool = False


#: The cell's processes (``pickassist.cell.CELL_SERVICES``) and the tools, by user name.
ROLES: dict[str, Role] = {
    "world": Role(publishes=("camera_frame", "sim_truth"), subscribes=("robot_state",)),
    "tracker": Role(publishes=("hand_observation",), subscribes=("camera_frame",)),
    "obstacle": Role(publishes=("obstacle",), subscribes=("camera_frame", "robot_state")),
    "grasp": Role(publishes=("grasp_set",),
                  subscribes=("task_intent", "hand_observation", "robot_state", "camera_frame")),
    "predictor": Role(publishes=("task_intent", "human_prediction", "robot_plan"),
                      subscribes=("hand_observation", "obstacle")),
    "executor": Role(publishes=("robot_state", "task_status"),
                     subscribes=("task_intent", "robot_plan", "grasp_set", "obstacle", "hand_observation")),
    "recorder": Role(subscribes=(EVERY_KEY,)),
    # pickassist topics / echo / hz: look, never touch
    "observer": Role(subscribes=(EVERY_KEY,), service=False, observes=True),
    # pickassist replay: republishes a recording's keys, whatever they are
    "replay": Role(publishes=(EVERY_KEY,), service=False),
}

def _type_keys(types, namespace: str) -> list[str]:
    """Key expressions of every stream of each message type (or every key)."""
    if EVERY_KEY in types:
        return [keys.with_namespace(EVERY_KEY, namespace)]
    return [keys.with_namespace(keys.message_type(t).wildcard(), namespace) for t in types]


def _rule(rid: str, messages: list[str], flow: str, key_exprs: list[str]) -> dict:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": key_exprs}


def _rules_of(name: str, role: Role, namespace: str) -> list[dict]:
    """The allow rules of one role (the router denies everything else)."""
    rules = []
    every = keys.data_wildcard(namespace)
    statuses = keys.with_namespace(keys.STATUS_PATTERN.format(service="*"), namespace)
    puts = _type_keys(role.publishes, namespace) if role.publishes else []
    if role.service:
        puts.append(keys.key_for("diagnostic", namespace, service=name))
        rules += [_rule(f"{name}/tokens", ["liveliness_token"], "ingress",
                        [keys.alive_key(name, namespace),
                         keys.with_namespace(keys.PUBLISHER_PATTERN.format(service=name, key="**"), namespace)]),
                  _rule(f"{name}/status", ["declare_queryable", "reply"], "ingress", [keys.status_key(name, namespace)]),
                  # an observer's query of every status (pickassist/status/*) reaches it too
                  _rule(f"{name}/status-queries", ["query"], "egress", [statuses])]
    if puts:
        # A publisher sends only while it knows of a subscriber (Zenoh's write filter), so
        # the router tells it of every subscription in the cell: one to ``**`` alone (the
        # recorder's, the tools') is not inside the publisher's keys, and with only those
        # the recorder got no sim/truth, task/status, predict/human nor diag/* that nothing
        # else subscribed to.  Who receives what is still the egress ``put`` rules' say.
        rules += [_rule(f"{name}/put", ["put"], "ingress", puts),
                  _rule(f"{name}/subscribers", ["declare_subscriber"], "egress", [every])]
    if role.subscribes:
        gets = _type_keys(role.subscribes, namespace)
        rules += [_rule(f"{name}/subscribe", ["declare_subscriber"], "ingress", gets),
                  _rule(f"{name}/receive", ["put"], "egress", gets)]
    if role.observes:
        # every token, whatever the namespace: ``pickassist topics`` asks for ``**`` (liveliness
        # says who is up, never what they publish)
        rules += [_rule(f"{name}/liveliness", ["declare_liveliness_subscriber", "liveliness_query"], "ingress",
                        ["**"]),
                  _rule(f"{name}/tokens", ["liveliness_token", "reply"], "egress", ["**"]),
                  _rule(f"{name}/status", ["query"], "ingress", [statuses]),
                  _rule(f"{name}/status-replies", ["reply"], "egress", [statuses])]
    return rules


def access_control(namespace: str | None = None, roles: Mapping[str, Role] | None = None) -> dict:
    """The router's ``access_control`` configuration for ``roles`` (default :data:`ROLES`).

    One subject per role, matched by its user name (the ``transport/auth/usrpwd`` user
    it authenticated as), and one policy giving it its rules; anything no rule allows is
    denied.  The keys carry ``namespace`` (the cell's prefix, as the services' do).
    """
    ns = keys.check_namespace(namespace)
    table = ROLES if roles is None else roles
    rules, subjects, policies = [], [], []
    for name, role in table.items():
        mine = _rules_of(name, role, ns)
        rules += mine
        subjects.append({"id": name, "usernames": [name]})
        policies.append({"id": name, "rules": [r["id"] for r in mine], "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def check_publish(service: str, msg_type: str) -> None:
    """UserError unless ``service``'s role may publish ``msg_type`` (services without a role:
    no check; a service's own ``diagnostic`` always)."""
    role = ROLES.get(service)
    if role is None or msg_type == "diagnostic" or EVERY_KEY in role.publishes or msg_type in role.publishes:
        return
    raise UserError(f"service {service} publishes {msg_type} ({keys.message_type(msg_type).pattern}), "
                    f"which its access role does not allow; it publishes "
                    f"{', '.join(role.publishes) or 'nothing'} (pickassist.bus.access.ROLES)")


def check_subscribe(service: str, what: str) -> None:
    """UserError unless ``service``'s role may subscribe to ``what`` (a message type, or a
    key expression: only a role that receives every key may subscribe to one)."""
    role = ROLES.get(service)
    if role is None or EVERY_KEY in role.subscribes or what in role.subscribes:
        return
    raise UserError(f"service {service} subscribes to {what}, which its access role does not allow; "
                    f"it receives {', '.join(role.subscribes) or 'nothing'} (pickassist.bus.access.ROLES)")


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.fchmod(fd, 0o600)  # (a file that was there keeps its mode through O_CREAT)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def write_credentials(directory: str | os.PathLike, roles=None) -> Path:
    """Make a password for each role and write them into ``directory`` (created, mode 0700):
    ``<role>.credentials`` (``user:password``, for the process of that role) and
    :data:`DICTIONARY_FILE` (every line, for the router); the directory and every file in
    it readable by their owner only.  Roles whose file is there already
    keep their password, so several hosts can share one directory's files.  Passwords come
    from :mod:`secrets` (not seeded: they guard the bus, they steer nothing).  Returns the
    directory."""
    d = Path(directory)
    try:
        d.mkdir(mode=0o700, parents=True, exist_ok=True)
        d.chmod(0o700)  # (one that was there: its passwords are for its processes alone)
    except OSError as exc:
        raise UserError(f"access control: cannot make the credentials directory {d}: {exc.strerror}") from None
    lines = []
    for name in (ROLES if roles is None else roles):
        path = d / f"{name}.credentials"
        if path.is_file():
            user, password = read_credentials(path)
        else:
            user, password = name, secrets.token_urlsafe(24)
            _write_private(path, f"{user}:{password}\n")
        lines.append(f"{user}:{password}")
    _write_private(d / DICTIONARY_FILE, "\n".join(lines) + "\n")
    return d


def read_credentials(path: str | os.PathLike, where: str | None = None) -> tuple[str, str]:
    """(user, password) of a credentials file; UserError naming it if it is not one."""
    where = where or f"credentials file {path}"
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(f"{where}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{where}: cannot be read ({getattr(exc, 'strerror', None) or exc})") from None
    lines = [ln for ln in text.splitlines() if ln.strip()]
    user, colon, password = (lines[0].strip() if len(lines) == 1 else "").partition(":")
    if not colon or not user or not password:
        raise UserError(f"{where}: not one line of user:password")
    return user, password
