"""Reading bus recordings: decoded messages in log-time order, and file summaries.

:func:`iter_messages` is the Python replay API: tests feed a service's core the messages
of a recording, in recorded order (DESIGN.md section 3).  A file whose writer was killed
(no summary, a cut-off last chunk) or damaged (a chunk that fails its CRC check) is read
too: every whole chunk is used, the others are left out, and :func:`scan` says which and
where (``pickassist record recover FILE`` rewrites such a file with what is readable).
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

from mcap.reader import make_reader
from mcap.exceptions import EndOfFile
from mcap.records import Attachment, Channel, Chunk, Footer, Header, Message, MessageIndex, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk

from pickassist.bus.codec import DecodeError, decode
from pickassist.bus.keys import key_matches
from pickassist.errors import UserError
from pickassist.paths import input_file
from pickassist.recording.writer import MESSAGE_ENCODING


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
class BadChunk:
    """A chunk a scan had to skip.

    Attributes
    ----------
    offset : int
        Byte offset of the chunk record in the file.
    reason : str
        What is wrong with it (``fails its CRC check``, ``cannot be decompressed (...)``).
    messages : int
        Messages it held, from the message indexes written after it (0 if there were none).
    """

    offset: int
    reason: str
    messages: int = 0

    def describe(self) -> str:
        return f"the chunk at byte {self.offset} {self.reason} ({self.messages} messages lost)"


@dataclass
class ScanResult:
    """What a tolerant sequential scan of a (possibly cut-off or damaged) file found.

    ``messages`` holds the messages of every chunk that passed its CRC check; ``bad_chunks``
    the chunks left out; ``stopped_at`` the byte where reading ended without a footer (the
    file is cut off there, or the record there cannot be read), None when the footer was read.
    """

    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    messages: list[Message]
    metadata: list[Metadata]
    complete: bool
    problem: str | None
    chunks: int
    path: Path
    size_bytes: int = 0
    bad_chunks: list[BadChunk] = field(default_factory=list)
    stopped_at: int | None = None
    message_count: int = 0
    channel_counts: dict[int, int] = field(default_factory=dict)
    """Readable messages per channel id."""
    profile: str = ""
    """The header's profile (``ros2`` for a ROS recording; PickAssist's is empty)."""
    attachments: list[Attachment] = field(default_factory=list)
    """Attachment records (kept with the messages, ``keep_messages``): recover keeps them."""

    @property
    def damaged(self) -> bool:
        """True if the file is empty, cut off or has a chunk that could not be read."""
        return self.problem is not None

    def require_messages(self) -> None:
        """UserError naming the file and why, if it holds no readable message."""
        if self.message_count:
            return
        if self.size_bytes == 0:
            raise UserError(f"{self.path}: the file is empty (0 bytes): there is no recording in it")
        if self.damaged:
            raise UserError(f"{self.path}: no readable message: {self.problem}")
        raise UserError(f"{self.path}: the recording holds no messages (nothing was recorded)")

    def warning(self) -> str | None:
        """What is wrong with the file and what to do, for a command that goes on with the
        readable messages; None if nothing is wrong."""
        if not self.damaged:
            return None
        return (f"{self.path} is damaged: {self.problem}; {self.message_count} messages are readable "
                f"(pickassist record recover {self.path} rewrites it with those)")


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


def _chunk_records(chunk: Chunk) -> tuple[list, str | None]:
    """The records of ``chunk``, or none and why it cannot be used."""
    try:
        return breakup_chunk(chunk, validate_crc=True), None
    except CRCValidationError:
        return [], "fails its CRC check"
    except Exception as exc:  # noqa: BLE001 - zstd/lz4 errors of a damaged chunk, each library its own
        return [], f"cannot be decompressed ({exc or type(exc).__name__})"


def _problem(res: ScanResult, error: Exception | None) -> str | None:
    """One line on everything wrong with the scanned file, None if nothing is."""
    parts = [b.describe() for b in res.bad_chunks]
    if res.size_bytes == 0:
        parts.append("the file is empty (0 bytes)")
    elif res.stopped_at is not None and (error is None or isinstance(error, (EndOfFile, struct.error))):
        where = ("before its footer" if res.stopped_at >= res.size_bytes
                 else f"inside the record that starts at byte {res.stopped_at}")
        parts.append(f"cut off at byte {res.size_bytes}, {where}: not a complete recording")
    elif res.stopped_at is not None:
        parts.append(f"the record at byte {res.stopped_at} cannot be read ({type(error).__name__}: {error}); "
                     f"nothing after it was read")
    return "; ".join(parts) or None


def scan(path: str | os.PathLike, keep_messages: bool = True) -> ScanResult:
    """Read every record that is whole, in file order.

    A chunk that fails its CRC check or does not decompress is left out (and listed in
    ``bad_chunks``, with the byte it starts at) and the scan goes on with the next; it stops
    where the file is cut off or a record cannot be read at all.  ``keep_messages=False``
    counts messages without keeping them (``messages`` stays empty).
    """
    res = ScanResult({}, {}, [], [], False, None, 0, Path(path))
    n_messages, error = 0, None
    with _open(path) as f:
        res.size_bytes = os.fstat(f.fileno()).st_size
        reader = StreamReader(f, emit_chunks=True, record_size_limit=1 << 31)
        start = len(MCAP_MAGIC)  # where the record being read begins
        bad = None  # the bad chunk just read: the message indexes after it count its messages
        try:
            for rec in reader.records:
                inner = [rec]
                if isinstance(rec, Chunk):
                    inner, reason = _chunk_records(rec)
                    bad = BadChunk(start, reason) if reason else None
                    if bad:
                        res.bad_chunks.append(bad)
                    else:
                        res.chunks += 1
                elif isinstance(rec, MessageIndex):
                    if bad:
                        bad.messages += len(rec.records)
                else:
                    bad = None
                for r in inner:
                    if isinstance(r, Schema):
                        res.schemas[r.id] = r
                    elif isinstance(r, Channel):
                        res.channels[r.id] = r
                    elif isinstance(r, Message):
                        n_messages += 1
                        res.channel_counts[r.channel_id] = res.channel_counts.get(r.channel_id, 0) + 1
                        if keep_messages:
                            res.messages.append(r)
                    elif isinstance(r, Metadata):
                        res.metadata.append(r)
                    elif isinstance(r, Header):
                        res.profile = r.profile
                    elif isinstance(r, Attachment) and keep_messages:
                        res.attachments.append(r)
                if isinstance(rec, Footer):
                    res.complete = True
                start = f.tell()
        except Exception as exc:  # noqa: BLE001 - truncated or damaged: keep what was whole
            error = exc
    if not res.complete:
        res.stopped_at = start
    res.problem = _problem(res, error)
    res.message_count = n_messages
    return res


def _wanted(keys: Iterable[str] | None):
    exprs = list(keys) if keys else None
    if not exprs:
        return lambda topic: True
    return lambda topic: any(key_matches(e, topic) for e in exprs)


def channel_problem(channel: Channel) -> str | None:
    """Why ``channel`` holds no PickAssist bus messages (they are msgpack), None if it may:
    a ROS recording's ``cdr``, or the ``json`` copy ``pickassist export`` makes (whose
    payloads were taken for msgpack and rejected one by one, or replayed to consumers that
    all reject them)."""
    enc = channel.message_encoding
    if enc == MESSAGE_ENCODING:
        return None
    if enc == "json":
        return ("json-encoded, not msgpack (a copy made by `pickassist export`? "
                "use the recording it was made from)")
    return f"{enc!r}-encoded, not msgpack" if enc else "no message encoding, not msgpack"


def describe_channels(channels: Iterable[tuple[str, str, int]], limit: int = 6) -> str:
    """Channels left out, as (topic, why, messages), grouped by why for a message:
    ``why: 'a' (3 messages), 'b' (1 message); other why: 'c' (2 messages)``."""
    by_reason: dict[str, list[str]] = {}
    for topic, reason, n in channels:
        by_reason.setdefault(reason, []).append(f"{topic!r} ({n} message{'' if n == 1 else 's'})")
    parts = []
    for reason, named in by_reason.items():
        more = f" and {len(named) - limit} more" if len(named) > limit else ""
        parts.append(f"{reason}: {', '.join(named[:limit])}{more}")
    return "; ".join(parts)


def _make(channel: Channel, m: Message, do_decode: bool) -> RecordedMessage:
    msg_type = channel.metadata.get("msg_type") or None
    rm = RecordedMessage(channel.topic, msg_type, m.log_time, m.publish_time, m.sequence, bytes(m.data))
    if do_decode:
        if (problem := channel_problem(channel)) is not None:
            rm.error = problem
        elif msg_type is None:
            rm.error = "no message type for this key"
        else:
            try:
                rm.message = decode(msg_type, rm.payload)
            except DecodeError as exc:
                rm.error = exc.reason
    return rm


def iter_messages(path: str | os.PathLike, keys: Iterable[str] | None = None, decode: bool = True,
                  skip_invalid: bool = False) -> Iterator[RecordedMessage]:
    """Yield a recording's messages in log-time order (ties: file order).

    A damaged file (cut off, or a chunk that fails its CRC check) yields the messages of
    its whole chunks, as :func:`scan` finds them; ``scan(path).warning()`` says what is left out.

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
    for channel, m in _channel_messages(path):
        if not wanted(channel.topic):
            continue
        rm = _make(channel, m, decode)
        if skip_invalid and rm.error:
            continue
        yield rm


