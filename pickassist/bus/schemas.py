"""JSON Schemas of the bus messages, loaded from ``schemas/`` and compiled once.

Each message type of :data:`pickassist.bus.keys.MESSAGE_TYPES` has one schema file.
Schemas share definitions through ``common.json``; :func:`bundled_schema` inlines every
``$ref`` so the schema stored in an MCAP channel stands alone (Foxglove and other
readers need no second file).

Validators are compiled with fastjsonschema (the schema becomes Python source, ``exec``-ed
once), so a check on the hot path is a few microseconds.  The compiled validator checks
the *wire* form of a message (what msgpack decodes to), which differs from plain JSON in
four ways, all enforced here and documented in ``docs/bus.md``, and checks one more
extension keyword:

- a field declared ``{"type": "string", "contentEncoding": "base64"}`` is raw ``bytes``
  on the wire (msgpack ``bin``); ``maxLength`` counts bytes.  In the JSON export it is
  the base64 string the schema describes.
- an ``integer`` must be a msgpack integer: ``2.0`` is rejected (draft-07 accepts it);
- every ``number`` must be finite: NaN and +/-inf are rejected (JSON cannot carry them,
  msgpack can).
- ``x-ndarray`` (an extension keyword, ignored by other validators) checks a raw array
  ``{dtype, shape, data}``: ``len(data) == prod(shape) * itemsize``, the shape pattern
  (``None`` = any length), the dtype kind, and that float data are finite.
- ``x-unit-quaternion`` (an extension keyword, its value the tolerance) checks that an
  array of numbers has Euclidean norm 1 within the tolerance: the schemas' quaternions
  say "unit", and a zero one (x, y, z, w all 0) passed every other check, then raised in
  the consumer's rotation code on every use (the executor's pick-up, at its control rate).
"""

from __future__ import annotations

import copy
import json
import math
import os
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable

import numpy as np
from fastjsonschema import JsonSchemaValueException
from fastjsonschema.draft07 import CodeGeneratorDraft07
from fastjsonschema.generator import enforce_list
from fastjsonschema.ref_resolver import RefResolver

from pickassist.bus.keys import MESSAGE_TYPES, message_type
from pickassist.errors import UserError

#: Directory of the schema files (``PICKASSIST_SCHEMAS`` overrides it).
SCHEMA_DIR = Path(os.environ.get("PICKASSIST_SCHEMAS", Path(__file__).resolve().parents[2] / "schemas"))

#: Schema version every message of this release carries in ``schema_version``.
SCHEMA_VERSION = 1


def _load_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"schema file {path} not found") from None
    except json.JSONDecodeError as exc:
        raise UserError(f"schema file {path}: line {exc.lineno}, column {exc.colno}: {exc.msg}") from None


def _inline_refs(node: Any, docs: dict[str, dict], here: str, depth: int = 0) -> Any:
    """Replace every ``{"$ref": "file#/definitions/x"}`` by a deep copy of its target."""
    if depth > 64:
        raise UserError(f"schema {here}: $ref nesting deeper than 64 (a cycle?)")
    if isinstance(node, list):
        return [_inline_refs(v, docs, here, depth) for v in node]
    if not isinstance(node, dict):
        return node
    if "$ref" in node:
        ref = node["$ref"]
        file, _, pointer = ref.partition("#")
        file = file or here
        if file not in docs:
            docs[file] = _load_json(SCHEMA_DIR / file)
        target: Any = docs[file]
        for part in [p for p in pointer.split("/") if p]:
            try:
                target = target[part]
            except (KeyError, TypeError):
                raise UserError(f"schema {here}: $ref {ref!r} points nowhere") from None
        inlined = _inline_refs(copy.deepcopy(target), docs, file, depth + 1)
        extra = {k: v for k, v in node.items() if k != "$ref"}
        if extra:  # keep siblings (e.g. a description) next to the inlined target
            inlined = {**inlined, **_inline_refs(extra, docs, here, depth)}
        return inlined
    return {k: _inline_refs(v, docs, here, depth) for k, v in node.items() if k != "definitions"}


@lru_cache(maxsize=None)
def _bundled(msg_type: str) -> str:
    mt = message_type(msg_type)
    doc = _load_json(SCHEMA_DIR / mt.schema_file)
    bundled = _inline_refs(doc, {mt.schema_file: doc}, mt.schema_file)
    bundled.pop("definitions", None)
    return json.dumps(bundled, sort_keys=False)


def bundled_schema(msg_type: str) -> dict:
    """The self-contained (``$ref``-free) schema of ``msg_type``, as a new dict."""
    return json.loads(_bundled(msg_type))


def schema_bytes(msg_type: str) -> bytes:
    """The bundled schema as UTF-8 JSON: what an MCAP channel stores."""
    return _bundled(msg_type).encode()


_KIND_OK = {"f": "f", "i": "iu", "u": "u", "b": "b", None: "fiub"}


