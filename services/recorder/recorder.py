"""Recorder: a :class:`~pickassist.bus.runtime.Service` feeding a
:class:`~pickassist.recording.writer.RecordingWriter`.

The Zenoh callback only queues ``(receive time, key, payload)`` (runtime); the service
thread writes them in arrival order, and a timer closes the open chunk at least every
``flush_interval_s`` so a SIGKILL loses at most about that much.  Log time is the receive
time; publish time is the message's ``stamp_ns``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import sys
import time
from pathlib import Path

import json5

from pickassist.bus.runtime import STOP_DEADLINE_S, Service
from pickassist.bus.session import json5_reason, load_config, public_config
from pickassist.errors import UserError
from pickassist.paths import input_file, output_file, output_folder, read_text, refuse_existing
from pickassist.recording.reader import part_path
from pickassist.recording.writer import RecordingWriter

#: Queue depth between Zenoh and the writer (messages); overflow is counted as dropped.
QUEUE_DEPTH = 1_000_000
#: Samples Zenoh itself may hold for the recorder before it applies back-pressure.
ZENOH_FIFO = 200_000

STOP_DRAIN_S = 2.5
"""On stop, the recorder writes what it still holds for at most this long after the stop
began, then closes the file (summary, footer) and counts the rest as unwritten: well inside
:data:`~pickassist.bus.runtime.STOP_DEADLINE_S`, whose exit would cut the file before its
summary (with up to :data:`QUEUE_DEPTH` messages queued, the drain could outlast it)."""


def default_path(directory: str | os.PathLike = "runs", namespace: str | None = None) -> Path:
    """``runs/<namespace or all>-<UTC time>.mcap``, or ``...-2.mcap`` and on if that exists
    (a recorder restarted within the same second)."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    return next_free(Path(directory) / f"{(namespace or 'all').replace('/', '_')}-{stamp}.mcap")


def next_free(path: str | os.PathLike) -> Path:
    """``path`` if no file is there, else ``<stem>-2<suffix>``, ``-3`` and on: the first
    name not taken (the parts of a run whose recorder was restarted:
    :func:`pickassist.recording.reader.recording_parts` finds them again)."""
    k = 1
    while part_path(path, k).exists():
        k += 1
    return part_path(path, k)


class Recorder:
    """Record the bus into ``path``.

    Parameters
    ----------
    path : path
        Output MCAP file.
    config : str, path or dict, optional
        Zenoh configuration (default ``config/client.json5``).
    namespace : str, optional
        Record only this namespace (default: every key).
    metadata : dict, optional
        Run configuration, seeds, ... stored in the ``pickassist.run`` metadata record.
    flush_interval_s : float
        Longest time a message waits before its chunk reaches the OS.
    """

    def __init__(self, path, config=None, namespace: str | None = None, metadata: dict | None = None,
                 flush_interval_s: float = 0.5, connect=None):
        self.service = Service("recorder", config, namespace=namespace or "", connect=connect)
        meta = {"namespace": namespace or "", "zenoh_config": public_config(self.service.config), **(metadata or {})}
        self.writer = RecordingWriter(path, meta, flush_interval_s=flush_interval_s)
        self.path = self.writer.path
        self._sub = self.service.subscribe("**", self._on_message, raw=True, depth=QUEUE_DEPTH,
                                           channel=ZENOH_FIFO)
        self.service.every(min(0.1, flush_interval_s / 2), self.writer.maybe_flush)
        self.service.on_close(self._finish)

    def _on_message(self, payload: bytes, key: str, recv_ns: int) -> None:
        self.writer.write(key, payload, recv_ns)

    def _finish(self) -> None:
        """On stop, before the session closes: write what came in before the stop, close
        the file.  (A cell run's recorder hung in its stop until the launcher killed it,
        and the recording lost its last half second: the task's last status.)"""
        if self.writer.closed:
            return
        began = self.service.stop_began_mono or time.monotonic()
        unwritten = self.service.dispatch_pending(self._sub, until_mono=began + STOP_DRAIN_S)
        self.writer.close({"dropped": self.service.counters.total("dropped"), "unwritten": unwritten})
        if unwritten:
            self.service.report("warning", "unwritten_at_stop",
                                f"{unwritten} messages received before the stop left unwritten: the file is "
                                f"closed {STOP_DRAIN_S:g} s after the stop, within its {STOP_DEADLINE_S:g} s "
                                f"deadline ({self.writer.message_count} written)", count=unwritten)
        if not self.service.wait_ready(0):
            # Never connected (no router, a bad configuration): nothing was recorded, and the
            # empty file left at --out would refuse the retry ("exists").
            self.path.unlink(missing_ok=True)
            self.service.log.info("never connected: removed %s (nothing recorded)", self.path)
            return
        self.service.log.info("wrote %d messages to %s", self.writer.message_count, self.path)

    def run(self, install_signals: bool = True) -> int:
        try:
            return self.service.run(install_signals=install_signals)
        finally:
            self._finish()  # (done already unless the service never got to close)

    def start(self, wait_ready_s: float | None = 10.0) -> "Recorder":
        import threading
        self._thread = threading.Thread(target=self.run, kwargs={"install_signals": False}, daemon=True)
        self._thread.start()
        if wait_ready_s is not None and not self.service.wait_ready(wait_ready_s):
            raise TimeoutError("recorder did not connect")
        return self

    def stop(self, join_s: float = 10.0) -> None:
        self.service.stop()
        t = getattr(self, "_thread", None)
        if t is not None:
            t.join(join_s)


