"""A hand sample to its plan/robot through the router, with the whole cell running.

Issue target: p99 <= 5 ms from a ``hands/right`` sample to the ``plan/robot`` computed
from it, with every service of the cell running (world renderer, tracker, obstacle,
grasp, predictor, executor, recorder).

Each run brings the whole cell up as ``pickassist scenario`` does (the launcher, its
embedded router, one child process per service, a held-out person played by the world)
and stops it shortly after the person's motion ends.  A probe process (:func:`probe_main`,
at SCHED_FIFO 30 where permitted, whatever the setting under test) subscribes to
``hands/*`` and ``plan/robot`` through the launcher's router and stamps each sample on
arrival.  A plan's latency is its arrival time minus the arrival time of the hand
sample its ``inputs[0]`` names (key and seq): the predictor's whole path, router →
predictor (wake-up, decode, core, encode) → router; the router → probe hop is in both
stamps and cancels.  The recorder's receive times, the previous figure, are also given;
the recorder runs at a lower priority, so they carry its own scheduling delay as well
(under real-time scheduling it is often served after both samples have arrived).

Breakdown per plan: ``compute`` is the predictor core's time from that hand sample to
its plan (the core yields the plan first, the service publishes it at once), measured
afterwards in this process by feeding the run's recorded hand and obstacle messages to
a fresh :class:`~pickassist.predictor_core.PredictorCore` (the replay regression's
order; it must reproduce the run's plans exactly, ``replay_exact``), the minimum over
``--replays`` replays (the work itself, without contention); ``codec`` the decode of
the hand sample plus the encode of the plan; ``bus_sched`` = latency - compute - codec:
routing, the predictor's wake-up and waiting for a core.

``hand_interval`` is the time between consecutive ``hands/right`` samples at the router:
a setting that starves the world's cameras shows there (fewer, later hand samples).

``--niceness`` and ``--realtime`` (``off``, ``on`` or ``both``) choose the settings
compared: every service at one priority or at :data:`pickassist.cell.CELL_NICENESS`, and
the hand path fair-scheduled or at :data:`pickassist.cell.CELL_REALTIME`'s SCHED_FIFO
priorities (:mod:`pickassist.realtime`).  The default runs the niceness table with
real-time scheduling off (the "before") and on, alternated in ABBA order so both see
the same machine load.  Prints one JSON object, a summary per setting
(``nice_on_rt_off``, ...).

    python benchmarks/bench_cell_latency.py [--tasks all|OCWC,...] [--runs 1] [--realtime both]
    python benchmarks/bench_cell_latency.py --recording RUN.mcap   # recorder times only
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from pickassist.bus.keys import key_for, parse_key, subscription_key
from pickassist.recording.reader import iter_messages

TARGET_P99_MS = 5.0
PERCENTILES = (50, 90, 99)


def stats(values_ms) -> dict:
    """n, mean, p50/p90/p99 and max of a list of milliseconds (n only when empty)."""
    a = np.asarray(values_ms, dtype=float)
    if a.size == 0:
        return {"n": 0}
    out = {"n": int(a.size), "mean_ms": float(a.mean())}
    out.update({f"p{p}_ms": float(np.percentile(a, p)) for p in PERCENTILES})
    out["max_ms"] = float(a.max())
    return out


# --------------------------------------------------------------------------- measurements

HANDS = subscription_key("hand_observation")  # every hand's key (hands/*)
PLAN = key_for("robot_plan")


def _msg_type(key: str) -> str | None:
    """The message type of a concrete key (whatever its namespace), None for another key."""
    parsed = parse_key(key)
    return parsed.msg_type if parsed else None


def recorder_latencies(recording: str) -> dict[tuple[str, int], float]:
    """(hand key, hand seq) → plan/robot receive time minus that hand sample's receive
    time, both as the recorder logged them (ms)."""
    hands: dict[tuple[str, int], int] = {}
    out = {}
    for m in iter_messages(recording, keys=[HANDS, PLAN], skip_invalid=True):
        if m.msg_type == "hand_observation":
            hands[(m.key, m.message["seq"])] = m.log_time_ns
        else:
            src = m.message["inputs"][0]
            t = hands.get((src["key"], src["seq"]))
            if t is not None:
                out[(src["key"], src["seq"])] = (m.log_time_ns - t) * 1e-6
    return out


def _replay_inputs(recording: str):
    """The run's hand samples in the order the predictor handled them, each with the
    obstacle message it had (as :func:`pickassist.regression.replay_predictor` orders them)."""
    hands, obstacles, obstacle_for = [], {}, {}
    for m in iter_messages(recording, keys=[HANDS, key_for("obstacle"), key_for("human_prediction")],
                           skip_invalid=True):
        if m.msg_type == "hand_observation":
            hands.append((m.key, m.message, m.payload))
        elif m.msg_type == "obstacle":
            obstacles[m.message["seq"]] = (m.key, m.message)
        else:
            ins = m.message["inputs"]
            obs = [i["seq"] for i in ins if _msg_type(i["key"]) == "obstacle"]
            if obs:
                obstacle_for[(ins[0]["key"], ins[0]["seq"])] = obs[0]
    hands.sort(key=lambda h: (h[0], h[1]["seq"]))
    return hands, obstacles, obstacle_for


def compute_times(recording: str, model: str, replays: int = 3) -> dict[tuple[str, int], dict]:
    """Per hand sample that produced a plan: the core's time until it yields the plan (min
    over ``replays`` fresh replays; the service publishes each output as the core yields
    it) and the codec time on the plan's path (decode of the sample, encode of the
    outputs up to the plan), in ms."""
    from pickassist.bus.codec import decode, encode
    from pickassist.bus.schemas import SCHEMA_VERSION, compile_all
    from pickassist.models import load_model
    from pickassist.predictor_core import PredictorCore

    compile_all()  # as every service does at start, off the hot path
    models, _ = load_model(model)
    hands, obstacles, obstacle_for = _replay_inputs(recording)
    best: dict[tuple[str, int], float] = {}
    codec: dict[tuple[str, int], float] = {}
    for r in range(replays):
        core = PredictorCore(models)
        current = None
        for key, msg, payload in hands:
            want = obstacle_for.get((key, msg["seq"]))
            if want is not None and want != current and want in obstacles:
                core.on_obstacle(obstacles[want][1], obstacles[want][0])
                current = want
            out, dt = [], None
            t0 = time.perf_counter_ns()
            outputs = core.outputs(msg, key)
            for msg_type, o in outputs:
                out.append((msg_type, o))
                if msg_type == "robot_plan":
                    dt = (time.perf_counter_ns() - t0) * 1e-6
                    break
            for _ in outputs:  # the rest of the sample (off the plan's path)
                pass
            if dt is None:
                continue
            k = (key, msg["seq"])
            best[k] = min(dt, best.get(k, dt))
            if r == 0:
                t0 = time.perf_counter_ns()
                decode("hand_observation", payload)
                for i, (msg_type, o) in enumerate(out):
                    encode(msg_type, dict(o, seq=i, schema_version=SCHEMA_VERSION))
                codec[k] = (time.perf_counter_ns() - t0) * 1e-6
    return {k: {"compute_ms": v, "codec_ms": codec[k]} for k, v in best.items()}


PROBE_PRIORITY = 30
"""SCHED_FIFO priority of the probe process (above every service's): the stopwatch must not
wait for a core, whatever the setting under test."""


def probe_main(port: int, out_path: str) -> int:
    """The probe process: stamps ``hands/*``, ``plan/robot`` and ``sim/truth`` samples on
    arrival (``time.monotonic_ns``) and writes them to ``out_path`` (msgpack) on SIGTERM.

    A process of its own with one session to the router: both samples of a pair reach it
    over the same link, so the link's one receive thread stamps them in the order the
    router sent them, and no other Python thread holds the interpreter lock when they
    come (an in-process probe on the launcher's router session competed for it with the
    launcher's threads and, at real-time priority, stamped some plans before their hand
    samples).  Prints ``ready``, then ``person_end <monotonic ns>`` once the person's
    motion has ended (sim/truth phase 1).
    """
    import signal

    import msgpack

    from pickassist.bus.codec import decode
    from pickassist.bus.session import client_config, open_session
    from pickassist.realtime import RealtimeNotPermitted, raise_threads
    from pickassist.signal_flag import SignalFlag

    session = open_session(client_config(port, name="client"), wait_s=10.0)
    if session is None:
        print("error: no router", flush=True)
        return 1
    samples: list = []
    newest_truth: list = [None]  # kept raw: decoded off the receive thread that stamps

    def on_sample(sample):
        samples.append((time.monotonic_ns(), str(sample.key_expr), sample.payload.to_bytes()))

    def on_truth(sample):
        newest_truth[0] = sample.payload.to_bytes()

    def person_ended() -> bool:
        payload, newest_truth[0] = newest_truth[0], None
        if payload is None:
            return False
        try:
            m = decode("sim_truth", payload)
        except Exception:  # noqa: BLE001 - a bad truth message only delays the stop
            return False
        return m.get("phase") is not None and m["phase"] >= 1.0

    subs = [session.declare_subscriber(HANDS, on_sample),
            session.declare_subscriber(PLAN, on_sample),
            session.declare_subscriber(key_for("sim_truth"), on_truth)]
    try:
        raise_threads(PROBE_PRIORITY)
        print(f"scheduling SCHED_FIFO {PROBE_PRIORITY}", flush=True)
    except RealtimeNotPermitted as exc:
        print(f"scheduling normal ({exc.strerror})", flush=True)
    stop = SignalFlag()  # (stop.set() in the handler could hang inside stop.wait())
    signal.signal(signal.SIGTERM, lambda *_: stop.raise_from_signal())
    print("ready", flush=True)
    ended = False
    while not stop.wait(0.1):
        if not ended and person_ended():
            ended = True
            print(f"person_end {time.monotonic_ns()}", flush=True)
    for sub in subs:
        sub.undeclare()
    session.close()
    with open(out_path, "wb") as f:
        f.write(msgpack.packb(list(samples), use_bin_type=True))
    return 0


class Probe:
    """The probe process (:func:`probe_main`) started against the launcher's router."""

    def __init__(self, port: int, out_path: Path):
        import subprocess

        self.out_path = out_path
        self.samples: list[tuple[int, str, bytes]] = []
        self.person_end_mono: float | None = None
        self.scheduling = None
        self._ready = threading.Event()
        self.proc = subprocess.Popen([sys.executable, __file__, "--probe", str(port), str(out_path)],
                                     stdout=subprocess.PIPE, text=True, bufsize=1)
        threading.Thread(target=self._read, daemon=True, name="probe-out").start()
        if not self._ready.wait(30.0):
            self.close()
            raise RuntimeError("the probe process did not come up in 30 s")

    def _read(self) -> None:
        for line in self.proc.stdout:
            word, _, rest = line.strip().partition(" ")
            if word == "ready":
                self._ready.set()
            elif word == "scheduling":
                self.scheduling = rest
            elif word == "person_end":
                self.person_end_mono = int(rest) * 1e-9  # time.monotonic() is the same clock

    def close(self) -> None:
        """Stop the probe (by its PID) and load what it stamped."""
        import msgpack

        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except Exception:  # noqa: BLE001 - a stuck probe is killed; its samples are lost
            self.proc.kill()
            self.proc.wait()
        if self.out_path.exists():
            self.samples = [(int(t), k, bytes(p)) for t, k, p in
                            msgpack.unpackb(self.out_path.read_bytes(), raw=False)]

    def latencies(self) -> dict[tuple[str, int], float]:
        """(hand key, hand seq) → plan arrival minus that hand sample's arrival (ms)."""
        return match_latencies(list(self.samples))


def match_latencies(samples: list[tuple[int, str, bytes]]) -> dict[tuple[str, int], float]:
    """Pair each plan/robot with the hand sample its ``inputs[0]`` names.

    ``samples`` are ``(arrival ns, key, payload)`` in arrival order; returns (hand key,
    hand seq) → plan arrival minus hand arrival (ms).  Plans whose hand sample was not
    seen (the probe subscribed late) are left out.
    """
    from pickassist.bus.codec import decode

    hands, out = {}, {}
    for t, key, payload in samples:
        if _msg_type(key) == "hand_observation":
            hands[(key, decode("hand_observation", payload)["seq"])] = t
        else:
            src = decode("robot_plan", payload)["inputs"][0]
            t_hand = hands.get((src["key"], src["seq"]))
            if t_hand is not None:
                out[(src["key"], src["seq"])] = (t - t_hand) * 1e-6
    return out


def _proc_stat(pid: int) -> list[str] | None:
    """Fields of /proc/<pid>/stat after the command name (field 3 onwards)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None


def cpu_seconds(pids: list[int]) -> dict[int, float]:
    """User + system CPU time so far (s) of each process and all its descendants (the
    world's render workers, for one), from /proc."""
    parent, cpu = {}, {}
    for entry in os.listdir("/proc"):
        if entry.isdigit() and (f := _proc_stat(int(entry))) is not None:
            parent[int(entry)] = int(f[1])
            cpu[int(entry)] = (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    out = {}
    for pid in pids:
        total = 0.0
        for p, c in cpu.items():
            q = p
            while q > 1 and q != pid:
                q = parent.get(q, 0)
            if q == pid:
                total += c
        out[pid] = total
    return out


def setting_label(niceness: bool, realtime: bool) -> str:
    return f"nice_{'on' if niceness else 'off'}_rt_{'on' if realtime else 'off'}"


def run_cell(task: str, seed: int, niceness: bool, out_dir: Path, model: str, tail_s: float,
             replays: int, table: dict | None = None, realtime: bool = False) -> dict:
    """One whole-cell run of ``task``'s scenario; its latencies and their breakdown."""
    from pickassist.cell import CELL_SERVICES, CellOptions
    from pickassist.cli.scenario_cmd import _scenario_doc
    from pickassist.launcher import Launcher
    from pickassist.regression import replay_predictor

    run_dir = out_dir / f"{task}-s{seed}-{setting_label(niceness, realtime)}"
    run_dir.mkdir(parents=True, exist_ok=True)
    scenario = run_dir / "scenario.json"
    scenario.write_text(json.dumps(_scenario_doc(task, seed, None, None), indent=2) + "\n")
    recording = run_dir / "run.mcap"
    opts = CellOptions(scenario=str(scenario.resolve()), model=model, record_file=str(recording.resolve()),
                       seed=seed)
    load_before = os.getloadavg()
    t0 = time.monotonic()
    with open(run_dir / "cell.log", "w") as log:
        launcher = Launcher(list(CELL_SERVICES), opts, port=0, out=log,
                            niceness=table if niceness else {}, realtime=None if realtime else {}).start()
        cpu = {}
        # Subscribed before the services come up: on a loaded machine the world's person
        # may start (12 s after its first frame) before the slowest service is alive.
        probe = None
        try:
            probe = Probe(launcher.port, run_dir / "probe.msgpack")
            ok, alive_s, seen = launcher.wait_alive(timeout_s=30.0)
            while time.monotonic() - t0 < 120.0:
                launcher.poll()
                if probe.person_end_mono is not None and time.monotonic() - probe.person_end_mono > tail_s:
                    break
                time.sleep(0.1)
            live = [c for c in launcher.children if c.proc is not None]
            by_pid = cpu_seconds([c.proc.pid for c in live])
            cpu = {c.name: by_pid[c.proc.pid] for c in live}
        finally:
            if probe is not None:
                probe.close()
            launcher.stop()
    wall_s = time.monotonic() - t0
    load_after = os.getloadavg()
    lat = probe.latencies()
    rec = recorder_latencies(str(recording))
    comp = compute_times(str(recording), model, replays)
    samples = []
    for k, ms in sorted(lat.items(), key=lambda kv: kv[0][1]):
        c = comp.get(k)
        samples.append({"seq": k[1], "latency_ms": ms, "recorder_latency_ms": rec.get(k),
                        "compute_ms": None if c is None else c["compute_ms"],
                        "codec_ms": None if c is None else c["codec_ms"]})
    n_plans = sum(1 for _ in iter_messages(str(recording), keys=[PLAN], decode=False))
    # The camera → hands/right rate the cell kept up (a starved world renders fewer frames).
    hand_arrivals = [t for t, key, _ in probe.samples if _msg_type(key) == "hand_observation"]
    return {"task": task, "seed": seed, "niceness": "on" if niceness else "off",
            "realtime": "on" if realtime else "off", "setting": setting_label(niceness, realtime),
            "plans_recorded": n_plans, "plans_paired": len(lat),
            "services_alive_s": alive_s if ok else None, "person_ended": probe.person_end_mono is not None,
            "probe_scheduling": probe.scheduling,
            "wall_s": wall_s, "load_avg_before": list(load_before), "load_avg_after": list(load_after),
            "cpu_s": cpu, "replay_exact": replay_predictor(recording, model).ok,
            "recording": str(recording), "samples": samples,
            "hand_gaps_ms": (np.diff(hand_arrivals) * 1e-6).tolist()}


def summarise(runs: list[dict]) -> dict:
    """Latency, recorder latency, compute, codec and bus/scheduling statistics over runs."""
    s = [x for r in runs for x in r["samples"]]
    full = [x for x in s if x["compute_ms"] is not None]
    out = {"runs": len(runs), "latency": stats([x["latency_ms"] for x in s]),
           "recorder_latency": stats([x["recorder_latency_ms"] for x in s if x["recorder_latency_ms"] is not None]),
           "compute": stats([x["compute_ms"] for x in full]),
           "codec": stats([x["codec_ms"] for x in full]),
           "bus_sched": stats([x["latency_ms"] - x["compute_ms"] - x["codec_ms"] for x in full]),
           "plans_paired": sum(r["plans_paired"] for r in runs),
           "hand_interval": stats([g for r in runs for g in r["hand_gaps_ms"]]),
           "load_avg_1min": [r["load_avg_before"][0] for r in runs],
           "replay_exact": all(r["replay_exact"] for r in runs)}
    lat = out["latency"]
    out["met"] = lat["n"] > 0 and lat["p99_ms"] <= TARGET_P99_MS
    cpu: dict[str, float] = {}
    for r in runs:
        for name, v in r["cpu_s"].items():
            cpu[name] = cpu.get(name, 0.0) + (v or 0.0) / max(r["wall_s"], 1e-9) / len(runs)
    # CPU seconds per wall second of the run (start-up included), children included.
    out["cpu_share_of_one_core"] = {k: round(v, 3) for k, v in cpu.items()}
    return out


def main(argv: list[str] | None = None) -> int:
    from pickassist.cli.scenario_cmd import SCENARIO_FILES

    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--probe"]:
        return probe_main(int(argv[1]), argv[2])

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", default=None,
                    help="only measure an existing recording (recorder receive times)")
    ap.add_argument("--tasks", default="all", help=f"comma-separated, of {', '.join(SCENARIO_FILES)}, or all")
    ap.add_argument("--runs", type=int, default=1, help="seeds per task and setting")
    ap.add_argument("--seed", type=int, default=0, help="first seed (held-out person 1000 + seed)")
    ap.add_argument("--niceness", choices=["off", "on", "both"], default="on")
    ap.add_argument("--realtime", choices=["off", "on", "both"], default="both",
                    help="the hand path at pickassist.cell.CELL_REALTIME's SCHED_FIFO priorities")
    ap.add_argument("--table", type=json.loads, default=None,
                    help='niceness table of the "on" runs as JSON (default pickassist.cell.CELL_NICENESS), '
                         'e.g. \'{"grasp": 10, "predictor": -5}\'')
    ap.add_argument("--model", default="out/model.msgpack")
    ap.add_argument("--tail", type=float, default=2.0, help="seconds to keep running after the person stops")
    ap.add_argument("--replays", type=int, default=3, help="in-process replays for the compute time")
    ap.add_argument("--out", type=Path, default=None, help="run folders (default: a temporary one)")
    ap.add_argument("--samples", action="store_true", help="include every sample in the output")
    args = ap.parse_args(argv)
    result = {"benchmark": "cell_latency", "target_p99_ms": TARGET_P99_MS, "cpus": os.cpu_count()}
    if args.recording is not None:
        lat = list(recorder_latencies(args.recording).values())
        result.update({"recording": args.recording, "recorder_latency": stats(lat),
                       "load_avg": list(os.getloadavg())})
        json.dump(result, sys.stdout, indent=2)
        print()
        return 0
    from pickassist.cli.cell_cmds import ensure_model

    tasks = list(SCENARIO_FILES) if args.tasks == "all" else args.tasks.split(",")
    bad = [t for t in tasks if t not in SCENARIO_FILES]
    if bad or args.runs < 1:
        ap.error(f"unknown task(s) {bad}" if bad else "--runs must be at least 1")
    model = str(Path(ensure_model(args.model)).resolve())
    out_dir = args.out or Path(tempfile.mkdtemp(prefix="bench-cell-"))
    choice = {"off": [False], "on": [True], "both": [False, True]}
    settings = [(n, r) for n in choice[args.niceness] for r in choice[args.realtime]]
    if len(settings) > 2:
        ap.error("compare one thing at a time: --niceness both or --realtime both, not both")
    plan = []
    for k, (task, seed) in enumerate((t, args.seed + i) for i in range(args.runs) for t in tasks):
        # ABBA: alternate which setting goes first so a load trend hits both alike.
        for nice, realtime in (settings if k % 2 == 0 else settings[::-1]):
            plan.append((task, seed, nice, realtime))
    runs = []
    for task, seed, nice, realtime in plan:
        print(f"run {len(runs) + 1}/{len(plan)}: {task} seed {seed} {setting_label(nice, realtime)} "
              f"(load {os.getloadavg()[0]:.2f})", file=sys.stderr, flush=True)
        runs.append(run_cell(task, seed, nice, out_dir, model, args.tail, args.replays, args.table, realtime))
    from pickassist.cell import CELL_NICENESS, CELL_REALTIME
    from pickassist.realtime import fifo_permitted

    result["niceness_table_on"] = args.table if args.table is not None else dict(CELL_NICENESS)
    result["realtime_table_on"] = dict(CELL_REALTIME)
    result["realtime_permitted"] = fifo_permitted(max(CELL_REALTIME.values()))
    result["out"] = str(out_dir)
    result["tasks"] = tasks
    for setting in sorted({r["setting"] for r in runs}):
        result[setting] = summarise([r for r in runs if r["setting"] == setting])
    result["per_run"] = [{k: v for k, v in r.items() if k not in ("samples", "hand_gaps_ms") or args.samples}
                         | {"latency": stats([x["latency_ms"] for x in r["samples"]])} for r in runs]
    json.dump(result, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
