"""Reading bus recordings: decoded messages in log-time order, and file summaries.

:func:`iter_messages` is the Python replay API: tests feed a service's core the messages
of a recording, in recorded order (DESIGN.md section 3).  A file whose writer was killed
(no summary, a cut-off last chunk) is read too: every complete chunk is used and the rest
ignored (``pickassist record recover FILE`` rewrites such a file whole).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from pickassist.bus.codec import DecodeError, decode
from pickassist.bus.keys import key_matches
from pickassist.errors import UserError
from pickassist.paths import input_file


@dataclass
class RecordedMessage:
    """One recorded message.

    Attributes
    ----------
    key : str
        Channel topic: the key it was received on.
    msg_type : str or None
        Message type (channel metadata), None for keys of no registered type.
    log_time_ns, publish_time_ns : int
        Receive time and the message's ``stamp_ns``.
    sequence : int
        The message's ``seq`` (mod 2**32).
    payload : bytes
        The msgpack payload as received.
    message : dict or None
        Decoded and validated message (``decode=True`` and valid), else None.
    error : str or None
        Why decoding failed, if it did.
    """

    key: str
    msg_type: str | None
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    payload: bytes
    message: dict | None = None
    error: str | None = None


@dataclass
class ScanResult:
    """What a tolerant sequential scan of a (possibly cut-off) file found."""

    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    messages: list[Message]
    metadata: list[Metadata]
    complete: bool
    problem: str | None
    chunks: int


MCAP_MAGIC = b"\x89MCAP0\r\n"
"""The first bytes of every MCAP file (the MCAP specification's magic)."""


def _open(path: str | os.PathLike):
    """The recording opened for reading; UserError if it is missing or not an MCAP file
    (a file cut off within its first 8 bytes still counts as one)."""
    p = Path(path)
    if not p.exists():
        raise UserError(f"recording {p} not found")
    f = open(input_file(p, kind="recording"), "rb")
    head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC and not (len(head) < len(MCAP_MAGIC) and MCAP_MAGIC.startswith(head)):
        f.close()
        raise UserError(f"{p}: not an MCAP recording (it does not start with the MCAP magic bytes)")
    f.seek(0)
    return f


def check_recording(path: str | os.PathLike) -> None:
    """UserError, naming the file, if ``path`` is missing or not an MCAP recording."""
    _open(path).close()


def scan(path: str | os.PathLike) -> ScanResult:
    """Read every record that is complete, in file order, stopping at the first damage."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[Message] = []
    metadata: list[Metadata] = []
    complete, problem, chunks = False, None, 0
    with _open(path) as f:
        reader = StreamReader(f, emit_chunks=True, record_size_limit=1 << 31)
        try:
            for rec in reader.records:
                inner = [rec]
                if isinstance(rec, Chunk):
                    inner = breakup_chunk(rec, validate_crc=True)
                    chunks += 1
                for r in inner:
                    if isinstance(r, Schema):
                        schemas[r.id] = r
                    elif isinstance(r, Channel):
                        channels[r.id] = r
                    elif isinstance(r, Message):
                        messages.append(r)
                    elif isinstance(r, Metadata):
                        metadata.append(r)
                if isinstance(rec, Footer):
                    complete = True
        except Exception as exc:  # noqa: BLE001 - truncated or damaged tail: keep what was whole
            problem = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    if not complete and problem is None:
        problem = "file ends before its footer"
    return ScanResult(schemas, channels, messages, metadata, complete, problem, chunks)


def _wanted(keys: Iterable[str] | None):
    exprs = list(keys) if keys else None
    if not exprs:
        return lambda topic: True
    return lambda topic: any(key_matches(e, topic) for e in exprs)


def _make(channel: Channel, m: Message, do_decode: bool) -> RecordedMessage:
    msg_type = channel.metadata.get("msg_type") or None
    rm = RecordedMessage(channel.topic, msg_type, m.log_time, m.publish_time, m.sequence, bytes(m.data))
    if do_decode:
        if msg_type is None:
            rm.error = "no message type for this key"
        else:
            try:
                rm.message = decode(msg_type, rm.payload)
            except DecodeError as exc:
                rm.error = exc.reason
    return rm


def _has_summary(path: str | os.PathLike) -> bool:
    """True if the file ends with a valid footer and summary (a cleanly closed recording)."""
    with _open(path) as f:
        try:
            return make_reader(f).get_summary() is not None
        except Exception:  # noqa: BLE001 - any failure means: read it the tolerant way
            return False


def iter_messages(path: str | os.PathLike, keys: Iterable[str] | None = None, decode: bool = True,
                  skip_invalid: bool = False) -> Iterator[RecordedMessage]:
    """Yield a recording's messages in log-time order (ties: file order).

    Parameters
    ----------
    path : path
        MCAP file written by :class:`~pickassist.recording.writer.RecordingWriter`.
    keys : iterable of str, optional
        Key expressions (``*``, ``**``) selecting channels.
    decode : bool
        Decode and validate each payload (``message``; ``error`` when invalid).
    skip_invalid : bool
        Leave out messages that do not decode (with ``decode=True``).
    """
    wanted = _wanted(keys)
    if _has_summary(path):
        with _open(path) as f:
            for _schema, channel, m in make_reader(f).iter_messages(log_time_order=True):
                if not wanted(channel.topic):
                    continue
                rm = _make(channel, m, decode)
                if skip_invalid and rm.error:
                    continue
                yield rm
        return
    # Cut-off or damaged file: tolerant scan, then sort (stable, so ties keep file order).
    res = scan(path)
    msgs = sorted(res.messages, key=lambda m: m.log_time)
    for m in msgs:
        ch = res.channels.get(m.channel_id)
        if ch is None or not wanted(ch.topic):
            continue
        rm = _make(ch, m, decode)
        if skip_invalid and rm.error:
            continue
        yield rm


def part_path(path: str | os.PathLike, k: int) -> Path:
    """The ``k``-th part of recording ``path``: ``path`` itself for 1, else ``<stem>-k<suffix>``."""
    path = Path(path)
    return path if k == 1 else path.with_name(f"{path.stem}-{k}{path.suffix}")


def recording_parts(path: str | os.PathLike) -> list[Path]:
    """``path`` and the files a restarted recorder went on in (``<stem>-2.mcap``, ``-3``,
    ... while they exist; the recorder's ``--next-free``), in the order they were written."""
    parts, k = [Path(path)], 2
    while (nxt := part_path(path, k)).exists():
        parts.append(nxt)
        k += 1
    return parts


def metadata(path: str | os.PathLike) -> dict[str, dict[str, str]]:
    """The file's metadata records by name (``pickassist.run``, ``pickassist.run_end``)."""
    return {m.name: dict(m.metadata) for m in scan(path).metadata}


def summary(path: str | os.PathLike) -> dict:
    """What ``pickassist info`` prints: channels, counts, time span, schemas, metadata."""
    res = scan(path)
    per: dict[int, dict] = {}
    for m in res.messages:
        d = per.setdefault(m.channel_id, {"count": 0, "first_ns": m.log_time, "last_ns": m.log_time})
        d["count"] += 1
        d["first_ns"] = min(d["first_ns"], m.log_time)
        d["last_ns"] = max(d["last_ns"], m.log_time)
    channels = []
    for cid, ch in sorted(res.channels.items()):
        d = per.get(cid, {"count": 0, "first_ns": None, "last_ns": None})
        span = (d["last_ns"] - d["first_ns"]) / 1e9 if d["count"] > 1 else 0.0
        sc = res.schemas.get(ch.schema_id)
        channels.append({"key": ch.topic, "msg_type": ch.metadata.get("msg_type"), "encoding": ch.message_encoding,
                         "schema": sc.name if sc else None, "count": d["count"],
                         "rate_hz": round((d["count"] - 1) / span, 3) if span > 0 else None})
    times = [m.log_time for m in res.messages]
    meta = {m.name: dict(m.metadata) for m in res.metadata}
    return {
        "file": str(path), "size_bytes": Path(path).stat().st_size, "complete": res.complete,
        "problem": None if res.complete else res.problem, "chunks": res.chunks,
        "messages": len(res.messages),
        "start_ns": min(times) if times else None, "end_ns": max(times) if times else None,
        "duration_s": round((max(times) - min(times)) / 1e9, 6) if times else 0.0,
        "channels": channels,
        "schemas": [{"id": s.id, "name": s.name, "encoding": s.encoding, "bytes": len(s.data)}
                    for s in sorted(res.schemas.values(), key=lambda s: s.id)],
        "metadata": meta,
    }


def run_config(path: str | os.PathLike) -> dict:
    """The ``pickassist.run`` metadata with JSON values parsed back."""
    out = {}
    for k, v in metadata(path).get("pickassist.run", {}).items():
        try:
            out[k] = json.loads(v)
        except (json.JSONDecodeError, TypeError):
            out[k] = v
    return out