def _pairs(items: list[str], what: str, as_int: bool = False) -> dict:
    out, given = {}, {}
    for item in items or []:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise UserError(f"{what} {item!r} must look like NAME=VALUE")
        if name in given:  # (the last one was kept without a word)
            raise UserError(f"{what} {name!r} given twice ({given[name]!r} and {item!r}): give each name once")
        given[name] = item
        if as_int:
            try:
                value = int(value)
            except ValueError:
                raise UserError(f"{what} {item!r}: value must be an integer") from None
        out[name] = value
    return out


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("-o", "--out", help="output file (default DIR/<namespace or all>-<UTC time>.mcap, DIR from "
                                        "--dir, a / in the namespace written _; -2, -3, ... if taken)")
    keep = ap.add_mutually_exclusive_group()
    keep.add_argument("--force", action="store_true", help="overwrite --out if it exists (else refused)")
    keep.add_argument("--next-free", action="store_true",
                      help="if --out exists, write <stem>-2.mcap (or -3, ...) beside it instead: a recorder "
                           "restarted by the launcher keeps what it recorded before")
    ap.add_argument("--dir", default="runs", help="directory for the default file name (default %(default)s)")
    ap.add_argument("--namespace", default=None, help="record only this namespace (default: everything)")
    ap.add_argument("--config", default=None, help="Zenoh configuration name or file (default client)")
    ap.add_argument("--connect", default=None, help="connect endpoint(s), e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--seed", action="append", default=[], metavar="NAME=INT", help="a seed of this run (repeatable)")
    ap.add_argument("--meta", action="append", default=[], metavar="KEY=VALUE", help="extra run metadata (repeatable)")
    ap.add_argument("--run-config", default=None, metavar="FILE", help="JSON/JSON5 run configuration to store")
    ap.add_argument("--flush-interval", type=float, default=0.5, metavar="S",
                    help="close a chunk at least this often, in (0, 1] s (default %(default)s s)")


def from_args(args: argparse.Namespace) -> Recorder:
    meta: dict = _pairs(args.meta, "--meta")
    meta["seeds"] = _pairs(args.seed, "--seed", as_int=True)
    if args.run_config:
        p = input_file(args.run_config, "--run-config")
        try:
            meta["run_config"] = json5.loads(read_text(p, f"--run-config {p}"))
        except ValueError as exc:
            raise UserError(f"--run-config {p}: {json5_reason(exc)}") from None
    if not 0 < args.flush_interval <= 1.0:
        raise UserError(f"--flush-interval must be in (0, 1] seconds, got {args.flush_interval:g}")
    if args.out:
        path = output_file(args.out, "--out")
    else:
        path = default_path(output_folder(args.dir, "--dir"), args.namespace)
    if args.next_free:
        path = next_free(path)
    else:
        refuse_existing(path, args.force)
    cfg = load_config(args.config, connect=args.connect)
    return Recorder(path, cfg, namespace=args.namespace, metadata=meta, flush_interval_s=args.flush_interval)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.recorder",
                                 description="Record the bus (or one namespace) into one MCAP file.")
    add_arguments(ap)
    args = ap.parse_args(argv)
    try:
        rec = from_args(args)
        print(json.dumps({"recording": str(rec.path)}), flush=True)
        return rec.run()  # (Zenoh refuses a listening port in use only when the session opens)
    except UserError as exc:
        print(f"recorder: error: {exc}", file=sys.stderr, flush=True)
        return 2
