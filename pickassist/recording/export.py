"""A json-encoded copy of a recording that Foxglove can open (``pickassist export``).

Foxglove has no msgpack decoder, so every message is decoded, validated and re-encoded as
JSON: bytes fields become base64 strings (the schemas mark them
``"contentEncoding": "base64"``, the convention Foxglove follows), raw arrays become nested
lists so they can be plotted.  The channels keep their key as topic and their jsonschema
schema.  Camera frames also get ``<key>/color`` and ``<key>/depth`` channels with the
``foxglove.CompressedImage`` schema so the Image panel shows them.  Messages that do not
decode are left out and counted (per channel, with why), and so are the chunks of a
damaged recording that fail their CRC check (:func:`~pickassist.recording.reader.scan`);
a recording none of whose messages decodes (not PickAssist's, or an export itself) is
refused.
"""

from __future__ import annotations

import base64
import json
import os
from pathlib import Path
from typing import BinaryIO

import numpy as np
from mcap.writer import CompressionType, Writer

from pickassist.bus.arrays import as_array
from pickassist.bus.schemas import bundled_schema
from pickassist.errors import UserError
from pickassist.paths import output_file, refuse_existing
from pickassist.recording.reader import describe_channels, iter_messages, metadata, scan
from pickassist.recording.writer import LIBRARY, create_file, schema_name

COMPRESSED_IMAGE_SCHEMA = {
    "title": "foxglove.CompressedImage",
    "description": "A compressed image",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}},
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}


def to_json_value(value):
    """A decoded message value as plain JSON: bytes -> base64, raw arrays -> nested lists."""
    if isinstance(value, dict):
        if set(value) == {"dtype", "shape", "data"} and isinstance(value.get("data"), (bytes, bytearray)):
            return as_array(value).tolist()
        return {k: to_json_value(v) for k, v in value.items()}
    if isinstance(value, list):
        return [to_json_value(v) for v in value]
    if isinstance(value, (bytes, bytearray)):
        return base64.b64encode(value).decode("ascii")
    if isinstance(value, np.generic):
        return value.item()
    return value


def _json_schema(msg_type: str) -> bytes:
    """The bundled schema with raw-array alternatives reduced to their nested-list form."""
    def strip(node):
        if isinstance(node, dict):
            if "anyOf" in node and any("x-ndarray" in alt for alt in node["anyOf"] if isinstance(alt, dict)):
                alts = [a for a in node["anyOf"] if not (isinstance(a, dict) and "x-ndarray" in a)]
                rest = {k: v for k, v in node.items() if k != "anyOf"}
                return strip({**rest, **alts[0]}) if len(alts) == 1 else strip({**rest, "anyOf": alts})
            return {k: strip(v) for k, v in node.items()}
        if isinstance(node, list):
            return [strip(v) for v in node]
        return node
    return json.dumps(strip(bundled_schema(msg_type))).encode()


def export_json(src: str | os.PathLike, dst: str | os.PathLike, images: bool = True, force: bool = False) -> dict:
    """Write ``dst``: a json-encoded copy of ``src``; returns counts.

    A damaged ``src`` is exported with the messages of its whole chunks (``problem`` in the
    result says what was left out); one with no readable message is a UserError, and so is
    an existing ``dst`` unless ``force``.  The copy is written beside ``dst`` and renamed
    onto it once complete, so a failed export leaves no half-written file (nor a truncated
    one where ``dst`` existed)."""
    scanned = scan(src, keep_messages=False)
    scanned.require_messages()
    dst = Path(dst)
    if dst.exists() and dst.resolve() == Path(src).resolve():
        raise UserError(f"{dst}: that is the recording being exported; give another output file")
    dst = refuse_existing(output_file(dst), force)  # (a folder for ``dst`` named as such first; a link's file)
    tmp = dst.with_name(dst.name + ".exporting")
    try:
        out = _export_to(src, create_file(tmp, named=str(dst)), images)
        if not out["messages"]:  # (an export of nothing was written, and exit 0)
            raise UserError(f"{src}: nothing to export: none of its {out['skipped']} messages is a "
                            f"PickAssist message: {describe_left_out(out['left_out'])}")
        os.replace(tmp, dst)
    finally:
        tmp.unlink(missing_ok=True)
    return dict(out, out=str(dst), problem=scanned.problem)


def describe_left_out(left_out: list[dict]) -> str:
    """The channels an export left out (its result's ``left_out``), for a message."""
    return describe_channels((c["key"], c["reason"], c["messages"]) for c in left_out)


def _export_to(src, f: BinaryIO, images: bool) -> dict:
    written, skipped = 0, 0
    left_out: dict[str, dict] = {}  # per key: messages left out, and why the first one was
    with f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library=LIBRARY + " (json export)")
        for name, md in metadata(src).items():
            w.add_metadata(name, md)
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}

        def channel(topic: str, sname: str, sdata: bytes, meta: dict) -> int:
            if topic not in channels:
                if sname not in schemas:
                    schemas[sname] = w.register_schema(sname, "jsonschema", sdata)
                channels[topic] = w.register_channel(topic, "json", schemas[sname], meta)
            return channels[topic]

        for rm in iter_messages(src, decode=True):
            if rm.message is None:
                skipped += 1
                c = left_out.setdefault(rm.key, {"key": rm.key, "messages": 0, "reason": rm.error})
                c["messages"] += 1
                continue
            cid = channel(rm.key, schema_name(rm.msg_type), _json_schema(rm.msg_type), {"msg_type": rm.msg_type})
            data = json.dumps(to_json_value(rm.message), separators=(",", ":"), allow_nan=False).encode()
            w.add_message(cid, log_time=rm.log_time_ns, data=data, publish_time=rm.publish_time_ns,
                          sequence=rm.sequence)
            written += 1
            if images and rm.msg_type == "camera_frame":
                stamp = rm.message["stamp_ns"]
                for part, fmt in (("color", "jpeg"), ("depth", "png")):
                    img = {"timestamp": {"sec": stamp // 10**9, "nsec": stamp % 10**9},
                           "frame_id": rm.message["camera"],
                           "data": base64.b64encode(rm.message[part]["data"]).decode("ascii"), "format": fmt}
                    icid = channel(f"{rm.key}/{part}", "foxglove.CompressedImage",
                                   json.dumps(COMPRESSED_IMAGE_SCHEMA).encode(), {})
                    w.add_message(icid, log_time=rm.log_time_ns, data=json.dumps(img).encode(),
                                  publish_time=rm.publish_time_ns, sequence=rm.sequence)
        w.finish()
    return {"messages": written, "skipped": skipped, "left_out": list(left_out.values())}