_WHOLE: dict[tuple, bool] = {}
"""Whether a file, as (real path, size, mtime), scanned whole: callers read one recording
several times (an executor replay 3-4, the regression's replays 3), and each read
scanned every chunk again."""


def _scanned_whole(path: str | os.PathLike) -> bool:
    st = os.stat(path)
    key = (os.path.realpath(path), st.st_size, st.st_mtime_ns)
    if key not in _WHOLE:
        if len(_WHOLE) > 256:
            _WHOLE.clear()
        _WHOLE[key] = not scan(path, keep_messages=False).damaged
    return _WHOLE[key]


def _channel_messages(path: str | os.PathLike) -> Iterator[tuple[Channel, Message]]:
    """(channel, message) in log-time order (ties: file order), of every whole chunk."""
    if _scanned_whole(path):
        # Whole and closed: streamed chunk by chunk through its index (CRCs checked again,
        # in case the file changed since the scan).
        with _open(path) as f:
            for _schema, channel, m in make_reader(f, validate_crcs=True).iter_messages(log_time_order=True):
                yield channel, m
        return
    # Cut-off or damaged: what the tolerant scan kept, sorted (stable, so ties keep file order).
    res = scan(path)
    for m in sorted(res.messages, key=lambda m: m.log_time):
        if m.channel_id in res.channels:
            yield res.channels[m.channel_id], m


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
    return {m.name: dict(m.metadata) for m in scan(path, keep_messages=False).metadata}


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
        "file": str(path), "size_bytes": res.size_bytes, "complete": res.complete,
        "problem": res.problem, "chunks": res.chunks,
        "bad_chunks": [asdict(b) for b in res.bad_chunks],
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