def _check_ndarray(value: dict, name: str, spec: dict) -> None:
    """Check a raw array's bytes against its dtype and shape (the ``x-ndarray`` keyword)."""
    dt = np.dtype(value["dtype"])
    shape = value["shape"]
    data = value["data"]
    n = math.prod(shape)
    if len(data) != n * dt.itemsize:
        raise JsonSchemaValueException(
            f"{name} has {len(data)} bytes, dtype {dt.str} shape {shape} needs {n * dt.itemsize}",
            value=None, name=name, rule="x-ndarray")
    want = spec.get("shape")
    if want is not None:
        if len(shape) != len(want) or any(w is not None and w != s for w, s in zip(want, shape)):
            raise JsonSchemaValueException(
                f"{name} has shape {shape}, expected {['N' if w is None else w for w in want]}",
                value=None, name=name, rule="x-ndarray")
    if dt.kind not in _KIND_OK.get(spec.get("kind"), "fiub"):
        raise JsonSchemaValueException(
            f"{name} has dtype {dt.str}, expected kind {spec.get('kind')!r}",
            value=None, name=name, rule="x-ndarray")
    if dt.kind == "f" and n and not np.isfinite(np.frombuffer(data, dtype=dt)).all():
        raise JsonSchemaValueException(f"{name} contains NaN or inf", value=None, name=name, rule="x-ndarray")


class _WireCodeGenerator(CodeGeneratorDraft07):
    """fastjsonschema draft-07 generator for the wire form (bytes, finite numbers, x-ndarray)."""

    def __init__(self, definition, resolver):
        super().__init__(definition, resolver=resolver, detailed_exceptions=True, fast_fail=True)
        self._json_keywords_to_function["x-ndarray"] = self.generate_x_ndarray
        self._json_keywords_to_function["x-unit-quaternion"] = self.generate_x_unit_quaternion

    @property
    def global_state(self):
        res = super().global_state
        res["_check_ndarray"] = _check_ndarray
        return res

    def generate_type(self):
        d = self._definition
        if d.get("contentEncoding") == "base64":
            with self.l("if not isinstance({variable}, (bytes, bytearray)):"):
                self.exc("{name} must be bytes", rule="type")
            if "maxLength" in d:
                with self.l("if len({variable}) > {maxLength}:"):
                    self.exc("{name} must be at most {maxLength} bytes", rule="maxLength")
            return
        types = enforce_list(d["type"])
        if types == ["integer"]:
            # Strict: msgpack distinguishes int from float, so 2.0 is not an integer here
            # (draft-07 would accept it).
            with self.l("if {variable}.__class__ is not int:"):
                self.exc("{name} must be integer", rule="type")
            return
        if types == ["number"]:
            # Exactly float or int (msgpack's number types; bool is not a number).
            # NaN - NaN and inf - inf are NaN, which is != 0.0; finite x - x == 0.0.
            with self.l("if {variable}.__class__ is float:"):
                with self.l("if {variable} - {variable} != 0.0:"):
                    self.exc("{name} must be finite, not NaN or inf", rule="type")
            with self.l("elif {variable}.__class__ is not int:"):
                self.exc("{name} must be number", rule="type")
            return
        super().generate_type()
        if "number" in types:
            with self.l("if {variable}.__class__ is float and {variable} - {variable} != 0.0:"):
                self.exc("{name} must be finite, not NaN or inf", rule="type")

    def _numeric_only(self) -> bool:
        t = self._definition.get("type")
        return t in ("number", "integer")

    def generate_minimum(self):
        if not self._numeric_only() or self._definition.get("exclusiveMinimum") is True:
            return super().generate_minimum()
        # The type check above already guarantees an int or finite float.
        with self.l("if {variable} < {minimum}:"):
            self.exc("{name} must be bigger than or equal to {minimum}", rule="minimum")

    def generate_maximum(self):
        if not self._numeric_only() or self._definition.get("exclusiveMaximum") is True:
            return super().generate_maximum()
        with self.l("if {variable} > {maximum}:"):
            self.exc("{name} must be smaller than or equal to {maximum}", rule="maximum")

    def generate_x_ndarray(self):
        spec = self._definition["x-ndarray"]
        self.l('_check_ndarray({variable}, "{name}", {spec})', spec=repr(spec))

    def generate_x_unit_quaternion(self):
        # (after the type and items checks: a list of finite numbers by now)
        tol = float(self._definition["x-unit-quaternion"])
        with self.l("if abs(sum(v * v for v in {variable}) ** 0.5 - 1.0) > {tol}:", tol=repr(tol)):
            self.exc("{name} must be a unit quaternion (norm 1 within %g)" % tol, rule="x-unit-quaternion")


@lru_cache(maxsize=None)
def validator(msg_type: str) -> Callable[[Any], Any]:
    """The compiled wire-form validator of ``msg_type``.

    Raises ``fastjsonschema.JsonSchemaValueException`` (with a message naming the field)
    for an invalid message; returns the message otherwise.
    """
    definition = bundled_schema(msg_type)
    resolver = RefResolver.from_schema(definition, handlers={}, store={})
    gen = _WireCodeGenerator(definition, resolver)
    code = gen.func_code
    state = gen.global_state
    exec(compile(code, f"<schema {msg_type}>", "exec"), state)  # noqa: S102 - generated by fastjsonschema
    return state[resolver.get_scope_name()]


def compile_all() -> None:
    """Compile every validator now (services call this at start, off the hot path)."""
    for name in MESSAGE_TYPES:
        validator(name)
