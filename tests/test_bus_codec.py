"""Codec, schemas and key table: round trips, and property-based fuzzing of every decoder.

Every message type's decoder is fed random bytes, truncated payloads and mutated
messages (wrong types, NaN / inf, huge arrays, unknown fields, wrong version).  Each must
be rejected with a :class:`DecodeError` carrying a reason; nothing else may escape.
"""

from __future__ import annotations

import json
import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pickassist.bus import codec, keys, schemas
from pickassist.bus.arrays import as_array, pack_array
from pickassist.bus.codec import DecodeError, EncodeError, decode, encode
from pickassist.bus.examples import example
from pickassist.errors import UserError

TYPES = sorted(keys.MESSAGE_TYPES)
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def test_property_tests_are_derandomized_by_the_projects_hypothesis_profile():
    """tests/conftest.py loads the ``pickassist`` profile before the test modules make their
    settings: they inherit ``derandomize`` (the same examples every run) and no database."""
    if settings._current_profile != "pickassist":
        pytest.skip(f"hypothesis profile {settings._current_profile!r} chosen for this run")
    assert FUZZ.derandomize and FUZZ.database is None and FUZZ.max_examples == 150
    used = test_random_bytes_rejected_or_valid._hypothesis_internal_use_settings  # (defined below)
    assert used.derandomize and used.max_examples == 150


def _reject(msg_type, payload):
    with pytest.raises(DecodeError) as info:
        decode(msg_type, payload)
    assert info.value.reason, "a rejection must carry a reason"
    return info.value.reason


@pytest.mark.parametrize("msg_type", TYPES)
def test_every_type_has_a_schema_and_round_trips(msg_type):
    mt = keys.MESSAGE_TYPES[msg_type]
    assert (schemas.SCHEMA_DIR / mt.schema_file).exists()
    s = schemas.bundled_schema(msg_type)
    assert "$ref" not in json.dumps(s), "bundled schema must stand alone"
    for field in ("schema_version", "stamp_ns", "seq"):
        assert field in s["required"]
    assert ("inputs" in s["required"]) == mt.derived
    msg = example(msg_type, seq=7)
    assert decode(msg_type, encode(msg_type, msg)) == msg


def test_camera_frame_with_real_images_round_trips():
    from pickassist.bus.images import decode_jpeg, decode_png16
    msg = example("camera_frame", images=True, width=64, height=48)
    out = decode("camera_frame", encode("camera_frame", msg))
    assert decode_jpeg(out["color"]["data"]).shape == (48, 64, 3)
    assert decode_png16(out["depth"]["data"]).dtype == np.uint16


@pytest.mark.parametrize("msg_type", TYPES)
def test_unknown_field_wrong_version_and_missing_stamp_rejected(msg_type):
    msg = example(msg_type)
    assert "extra" in _reject(msg_type, msgpack.packb({**msg, "extra": 1}))
    assert "schema_version" in _reject(msg_type, msgpack.packb({**msg, "schema_version": 2}))
    bad = dict(msg)
    del bad["stamp_ns"]
    assert "stamp_ns" in _reject(msg_type, msgpack.packb(bad))
    assert _reject(msg_type, msgpack.packb({**msg, "seq": -1}))
    assert _reject(msg_type, msgpack.packb({**msg, "stamp_ns": 1.5}))
    assert _reject(msg_type, msgpack.packb([msg]))


