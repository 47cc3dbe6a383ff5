"""Key expressions of the PickAssist bus: the one place that spells them.

Every message type of the design's key table (DESIGN.md section 2) is registered here
once, with the JSON Schema file that describes it and the key pattern it travels on.
Nothing else in the project writes a key string by hand: services call :func:`key_for`,
the recorder and the inspection tools call :func:`parse_key`.

A key can carry a namespace prefix (``<ns>/hands/right``) so several cells share one
Zenoh network; the namespace may itself have several segments (``site/cell1``).

Patterns use ``{field}`` for one key segment filled in at run time (a camera name, a
hand side, a service name).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from pickassist.errors import UserError

#: One key segment: what a namespace part, camera name, side or service name may be.
SEGMENT_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]{0,63}$")


@dataclass(frozen=True)
class MessageType:
    """One entry of the key table.

    Attributes
    ----------
    name : str
        Message type name, e.g. ``"hand_observation"``; also the schema's file stem.
    schema_file : str
        File name under ``schemas/``.
    pattern : str
        Key pattern without namespace, e.g. ``"hands/{side}"``.
    derived : bool
        True when the message is computed from other messages and must list its
        ``inputs`` (their keys and ``seq``).
    latest : bool
        True for latest-value streams (a consumer only ever wants the newest one);
        subscribers default to a ring buffer of one for them.
    """

    name: str
    schema_file: str
    pattern: str
    derived: bool
    latest: bool

    @property
    def fields(self) -> tuple[str, ...]:
        """Names of the ``{field}`` placeholders of the pattern, in order."""
        return tuple(re.findall(r"\{(\w+)\}", self.pattern))

    @property
    def segments(self) -> tuple[str, ...]:
        return tuple(self.pattern.split("/"))

    def wildcard(self) -> str:
        """The pattern with every placeholder replaced by ``*`` (all instances)."""
        return re.sub(r"\{\w+\}", "*", self.pattern)


def _mt(name: str, pattern: str, *, derived: bool, latest: bool) -> MessageType:
    return MessageType(name, f"{name}.json", pattern, derived, latest)


#: The key table of DESIGN.md section 2: message type name -> schema file -> key pattern.
MESSAGE_TYPES: dict[str, MessageType] = {
    m.name: m
    for m in (
        _mt("camera_frame", "camera/{name}/rgbd", derived=False, latest=True),
        _mt("hand_observation", "hands/{side}", derived=True, latest=False),
        _mt("obstacle", "env/obstacle", derived=True, latest=True),
        _mt("grasp_set", "grasp/pose", derived=True, latest=True),
        _mt("task_intent", "task/intent", derived=True, latest=True),
        _mt("human_prediction", "predict/human", derived=True, latest=True),
        _mt("robot_plan", "plan/robot", derived=True, latest=True),
        _mt("robot_state", "robot/state", derived=False, latest=True),
        _mt("task_status", "task/status", derived=False, latest=False),
        _mt("diagnostic", "diag/{service}", derived=False, latest=False),
        _mt("sim_truth", "sim/truth", derived=False, latest=False),
    )
}

TRACKED_SIDE = "right"
"""The person's hand the cell tracks (``hands/<side>``): the tracker publishes it; the
grasp, predictor and executor follow it, one side only (two hands' samples interleaved
would make one hand that jumps between them), and the replays feed it."""

#: Liveliness token of a running service (DESIGN.md section 7).
ALIVE_PATTERN = "pickassist/alive/{service}"
#: Liveliness token a service declares for every key it publishes (``pickassist topics``).
PUBLISHER_PATTERN = "pickassist/pub/{service}/{key}"
#: Status queryable of a service (uptime and message counters).
STATUS_PATTERN = "pickassist/status/{service}"


def check_segment(value: str, what: str) -> str:
    """Return ``value`` if it is one valid key segment, else raise UserError naming ``what``."""
    if not isinstance(value, str) or not SEGMENT_RE.match(value):
        raise UserError(
            f"{what} {value!r} is not a valid key segment "
            "(letters, digits, '_', '.', '-'; at most 64 characters; no '/', '*', '$')"
        )
    return value


def check_namespace(namespace: str | None) -> str:
    """Normalise a namespace: ``None``/``""`` -> ``""``; else validated segments."""
    if not namespace:
        return ""
    ns = namespace.strip("/")
    for part in ns.split("/"):
        check_segment(part, "namespace segment")
    return ns


def with_namespace(key: str, namespace: str | None) -> str:
    """Prefix ``key`` with ``namespace`` (if any)."""
    ns = check_namespace(namespace)
    return f"{ns}/{key}" if ns else key


def message_type(name: str) -> MessageType:
    """Look up a message type by name; UserError for an unknown name."""
    try:
        return MESSAGE_TYPES[name]
    except KeyError:
        raise UserError(
            f"unknown message type {name!r}; known: {', '.join(sorted(MESSAGE_TYPES))}"
        ) from None


def key_for(msg_type: str, namespace: str | None = None, **fields: str) -> str:
    """The concrete key of one stream of ``msg_type``.

    Parameters
    ----------
    msg_type : str
        Message type name (see :data:`MESSAGE_TYPES`).
    namespace : str, optional
        Namespace prefix.
    **fields
        Values of the pattern's placeholders, e.g. ``side="right"``.  A placeholder
        given as ``"*"`` yields a wildcard key (to subscribe to all instances).
    """
    mt = message_type(msg_type)
    missing = set(mt.fields) - set(fields)
    extra = set(fields) - set(mt.fields)
    if missing or extra:
        raise UserError(
            f"key for {msg_type} ({mt.pattern}) needs fields {sorted(mt.fields)}; "
            f"missing {sorted(missing)}, unexpected {sorted(extra)}"
        )
    values = {}
    for f in mt.fields:
        v = fields[f]
        values[f] = v if v == "*" else check_segment(v, f"{msg_type} {f}")
    return with_namespace(mt.pattern.format(**values), namespace)


def subscription_key(msg_type: str, namespace: str | None = None, **fields: str) -> str:
    """Key expression matching every stream of ``msg_type`` (placeholders not given -> ``*``)."""
    mt = message_type(msg_type)
    full = {f: fields.get(f, "*") for f in mt.fields}
    extra = set(fields) - set(mt.fields)
    if extra:
        raise UserError(f"{msg_type} ({mt.pattern}) has no fields {sorted(extra)}")
    return key_for(msg_type, namespace, **full)


def alive_key(service: str, namespace: str | None = None) -> str:
    return with_namespace(ALIVE_PATTERN.format(service=check_segment(service, "service")), namespace)


def status_key(service: str, namespace: str | None = None) -> str:
    return with_namespace(STATUS_PATTERN.format(service=check_segment(service, "service")), namespace)


def publisher_token_key(service: str, key: str, namespace: str | None = None) -> str:
    """Liveliness key announcing that ``service`` publishes ``key`` (key without namespace)."""
    return with_namespace(
        PUBLISHER_PATTERN.format(service=check_segment(service, "service"), key=key), namespace
    )


def parse_token(token: str) -> tuple[str, str, str, str | None] | None:
    """A liveliness token (:func:`alive_key`, :func:`publisher_token_key`) -> (kind
    ``"alive"`` or ``"pub"``, namespace, service, published key or None); None for any
    other key."""
    for kind, pattern in (("alive", ALIVE_PATTERN), ("pub", PUBLISHER_PATTERN)):
        prefix = pattern.split("{", 1)[0]  # pickassist/alive/
        if token.startswith(prefix):
            ns, rest = "", token[len(prefix):]
        elif f"/{prefix}" in token:
            ns, _, rest = token.partition(f"/{prefix}")
        else:
            continue
        service, _, key = rest.partition("/")
        if service and kind == "alive" and not key:
            return kind, ns, service, None
        if service and kind == "pub" and key:
            return kind, ns, service, key
    return None


@dataclass(frozen=True)
class ParsedKey:
    """A concrete key split into namespace, message type and placeholder values."""

    key: str
    namespace: str
    msg_type: str
    fields: dict


def parse_key(key: str, namespace: str | None = None) -> ParsedKey | None:
    """Find the message type a concrete key belongs to.

    The key's last segments are matched against every pattern; the segments before
    them are the namespace.  The longest matching pattern wins.  If ``namespace`` is
    given, the key must carry exactly that namespace.  Returns ``None`` for a key of
    no registered type (e.g. liveliness or status keys).
    """
    parts = key.strip("/").split("/")
    best: ParsedKey | None = None
    best_len = -1
    for mt in MESSAGE_TYPES.values():
        segs = mt.segments
        n = len(segs)
        if n > len(parts) or n <= best_len:
            continue
        tail = parts[-n:]
        fields = {}
        ok = True
        for pat, got in zip(segs, tail):
            if pat.startswith("{"):
                if not SEGMENT_RE.match(got):
                    ok = False
                    break
                fields[pat[1:-1]] = got
            elif pat != got:
                ok = False
                break
        if not ok:
            continue
        ns = "/".join(parts[:-n])
        if ns.startswith("pickassist/") or ns == "pickassist" or "/pickassist/" in f"/{ns}/":
            continue  # liveliness/status keys are not data keys
        if namespace is not None and ns != check_namespace(namespace):
            continue
        best = ParsedKey(key, ns, mt.name, fields)
        best_len = n
    return best


def data_wildcard(namespace: str | None = None) -> str:
    """Key expression matching every key (of one namespace, if given)."""
    ns = check_namespace(namespace)
    return f"{ns}/**" if ns else "**"


def key_matches(expr: str, key: str) -> bool:
    """Does the key expression ``expr`` (``*`` one segment, ``**`` any number) match ``key``?

    A plain-Python version of Zenoh's matching for concrete keys, so files can be
    filtered without a Zenoh session (``pickassist replay --keys``, the reader API).
    """
    e = expr.strip("/").split("/")
    k = key.strip("/").split("/")

    def m(i: int, j: int) -> bool:
        while i < len(e):
            if e[i] == "**":
                return any(m(i + 1, jj) for jj in range(j, len(k) + 1))
            if j >= len(k):
                return False
            if e[i] != "*" and e[i] != k[j]:
                return False
            i += 1
            j += 1
        return j == len(k)

    return m(0, 0)
