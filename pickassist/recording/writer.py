"""MCAP writer for bus recordings (pure: no Zenoh, usable from tests and replay tools).

File layout (see ``docs/bus.md``):

- one channel per key; topic = the key (with namespace), ``message_encoding="msgpack"``,
  channel metadata ``msg_type``;
- one schema per message type, ``encoding="jsonschema"``, data = the bundled schema from
  ``schemas/`` (:func:`pickassist.bus.schemas.schema_bytes`); keys of no registered type get
  schema id 0 (no schema) and are still recorded;
- message ``log_time`` = receive time, ``publish_time`` = the message's ``stamp_ns``
  (receive time when the payload has none), ``sequence`` = the message's ``seq`` mod 2**32;
- zstd-compressed chunks, closed and flushed to the OS at least every ``flush_interval_s``
  (default 0.5 s; by :meth:`RecordingWriter.maybe_flush`, which the recorder calls every
  0.1 s, or every half interval if shorter) so a SIGKILL loses the messages of about the
  last interval (0.5-0.6 s by default);
- a metadata record ``pickassist.run`` written first (configuration, seeds, git revision,
  anything the caller adds) and ``pickassist.run_end`` on a clean close (counts).
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from pathlib import Path
from typing import Any, BinaryIO

from mcap.writer import CompressionType, Writer

from pickassist import __version__
from pickassist.bus.keys import parse_key
from pickassist.bus.schemas import SCHEMA_VERSION, schema_bytes
from pickassist.errors import UserError
from pickassist.paths import os_reason, output_file

PROFILE = ""  # no ROS profile: msgpack + jsonschema
LIBRARY = f"pickassist {__version__}"
MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"


def schema_name(msg_type: str) -> str:
    """Schema record name of a message type (``pickassist.hand_observation``)."""
    return f"pickassist.{msg_type}"


def create_file(path: str | os.PathLike, named: str | None = None, hint: str = "") -> BinaryIO:
    """``path`` opened for writing (made, or emptied); UserError if it cannot be.

    The message starts with ``named`` (the file the user gave, when ``path`` is a
    temporary one beside it), then says why, then ``hint`` (what to do instead).
    A read-only folder or disk otherwise ended in a PermissionError traceback.
    """
    try:
        return open(path, "wb")
    except OSError as exc:
        raise UserError(f"{named or path}: cannot write ({os_reason(exc)}){hint}") from None


def git_revision(repo: str | os.PathLike | None = None) -> str:
    """``git rev-parse HEAD`` of the repository (``+dirty`` if it has changes), or ``unknown``."""
    cwd = Path(repo) if repo else Path(__file__).resolve().parents[2]
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True,
                             timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=cwd,
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return rev + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def stamp_and_seq(payload: bytes) -> tuple[int | None, int | None]:
    """``stamp_ns`` and ``seq`` of a msgpack payload, or None where absent or unreadable."""
    from pickassist.bus.codec import DecodeError, unpack

    try:  # with the bus's limits: the recorder unpacks whatever anyone puts on ``**``
        msg = unpack(payload)
    except DecodeError:  # recorded anyway, just without a stamp
        return None, None
    if not isinstance(msg, dict):
        return None, None
    stamp, seq = msg.get("stamp_ns"), msg.get("seq")
    stamp = stamp if isinstance(stamp, int) and not isinstance(stamp, bool) and 0 <= stamp < 2**64 else None
    seq = seq if isinstance(seq, int) and not isinstance(seq, bool) and seq >= 0 else None
    return stamp, seq


class RecordingWriter:
    """Write bus messages to one MCAP file.

    Parameters
    ----------
    path : path
        Output file (parent directories are created); UserError if it cannot be written.
    metadata : dict, optional
        Run description stored as the ``pickassist.run`` metadata record; values that are
        not strings are stored as JSON.  ``git_revision``, ``schema_version``,
        ``started_ns`` and ``writer`` are added.
    flush_interval_s : float
        Longest time a received message waits in an open chunk (see :meth:`maybe_flush`).
    chunk_size : int
        Chunk size (bytes, uncompressed) at which a chunk is closed early.
    """

    def __init__(self, path: str | os.PathLike, metadata: dict | None = None, *,
                 flush_interval_s: float = 0.5, chunk_size: int = 4 * 1024 * 1024):
        self.path = output_file(path)
        self._file = create_file(self.path)
        self._mcap = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._mcap.start(profile=PROFILE, library=LIBRARY)
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self.undecodable: dict[str, int] = {}
        self.flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self._pending = 0
        self.closed = False
        meta = {"writer": LIBRARY, "schema_version": str(SCHEMA_VERSION), "started_ns": str(time.time_ns()),
                "git_revision": git_revision()}
        for k, v in (metadata or {}).items():
            meta[str(k)] = v if isinstance(v, str) else json.dumps(v, sort_keys=True, default=str)
        self._mcap.add_metadata("pickassist.run", meta)
        self._mcap.flush()
        self._file.flush()

    def channel(self, key: str, msg_type: str | None = None) -> int:
        """Channel id of ``key`` (registered on first use, with its type's schema)."""
        cid = self._channels.get(key)
        if cid is not None:
            return cid
        if msg_type is None:
            parsed = parse_key(key)
            msg_type = parsed.msg_type if parsed else None
        sid = 0
        if msg_type is not None:
            sid = self._schemas.get(msg_type, 0)
            if not sid:
                sid = self._mcap.register_schema(schema_name(msg_type), SCHEMA_ENCODING, schema_bytes(msg_type))
                self._schemas[msg_type] = sid
        meta = {"msg_type": msg_type} if msg_type else {}
        cid = self._mcap.register_channel(key, MESSAGE_ENCODING, sid, meta)
        self._channels[key] = cid
        self.counts[key] = 0
        return cid

    def write(self, key: str, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None,
              seq: int | None = None) -> None:
        """Add one message received on ``key`` at ``log_time_ns``.

        ``publish_time_ns`` / ``seq`` default to the payload's ``stamp_ns`` / ``seq``.
        """
        cid = self._channels.get(key) or self.channel(key)
        if publish_time_ns is None or seq is None:
            stamp, mseq = stamp_and_seq(payload)
            if stamp is None:
                self.undecodable[key] = self.undecodable.get(key, 0) + 1
            publish_time_ns = publish_time_ns if publish_time_ns is not None else (stamp if stamp is not None else log_time_ns)
            seq = seq if seq is not None else (mseq or 0)
        self._mcap.add_message(cid, log_time=int(log_time_ns), data=bytes(payload),
                               publish_time=int(publish_time_ns), sequence=int(seq) % 2**32)
        self.counts[key] += 1
        self._pending += 1

    def maybe_flush(self, now: float | None = None) -> bool:
        """Close the open chunk and flush the file if ``flush_interval_s`` has passed."""
        now = time.monotonic() if now is None else now
        if now - self._last_flush < self.flush_interval_s:
            return False
        self.flush()
        return True

    def flush(self) -> None:
        """Close the open chunk (if it has messages) and hand everything to the OS."""
        if self._pending:
            self._mcap.flush()  # finalises the chunk and flushes the stream
            self._file.flush()
            self._pending = 0
        self._last_flush = time.monotonic()

    @property
    def message_count(self) -> int:
        return sum(self.counts.values())

    def close(self, metadata: dict | None = None) -> None:
        """Write the run-end metadata, indexes and summary, and close the file."""
        if self.closed:
            return
        end = {"ended_ns": str(time.time_ns()), "message_count": str(self.message_count),
               "counts": json.dumps(self.counts, sort_keys=True),
               "undecodable": json.dumps(self.undecodable, sort_keys=True)}
        for k, v in (metadata or {}).items():
            end[str(k)] = v if isinstance(v, str) else json.dumps(v, sort_keys=True, default=str)
        self._mcap.add_metadata("pickassist.run_end", end)
        self._mcap.finish()
        self._file.close()
        self.closed = True

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
