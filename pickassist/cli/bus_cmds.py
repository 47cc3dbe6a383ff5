"""Bus and recording commands, in the habits of ``ros2 topic`` and ``dora topic``.

* ``pickassist record [-o FILE] [--namespace NS] [--seed NAME=INT] ...`` records the bus
  into one MCAP file (the recorder service in the foreground); ``pickassist record recover
  FILE [-o OUT]`` rewrites a cut-off or damaged recording with what is readable.
* ``pickassist replay FILE [--keys K ...] [--rate 1|max|X] [--namespace NS]`` republishes
  a recording with its original spacing.
* ``pickassist topics`` lists live keys with rates and publishers (from liveliness).
* ``pickassist echo KEY [--json] [--count N]`` prints decoded messages, one per line.
* ``pickassist hz KEY`` prints the receive rate of a key every second.
* ``pickassist info FILE.mcap`` prints channels, counts, time span, schemas, metadata.
* ``pickassist export FILE.mcap OUT.mcap`` writes a json-encoded copy Foxglove can open.

A damaged recording (cut off, or a chunk that fails its CRC check) is replayed, shown and
exported with the messages of its whole chunks, and a warning on stderr says what is
missing and where; one with no readable message (an empty file, one cut off in its first
chunk) is an error.  ``replay`` and ``export`` also refuse one with nothing of PickAssist
in it (a ROS recording, a json copy made by ``export``), and leave out and name the
channels that are not PickAssist's; ``info`` shows such a file (a json copy's channels,
counts and schemas) and exits 0.

Live commands connect as Zenoh clients (``config/client.json5``, ``--connect`` to
override).  ``replay``, ``topics``, ``echo`` and ``hz`` give up with an error if no router
answers within ``--wait`` seconds; ``record`` has no ``--wait``: like every service, it
waits for its router for as long as it takes (saying so while it waits).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import queue
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

from pickassist.bus import keys as bus_keys
from pickassist.bus.keys import parse_token
from pickassist.bus.codec import DecodeError, decode
from pickassist.bus.session import load_config, open_session
from pickassist.cli.arg_types import key_expr, namespace, positive
from pickassist.errors import UserError


def _bus_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="Zenoh configuration name or file (default client)")
    p.add_argument("--connect", default=None, help="router endpoint(s), e.g. tcp/127.0.0.1:7447")
    p.add_argument("--wait", type=positive(float), default=5.0, metavar="S",
                   help="seconds to wait for the router (default 5)")


def _session(args):
    return open_session(load_config(args.config, connect=args.connect), wait_s=args.wait)


def register(subparsers) -> None:
    from services.recorder.recorder import add_arguments as recorder_arguments

    p = subparsers.add_parser("record", help="record the bus into an MCAP file (or: record recover FILE)",
                              description="Record the bus (or one namespace) into one MCAP file per run.")
    recorder_arguments(p)
    p.set_defaults(func=_record)
    sub = p.add_subparsers(dest="record_command", metavar="ACTION")
    r = sub.add_parser("recover", help="rewrite a cut-off or damaged recording with what is readable",
                       description="Rewrite a recording whose recorder was killed (cut off) or that has "
                                   "chunks failing their CRC check as a complete file: every readable message "
                                   "is kept, damaged chunks are left out and reported (byte offset, messages "
                                   "lost).  In place, the damaged original is kept as FILE.damaged; a "
                                   "complete, undamaged file is left as it is (nothing to recover, nothing "
                                   "written), and a file with no readable message is refused and left as it is.")
    r.add_argument("file")
    r.add_argument("-o", "--out", dest="recover_out", default=None, help="write here instead of in place")
    r.add_argument("--force", dest="recover_force", action="store_true", help="overwrite -o if it exists (else refused)")
    r.set_defaults(func=_recover)

    p = subparsers.add_parser("replay", help="republish a recording with its original spacing",
                              description="Republish a recording with its original spacing.  A damaged "
                                          "recording is replayed without its unreadable chunks, with a warning; "
                                          "one with no readable message is refused.  Channels that hold no "
                                          "PickAssist bus messages (not msgpack, or a topic that is no bus key) "
                                          "are left out with a warning, and refused if that leaves none; so are "
                                          "--keys that match no channel.")
    p.add_argument("file")
    p.add_argument("--keys", nargs="+", type=key_expr, default=None, metavar="KEY",
                   help="key expressions to replay (default all)")
    p.add_argument("--rate", default="1", help="playback speed, 0.001 to 1000: 1 = real time, 2 = double; max = no waiting")
    p.add_argument("--namespace", type=namespace, default=None, help="republish under this namespace")
    _bus_args(p)
    p.set_defaults(func=_replay)

    p = subparsers.add_parser("topics", help="live keys with rates and publishers")
    p.add_argument("--namespace", type=namespace, default=None, help="only this namespace")
    p.add_argument("--duration", type=positive(float), default=2.0, metavar="S",
                   help="seconds to measure rates (default 2)")
    p.add_argument("--json", action="store_true", help="print JSON")
    _bus_args(p)
    p.set_defaults(func=_topics)

    p = subparsers.add_parser("echo", help="print decoded messages of a key, one per line")
    p.add_argument("key", type=key_expr, help="key expression, e.g. hands/right or cell1/camera/*/rgbd")
    p.add_argument("--json", action="store_true", help="full JSON (bytes as base64) with key and receive time")
    p.add_argument("--count", type=positive(int), default=None, metavar="N", help="exit after N messages")
    p.add_argument("--duration", type=positive(float), default=None, metavar="S", help="exit after S seconds")
    _bus_args(p)
    p.set_defaults(func=_echo)

    p = subparsers.add_parser("hz", help="receive rate of a key, every second")
    p.add_argument("key", type=key_expr)
    p.add_argument("--window", type=positive(int), default=1000, help="intervals kept for statistics (default 1000)")
    p.add_argument("--count", type=positive(int), default=None, metavar="N", help="exit after N reports")
    p.add_argument("--duration", type=positive(float), default=None, metavar="S", help="exit after S seconds")
    p.add_argument("--json", action="store_true", help="one JSON object per report")
    _bus_args(p)
    p.set_defaults(func=_hz)

    p = subparsers.add_parser("info", help="channels, counts, time span and schemas of a recording",
                              description="Channels, counts, time span and schemas of a recording, and what "
                                          "is damaged in it (a warning); a recording with no readable message "
                                          "is an error.")
    p.add_argument("file")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_info)

    p = subparsers.add_parser("export", help="json-encoded copy of a recording that Foxglove can open",
                              description="Write a json-encoded copy of a recording that Foxglove can open.  A "
                                          "damaged recording is exported without its unreadable chunks, with a "
                                          "warning; one with no readable message is refused, and so is one none "
                                          "of whose messages is a PickAssist message.")
    p.add_argument("file")
    p.add_argument("out")
    p.add_argument("--force", action="store_true", help="overwrite OUT if it exists (else refused)")
    p.add_argument("--no-images", action="store_true", help="no foxglove.CompressedImage channels")
    p.set_defaults(func=_export)


# --- record / recover ---------------------------------------------------------------
def _record(args) -> int:
    from services.recorder.recorder import from_args

    rec = from_args(args)
    print(json.dumps({"recording": str(rec.path)}), flush=True)
    return rec.run()


def _recover(args) -> int:
    from pickassist.paths import output_file, refuse_existing
    from pickassist.recording.recover import recover

    if args.recover_out:
        out = output_file(args.recover_out, "-o")  # the option named in the message
        if out.resolve() != Path(args.file).resolve():  # (that one recover refuses itself)
            refuse_existing(out, args.recover_force, "-o")
    res = recover(args.file, args.recover_out)
    if not res["rewritten"]:
        _warn(args, f"{args.file} is complete and undamaged: nothing to recover; it is left as it is"
                    + (f" and {args.recover_out} is not written" if args.recover_out else ""))
    for b in res["bad_chunks"]:
        _warn(args, f"{args.file}: left out the chunk at byte {b['offset']}: it {b['reason']} "
                    f"({b['messages']} messages lost)")
    if res["kept_original"]:
        _warn(args, f"the damaged original is kept as {res['kept_original']}")
    print(json.dumps(res))
    return 0


def _warn(args, text: str) -> None:
    print(f"pickassist {args.command}: warning: {text}", file=sys.stderr, flush=True)


def _readable(args, nothing_recorded_ok: bool = False):
    """The scan of ``args.file``: UserError if no message in it can be read, a warning on
    stderr if some cannot (the one notion of a damaged recording replay, info and export
    share).  ``nothing_recorded_ok``: a whole recording of no messages is no error (info)."""
    from pickassist.recording.reader import scan

    res = scan(args.file, keep_messages=False)
    if res.damaged or not nothing_recorded_ok:
        res.require_messages()
    if res.damaged:
        _warn(args, res.warning())
    return res


# --- replay -------------------------------------------------------------------------
RATE_RANGE = (1e-3, 1e3)
"""Playback speeds ``--rate`` takes: 1000 times slower to 1000 times faster (``max``: no
waiting).  Outside it a replay is not one a user meant: 1e-300 overflowed the sleep."""


def _rate(text: str) -> float | None:
    if text == "max":
        return None
    try:
        rate = float(text)
    except ValueError:
        rate = float("nan")
    low, high = RATE_RANGE
    if not low <= rate <= high:  # (NaN, inf and non-numbers too)
        raise UserError(f"--rate {text!r}: give a speed from {low:g} to {high:g} (1 = real time), "
                        f"or 'max' for no waiting")
    return rate


def _not_a_bus_key(topic: str) -> str | None:
    """Why a recorded topic cannot be published on, None if it can: a ROS topic
    (``/chatter``) was a ``zenoh.ZError`` traceback at its first message."""
    import zenoh

    from pickassist.bus.session import zenoh_reason

    if "*" in topic:
        return "a key expression with wildcards, not a key"
    try:
        zenoh.KeyExpr(topic)
    except zenoh.ZError as exc:
        return f"not a bus key ({zenoh_reason(exc)})"
    return None


def _replay_topics(args, res) -> set[str]:
    """The topics of ``args.file`` to replay: those of its channels that ``--keys`` selects
    (an error if it selects none) and that hold PickAssist bus messages on a bus key; the
    others are left out with a warning naming them, or refused if that leaves none (they
    were published, and rejected by every consumer, or a ZError traceback)."""
    from pickassist.bus.keys import key_matches
    from pickassist.recording.reader import channel_problem, describe_channels

    counts: dict[str, int] = defaultdict(int)  # (a foreign file may have a topic on two channels)
    problems: dict[str, str] = {}
    for cid, ch in res.channels.items():
        if res.channel_counts.get(cid):
            counts[ch.topic] += res.channel_counts[cid]
            why = channel_problem(ch) or _not_a_bus_key(ch.topic)
            if why:
                problems.setdefault(ch.topic, why)
    if args.keys:
        unmatched = [e for e in args.keys if not any(key_matches(e, t) for t in counts)]
        some = ", ".join(repr(t) for t in sorted(counts)[:8]) + (" ..." if len(counts) > 8 else "")
        if len(unmatched) == len(args.keys):  # (replayed 0 messages, exit 0)
            raise UserError(f"--keys {' '.join(args.keys)}: matches no channel of {args.file} (it has {some})")
        if unmatched:
            _warn(args, f"--keys {' '.join(unmatched)}: matches no channel of {args.file}")
        counts = {t: n for t, n in counts.items() if any(key_matches(e, t) for e in args.keys)}
    left_out = [(t, problems[t], n) for t, n in sorted(counts.items()) if t in problems]
    if len(left_out) == len(counts):
        raise UserError(f"{args.file}: nothing to replay: no channel holds PickAssist bus messages: "
                        f"{describe_channels(left_out)}")
    if left_out:
        _warn(args, f"{args.file}: left out {len(left_out)} channels that hold no PickAssist bus messages: "
                    f"{describe_channels(left_out)}")
    return set(counts) - set(problems)


def _replay(args) -> int:
    from pickassist.recording.replay import replay

    rate = _rate(args.rate)
    topics = _replay_topics(args, _readable(args))  # before connecting: the error names the file
    session = _session(args)
    pubs: dict = {}

    def put(key: str, payload: bytes) -> None:
        pub = pubs.get(key)
        if pub is None:
            pub = pubs[key] = session.declare_publisher(key)
        pub.put(payload)

    try:
        time.sleep(0.2)  # let the publishers' routes settle
        stats = replay(args.file, put, keys=args.keys, topics=topics, rate=rate, namespace=args.namespace)
    finally:
        session.close()
    print(json.dumps(stats))
    return 0


# --- live inspection -----------------------------------------------------------------
def _summarise(value, full: bool):
    """A message as JSON; bytes and raw arrays shortened unless ``full``."""
    from pickassist.recording.export import to_json_value

    if full:
        return to_json_value(value)
    if isinstance(value, dict):
        if set(value) == {"dtype", "shape", "data"} and isinstance(value.get("data"), bytes):
            return f"<array {value['dtype']} {value['shape']}>"
        return {k: _summarise(v, full) for k, v in value.items()}
    if isinstance(value, list):
        return [_summarise(v, full) for v in value]
    if isinstance(value, (bytes, bytearray)):
        return f"<{len(value)} bytes>"
    return value


def _subscribe(session, key_expr: str):
    q: queue.SimpleQueue = queue.SimpleQueue()
    # The callback only enqueues (never blocks, never calls Zenoh); the main thread prints.
    sub = session.declare_subscriber(key_expr, lambda s: q.put((time.time_ns(), str(s.key_expr), s.payload.to_bytes())))
    return sub, q


def _deadline(duration: float | None) -> float:
    return time.monotonic() + duration if duration is not None else float("inf")


def _echo(args) -> int:
    session = _session(args)
    try:
        sub, q = _subscribe(session, args.key)
        n = 0
        end = _deadline(args.duration)
        while (args.count is None or n < args.count) and time.monotonic() < end:
            try:
                recv_ns, key, payload = q.get(timeout=0.1)
            except queue.Empty:
                continue
            parsed = bus_keys.parse_key(key)
            try:
                if parsed is None:
                    raise DecodeError(f"key {key!r} is not a key of any message type")
                msg = decode(parsed.msg_type, payload)
            except DecodeError as exc:
                print(f"{key}: rejected: {exc.reason}", file=sys.stderr, flush=True)
                continue
            if args.json:
                line = json.dumps({"key": key, "recv_ns": recv_ns, "msg": _summarise(msg, True)}, allow_nan=False)
            else:
                line = f"{key}: {json.dumps(_summarise(msg, False), separators=(',', ':'))}"
            print(line, flush=True)
            n += 1
        sub.undeclare()
    finally:
        session.close()
    return 0


def _rate_stats(times: list[float]) -> dict:
    if len(times) < 2:  # no interval yet (one message so far): "window" counts intervals
        return {"rate_hz": 0.0, "min_s": None, "max_s": None, "std_s": None, "window": 0}
    dts = [b - a for a, b in zip(times, times[1:])]
    mean = sum(dts) / len(dts)
    return {"rate_hz": round(1.0 / mean, 3) if mean > 0 else float("inf"), "min_s": round(min(dts), 6),
            "max_s": round(max(dts), 6), "std_s": round(statistics.pstdev(dts), 6), "window": len(dts)}


def _hz(args) -> int:
    session = _session(args)
    try:
        sub, q = _subscribe(session, args.key)
        times: list[float] = []
        reports = 0
        end = _deadline(args.duration)
        next_report = time.monotonic() + 1.0
        while (args.count is None or reports < args.count) and time.monotonic() < end:
            try:
                recv_ns, _key, _payload = q.get(timeout=max(0.0, min(0.1, next_report - time.monotonic())))
                times.append(recv_ns / 1e9)
                del times[: max(0, len(times) - args.window - 1)]
            except queue.Empty:
                pass
            if time.monotonic() >= next_report:
                st = _rate_stats(times)
                if args.json:
                    print(json.dumps({"key": args.key, **st}), flush=True)
                elif st["window"] < 1:
                    print("no new messages", flush=True)
                else:
                    print(f"average rate: {st['rate_hz']:.3f}\n\tmin: {st['min_s']:.3f}s max: {st['max_s']:.3f}s "
                          f"std dev: {st['std_s']:.5f}s window: {st['window']}", flush=True)
                reports += 1
                next_report += 1.0
        sub.undeclare()
    finally:
        session.close()
    return 0


def topics(session, namespace: str | None = None, duration_s: float = 2.0) -> dict:
    """Live keys (rates, publishers) and services, from liveliness and a short subscription."""
    ns = bus_keys.check_namespace(namespace) if namespace else None
    sub, q = _subscribe(session, bus_keys.data_wildcard(ns))
    tokens = [str(r.ok.key_expr) for r in session.liveliness().get("**", timeout=max(1.0, duration_s / 2)) if r.ok]
    publishers: dict[str, set] = defaultdict(set)
    services = set()
    for t in tokens:
        parsed = parse_token(t)
        if parsed is None or (ns is not None and parsed[1] != ns):
            continue
        kind, tns, svc, key = parsed
        if kind == "alive":
            services.add(bus_keys.with_namespace(svc, tns))
        else:
            publishers[bus_keys.with_namespace(key, tns)].add(svc)
    end = time.monotonic() + duration_s
    counts: dict[str, int] = defaultdict(int)
    while time.monotonic() < end:
        try:
            _t, key, _p = q.get(timeout=0.05)
            counts[key] += 1
        except queue.Empty:
            pass
    sub.undeclare()
    rows = []
    for key in sorted(set(publishers) | set(counts)):
        parsed = bus_keys.parse_key(key)
        rows.append({"key": key, "msg_type": parsed.msg_type if parsed else None,
                     "rate_hz": round(counts.get(key, 0) / duration_s, 2), "publishers": sorted(publishers.get(key, ()))})
    return {"topics": rows, "services": sorted(services)}


def _topics(args) -> int:
    session = _session(args)
    try:
        res = topics(session, args.namespace, args.duration)
    finally:
        session.close()
    if args.json:
        print(json.dumps(res))
        return 0
    w = max([len(r["key"]) for r in res["topics"]] + [3])
    print(f"{'KEY':<{w}}  {'TYPE':<18} {'HZ':>8}  PUBLISHERS")
    for r in res["topics"]:
        print(f"{r['key']:<{w}}  {r['msg_type'] or '-':<18} {r['rate_hz']:>8.2f}  {', '.join(r['publishers']) or '-'}")
    print(f"services: {', '.join(res['services']) or '-'}")
    return 0


# --- files ----------------------------------------------------------------------------
def _iso(ns: int | None) -> str:
    if ns is None:
        return "-"
    return _dt.datetime.fromtimestamp(ns / 1e9, _dt.timezone.utc).isoformat(timespec="milliseconds")


def _info(args) -> int:
    from pickassist.recording.reader import summary

    _readable(args, nothing_recorded_ok=True)
    s = summary(args.file)
    if args.json:
        print(json.dumps(s))
        return 0
    print(f"file:      {s['file']} ({s['size_bytes']} bytes, {s['chunks']} chunks)")
    print(f"complete:  {'yes' if s['complete'] else 'no'}")
    if s["problem"]:
        print(f"damaged:   {s['problem']}")
    print(f"messages:  {s['messages']}")
    print(f"start:     {_iso(s['start_ns'])}\nend:       {_iso(s['end_ns'])}\nduration:  {s['duration_s']:.3f} s")
    w = max([len(c["key"]) for c in s["channels"]] + [3])
    print(f"channels:  {len(s['channels'])}")
    for c in s["channels"]:
        rate = f"{c['rate_hz']:.2f} Hz" if c["rate_hz"] else "-"
        print(f"  {c['key']:<{w}}  {c['count']:>8} msgs  {rate:>12}  {c['encoding']}  {c['schema'] or '(no schema)'}")
    print(f"schemas:   {len(s['schemas'])}")
    for sc in s["schemas"]:
        print(f"  {sc['name']} ({sc['encoding']}, {sc['bytes']} bytes)")
    run = s["metadata"].get("pickassist.run", {})
    for k in ("git_revision", "seeds", "namespace"):
        if k in run:
            print(f"{k + ':':<10} {run[k]}")
    return 0


def _export(args) -> int:
    from pickassist.recording.export import describe_left_out, export_json

    _readable(args)
    res = export_json(args.file, args.out, images=not args.no_images, force=args.force)
    if res["left_out"]:  # (counted in "skipped" only, without a word of which or why)
        _warn(args, f"{args.file}: left out {res['skipped']} messages that are not PickAssist messages: "
                    f"{describe_left_out(res['left_out'])}")
    print(json.dumps(res))
    return 0
