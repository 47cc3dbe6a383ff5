"""Rewrite a cut-off recording whole (``pickassist record recover FILE``).

A recorder killed with SIGKILL leaves a file without summary and footer, possibly with a
half-written last chunk.  :func:`recover` reads every complete record
(:func:`pickassist.recording.reader.scan`: chunks are checked against their CRC) and writes
a new, complete MCAP file with the same schemas, channels, metadata and messages, then
replaces the original (or writes ``out``).
"""

from __future__ import annotations

import os
from pathlib import Path

from mcap.writer import CompressionType, Writer

from pickassist.paths import output_file
from pickassist.recording.reader import scan
from pickassist.recording.writer import LIBRARY, PROFILE


def recover(path: str | os.PathLike, out: str | os.PathLike | None = None) -> dict:
    """Rewrite ``path`` as a complete file; returns what was kept.

    Returns
    -------
    dict
        ``messages``, ``channels``, ``was_complete``, ``problem`` (why the scan stopped), ``out``.
    """
    src = Path(path)
    res = scan(src)
    dst = output_file(out) if out else src.with_name(src.name + ".recovering")
    with open(dst, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile=PROFILE, library=LIBRARY + " (recovered)")
        for md in res.metadata:
            w.add_metadata(md.name, dict(md.metadata))
        w.add_metadata("pickassist.recovered", {"source": src.name, "was_complete": str(res.complete),
                                                "problem": res.problem or "", "messages": str(len(res.messages))})
        sid_map = {0: 0}
        for sid, s in sorted(res.schemas.items()):
            sid_map[sid] = w.register_schema(s.name, s.encoding, s.data)
        cid_map = {}
        for cid, ch in sorted(res.channels.items()):
            cid_map[cid] = w.register_channel(ch.topic, ch.message_encoding, sid_map.get(ch.schema_id, 0),
                                              dict(ch.metadata))
        kept = 0
        for m in res.messages:
            if m.channel_id in cid_map:
                w.add_message(cid_map[m.channel_id], log_time=m.log_time, data=m.data,
                              publish_time=m.publish_time, sequence=m.sequence)
                kept += 1
        w.finish()
    if out is None:
        os.replace(dst, src)
        dst = src
    return {"out": str(dst), "messages": kept, "channels": len(res.channels), "was_complete": res.complete,
            "problem": res.problem, "chunks": res.chunks}