def _number_paths(obj, path=()):
    """Paths of every float/int leaf (not bool) in a message."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _number_paths(v, path + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _number_paths(v, path + (i,))
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
        yield path


def _set(obj, path, value):
    for p in path[:-1]:
        obj = obj[p]
    obj[path[-1]] = value


@pytest.mark.parametrize("msg_type", TYPES)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nan_and_inf_rejected_at_every_float(msg_type, bad):
    base = example(msg_type)
    paths = [p for p in _number_paths(base) if p[-1] not in ("schema_version",)]
    assert paths
    for path in paths:
        msg = msgpack.unpackb(msgpack.packb(base))
        _set(msg, path, bad)
        reason = _reject(msg_type, msgpack.packb(msg))
        assert reason


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_nan_in_raw_array_rejected(bad):
    msg = example("human_prediction")
    a = np.full((5, 3), 0.01)
    a[2, 1] = bad
    msg["std"] = pack_array(a)
    _reject("human_prediction", msgpack.packb(msg))
    with pytest.raises(EncodeError):
        encode("human_prediction", msg)


def test_raw_array_wrong_length_shape_and_dtype_rejected():
    msg = example("robot_plan")
    good = msg["positions"]
    for bad in ({**good, "data": good["data"][:-1]}, {**good, "shape": [3, 5]},
                {**good, "shape": [15]}, {**good, "dtype": ">f8"},
                pack_array(np.zeros((5, 3), dtype=np.int32))):
        _reject("robot_plan", msgpack.packb({**msg, "positions": bad}, use_bin_type=True))
    assert as_array(decode("robot_plan", encode("robot_plan", msg))["positions"]).shape == (5, 3)


def test_huge_arrays_rejected():
    msg = example("human_prediction")
    msg["mean"] = [[0.0, 0.0, 0.0]] * 100_001
    _reject("human_prediction", msgpack.packb(msg))
    msg["times_ns"] = list(range(200_000))
    assert "msgpack" in _reject("human_prediction", msgpack.packb(msg))
    cam = example("camera_frame")
    cam["color"]["data"] = b"\0" * (33 * 1024 * 1024)
    _reject("camera_frame", msgpack.packb(cam, use_bin_type=True))


def test_extension_types_and_trailing_bytes_rejected():
    msg = example("obstacle")
    payload = msgpack.packb(msg)
    _reject("obstacle", payload + b"\x00")
    ext = msgpack.packb({**msg, "yaw": msgpack.ExtType(5, b"xx")})
    assert "extension" in _reject("obstacle", ext)


@pytest.mark.parametrize("msg_type", TYPES)
@FUZZ
@given(data=st.binary(max_size=512))
def test_random_bytes_rejected_or_valid(msg_type, data):
    try:
        out = decode(msg_type, data)
    except DecodeError as exc:
        assert exc.reason
    else:  # astronomically unlikely, but then it must really be valid
        codec.check(msg_type, out)


@pytest.mark.parametrize("msg_type", TYPES)
@FUZZ
@given(cut=st.integers(min_value=0, max_value=10_000))
def test_truncated_payloads_rejected(msg_type, cut):
    payload = encode(msg_type, example(msg_type))
    cut = cut % len(payload)
    _reject(msg_type, payload[:cut])


_JUNK = st.recursive(
    st.none() | st.booleans() | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=20) | st.binary(max_size=20),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5),
    max_leaves=12,
)


def _paths(obj, path=()):
    yield path
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, path + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, path + (i,))


@pytest.mark.parametrize("msg_type", TYPES)
@FUZZ
@given(data=st.data())
def test_mutated_messages_rejected_with_reason_or_still_valid(msg_type, data):
    msg = msgpack.unpackb(msgpack.packb(example(msg_type), use_bin_type=True))
    paths = [p for p in _paths(msg) if p]
    path = data.draw(st.sampled_from(paths))
    action = data.draw(st.sampled_from(["replace", "delete", "add"]))
    if action == "replace":
        _set(msg, path, data.draw(_JUNK))
    elif action == "delete":
        parent = msg
        for p in path[:-1]:
            parent = parent[p]
        del parent[path[-1]]
    else:
        parent = msg
        for p in path[:-1]:
            parent = parent[p]
        if isinstance(parent, dict):
            parent["zz_unknown"] = data.draw(_JUNK)
        else:
            parent.append(data.draw(_JUNK))
    payload = msgpack.packb(msg, use_bin_type=True)
    try:
        out = decode(msg_type, payload)
    except DecodeError as exc:
        assert exc.reason
        return
    # Accepted: then it must genuinely satisfy the schema, and numbers must be finite.
    codec.check(msg_type, out)
    for p in _number_paths(out):
        v = out
        for k in p:
            v = v[k]
        assert math.isfinite(v)


def test_encode_rejects_invalid_and_unpackable():
    with pytest.raises(EncodeError):
        encode("hand_observation", {**example("hand_observation"), "confidence": 2.0})
    with pytest.raises(EncodeError):
        encode("hand_observation", {**example("hand_observation"), "camera": object()}, validate=False)


def test_keys_table_and_namespaces():
    assert keys.key_for("hand_observation", side="right") == "hands/right"
    assert keys.key_for("camera_frame", "cell1", name="hand") == "cell1/camera/hand/rgbd"
    assert keys.subscription_key("camera_frame") == "camera/*/rgbd"
    assert keys.alive_key("tracker", "a/b") == "a/b/pickassist/alive/tracker"
    p = keys.parse_key("site/cell1/camera/scene/rgbd")
    assert (p.namespace, p.msg_type, p.fields) == ("site/cell1", "camera_frame", {"name": "scene"})
    assert keys.parse_key("diag/tracker").msg_type == "diagnostic"
    assert keys.parse_key("pickassist/alive/tracker") is None
    assert keys.parse_key("cell1/hands/right", namespace="cell2") is None
    assert keys.parse_key("unknown/thing") is None
    with pytest.raises(UserError):
        keys.key_for("hand_observation", side="ri/ght")
    with pytest.raises(UserError):
        keys.key_for("hand_observation")
    with pytest.raises(UserError):
        keys.with_namespace("hands/right", "bad*ns")
    for mt in keys.MESSAGE_TYPES.values():
        concrete = keys.key_for(mt.name, "ns", **{f: "x" for f in mt.fields})
        assert keys.parse_key(concrete).msg_type == mt.name


@pytest.mark.parametrize("field", ["stamp_ns", "seq"])
def test_integer_fields_are_strict_ints(field):
    msg = example("hand_observation")
    assert "integer" in _reject("hand_observation", msgpack.packb({**msg, field: 2.0}))
    assert _reject("hand_observation", msgpack.packb({**msg, field: True}))


@pytest.mark.parametrize("ns", [None, "c1", "site/cell1"])
def test_liveliness_tokens_parse_back_to_what_made_them(ns):
    from pickassist.bus.keys import alive_key, parse_token, publisher_token_key

    assert parse_token(alive_key("tracker", ns)) == ("alive", ns or "", "tracker", None)
    assert parse_token(publisher_token_key("tracker", "hands/right", ns)) == ("pub", ns or "", "tracker", "hands/right")
    for other in ("hands/right", "pickassist/alive", "pickassist/alive/tracker/x", "pickassist/pub/tracker",
                  "pickassist/status/tracker", "c1/pickassistx/alive/tracker"):
        assert parse_token(other) is None, other
