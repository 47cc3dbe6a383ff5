"""Recording and replay of the bus in MCAP files.

- :class:`~pickassist.recording.writer.RecordingWriter` - one MCAP file per run: a channel
  per key, message encoding ``msgpack``, schema encoding ``jsonschema`` (from ``schemas/``),
  zstd chunks flushed at least once a second, run metadata.  Pure: no Zenoh.
- :func:`~pickassist.recording.reader.iter_messages` - a recording's decoded messages in
  log-time order (the Python replay API used by tests); :func:`~pickassist.recording.reader.summary`.
- :func:`~pickassist.recording.recover.recover` - rewrite a cut-off (recorder killed) or damaged
  file with every readable message.
- :func:`~pickassist.recording.replay.replay` - republish a recording with its original spacing.
- :func:`~pickassist.recording.export.export_json` - a json-encoded copy Foxglove can open.
"""

from pickassist.recording.reader import RecordedMessage, iter_messages, summary
from pickassist.recording.writer import RecordingWriter

__all__ = ["RecordedMessage", "RecordingWriter", "iter_messages", "summary"]
