"""msgpack encoding and schema validation of bus messages.

A payload is one msgpack map; :func:`decode` unpacks it with hard limits (no map, array,
string or byte string larger than the schemas allow; no msgpack extension types) and
checks it with the compiled validator of its message type (:mod:`pickassist.bus.schemas`).
Anything wrong raises :class:`DecodeError` with a reason; nothing else escapes, so a
service can drop, count and report bad input and keep running.
"""

from __future__ import annotations

from typing import Any

import msgpack

from pickassist.bus.keys import parse_key
from pickassist.bus.schemas import SCHEMA_VERSION, validator

# Unpack limits (bytes or items).  The largest legal message is a camera frame with two
# images (each <= 32 MiB per the schema); the largest array a schema allows is 100,000.
MAX_PAYLOAD = 80 * 1024 * 1024
_LIMITS = dict(
    max_bin_len=32 * 1024 * 1024,
    max_str_len=1024 * 1024,
    max_array_len=100_000,
    max_map_len=4096,
    max_ext_len=64,  # any extension is rejected by _no_ext; this only bounds its size
)


class DecodeError(ValueError):
    """A payload that is not a valid message of its type.

    Attributes
    ----------
    reason : str
        Why it was rejected (names the field where the schema says so).
    msg_type : str or None
        The expected message type.
    """

    def __init__(self, reason: str, msg_type: str | None = None):
        super().__init__(f"{msg_type or 'message'}: {reason}")
        self.reason = reason
        self.msg_type = msg_type


class EncodeError(ValueError):
    """A message a service tried to publish that does not follow its schema (a bug)."""


def _no_ext(code: int, data: bytes) -> Any:
    raise ValueError(f"msgpack extension type {code} is not allowed")


def unpack(payload: bytes | bytearray | memoryview) -> Any:
    """Unpack msgpack with the bus limits; DecodeError if it is not msgpack."""
    if len(payload) > MAX_PAYLOAD:
        raise DecodeError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    try:
        return msgpack.unpackb(payload, raw=False, use_list=True, strict_map_key=True,
                               ext_hook=_no_ext, timestamp=0, **_LIMITS)
    except Exception as exc:  # msgpack raises several types (ExtraData, ValueError, ...)
        raise DecodeError(f"not a valid msgpack payload: {type(exc).__name__}: {exc}") from None


def _got(exc: Exception) -> str:
    """`` (got <value>)`` for a schema rejection of one scalar value (a number, a bool,
    a short string, null): "data.size[1] must be bigger than 0 (got 0.0)" says what came,
    not only what was wanted.  Nothing for arrays, maps and the raw-array checks."""
    if getattr(exc, "rule", None) in ("x-ndarray", "x-unit-quaternion") or not hasattr(exc, "value"):
        return ""
    v = exc.value
    if v is None or isinstance(v, (bool, int, float)) or (isinstance(v, str) and len(v) <= 64):
        return f" (got {v!r})"
    return ""


def check(msg_type: str, msg: Any) -> dict:
    """Validate a decoded message against its schema; DecodeError with the reason."""
    try:
        return validator(msg_type)(msg)
    except DecodeError:
        raise
    except Exception as exc:  # JsonSchemaValueException, or a TypeError on odd input
        reason = getattr(exc, "message", None) or f"{type(exc).__name__}: {exc}"
        reason += _got(exc)
        if isinstance(msg, dict) and msg.get("schema_version", SCHEMA_VERSION) != SCHEMA_VERSION:
            reason = f"schema_version {msg.get('schema_version')!r} is not {SCHEMA_VERSION} ({reason})"
        raise DecodeError(reason, msg_type) from None


_unpackb = msgpack.unpackb
_VALIDATORS: dict = {}


def decode(msg_type: str, payload: bytes | bytearray | memoryview) -> dict:
    """Unpack and validate one payload of ``msg_type``.

    Returns
    -------
    dict
        The message; raw bytes fields are ``bytes``.

    Raises
    ------
    DecodeError
        Not msgpack, not a map, or not valid against the schema.
    """
    if len(payload) > MAX_PAYLOAD:
        raise DecodeError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}", msg_type)
    try:
        msg = _unpackb(payload, raw=False, use_list=True, strict_map_key=True, ext_hook=_no_ext, timestamp=0,
                       **_LIMITS)
    except Exception as exc:  # msgpack raises several types (ExtraData, ValueError, ...)
        raise DecodeError(f"not a valid msgpack payload: {type(exc).__name__}: {exc}", msg_type) from None
    v = _VALIDATORS.get(msg_type)
    if v is None:
        v = _VALIDATORS[msg_type] = validator(msg_type)
    try:
        return v(msg)
    except Exception:  # JsonSchemaValueException, or a TypeError on odd input
        return check(msg_type, msg)  # re-run for the reason (the slow path only on failure)


def decode_key(key: str, payload: bytes) -> tuple[str, dict]:
    """Decode a payload received on ``key``: the type comes from the key table."""
    parsed = parse_key(key)
    if parsed is None:
        raise DecodeError(f"key {key!r} is not a key of any message type")
    return parsed.msg_type, decode(parsed.msg_type, payload)


def encode(msg_type: str, msg: dict, validate: bool = True) -> bytes:
    """Validate (unless ``validate=False``) and pack one message.

    Raises
    ------
    EncodeError
        The message does not follow its schema, or holds a value msgpack cannot pack.
    """
    if validate:
        try:
            check(msg_type, msg)
        except DecodeError as exc:
            raise EncodeError(str(exc)) from None
    try:
        return msgpack.packb(msg, use_bin_type=True)
    except Exception as exc:
        raise EncodeError(f"{msg_type}: cannot pack: {type(exc).__name__}: {exc}") from None
