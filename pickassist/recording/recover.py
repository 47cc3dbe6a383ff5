"""Rewrite a cut-off or damaged recording whole (``pickassist record recover FILE``).

A recorder killed with SIGKILL leaves a file without summary and footer, possibly with a
half-written last chunk; a disk error can leave a chunk that fails its CRC check.
:func:`recover` reads every whole record (:func:`pickassist.recording.reader.scan`: a chunk
that fails its CRC check is left out and the scan goes on with the next) and writes a new,
complete MCAP file with the same profile, schemas, channels, metadata, attachments and
the readable messages, then replaces the original (or writes ``out``).

It never leaves less than there was: a file with no readable message is refused and left
as it is, a complete and undamaged one is left as it is too (nothing to recover: a
rewrite would only lose what this module does not copy), and a file recovered in place
is kept beside the recovered one as ``<name>.damaged`` (the bytes of a chunk left out,
or of a half-written last one, may still be worth something).
"""

from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path

from mcap.writer import CompressionType, Writer

from pickassist.errors import UserError
from pickassist.paths import os_reason, output_file, refuse_special
from pickassist.recording.reader import ScanResult, scan
from pickassist.recording.writer import LIBRARY, create_file


def recover(path: str | os.PathLike, out: str | os.PathLike | None = None) -> dict:
    """Rewrite ``path`` as a complete file (or write it to ``out``); returns what was kept.

    UserError, with ``path`` left as it is, if nothing in it is readable, or if the
    recovered file cannot be written.

    Returns
    -------
    dict
        ``messages`` kept, ``channels``, ``was_complete``, ``problem`` (what was wrong, None
        if nothing), ``chunks`` read, ``bad_chunks`` left out (offset, reason, messages),
        ``kept_original`` (where the damaged original went, or None), ``out`` (None if
        nothing was written) and ``rewritten`` (False for a complete, undamaged file).
    """
    src = Path(path)
    res = scan(src)
    if not res.messages:
        raise UserError(f"{src}: nothing to recover: {res.problem or 'the recording holds no messages'}; "
                        f"the file is left as it is")
    summary = {"messages": len(res.messages), "channels": len(res.channels), "was_complete": res.complete,
               "problem": res.problem, "chunks": res.chunks, "bad_chunks": [asdict(b) for b in res.bad_chunks]}
    if not res.damaged:  # (it was rewritten, losing a ROS profile and the attachments, no copy kept)
        return {"out": None, **summary, "kept_original": None, "rewritten": False}
    if out is not None and Path(out).exists() and Path(out).resolve() == src.resolve():
        raise UserError(f"{out}: that is the recording being recovered; leave out -o to recover it in place")
    dst = refuse_special(output_file(out)) if out is not None else src
    # in place, the original is always kept (a cut-off one was replaced without a copy)
    backup = src.with_name(src.name + ".damaged") if out is None else None
    if backup is not None and backup.exists():
        raise UserError(f"{src}: {backup} exists (kept by an earlier recovery); "
                        f"give -o OUT to recover into another file")
    tmp = dst.with_name(dst.name + ".recovering")
    hint = "; give -o OUT in a folder you can write" if out is None else ""
    try:
        kept = _write(res, create_file(tmp, named=str(dst), hint=hint))
        if backup is not None:
            _keep(src, backup)
        os.replace(tmp, dst)
    finally:
        tmp.unlink(missing_ok=True)
    return {"out": str(dst), **summary, "messages": kept, "kept_original": str(backup) if backup else None,
            "rewritten": True}


def _keep(src: Path, backup: Path) -> None:
    """``src`` also as ``backup`` (a hard link: instant, and the original's bytes stay)."""
    try:
        os.link(src, backup)
    except OSError as exc:
        raise UserError(f"{src}: cannot keep the damaged original as {backup} ({os_reason(exc)}); "
                        f"give -o OUT to recover into another file") from None


def _write(res: ScanResult, f) -> int:
    """The scanned records as a complete MCAP file in ``f``; returns the messages written."""
    with f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile=res.profile, library=LIBRARY + " (recovered)")  # (a ROS one stays ROS)
        for md in res.metadata:
            w.add_metadata(md.name, dict(md.metadata))
        w.add_metadata("pickassist.recovered", {"source": res.path.name, "was_complete": str(res.complete),
                                                "problem": res.problem or "", "messages": str(len(res.messages))})
        sid_map = {0: 0}
        for sid, s in sorted(res.schemas.items()):
            sid_map[sid] = w.register_schema(s.name, s.encoding, s.data)
        cid_map = {}
        for cid, ch in sorted(res.channels.items()):
            cid_map[cid] = w.register_channel(ch.topic, ch.message_encoding, sid_map.get(ch.schema_id, 0),
                                              dict(ch.metadata))
        for a in res.attachments:
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        kept = 0
        for m in res.messages:
            if m.channel_id in cid_map:
                w.add_message(cid_map[m.channel_id], log_time=m.log_time, data=m.data,
                              publish_time=m.publish_time, sequence=m.sequence)
                kept += 1
        w.finish()
    return kept
