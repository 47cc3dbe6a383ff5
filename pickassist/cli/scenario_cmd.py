"""``pickassist scenario NAME``: bring the cell up, play a held-out person, report.

Each run writes ``OUT/<task>-s<seed>/``: the scenario file it played (``scenario.json``),
the cell's output (``cell.log``), the recording (``run.mcap``) and ``report.json`` /
``report.md``; ``OUT/summary.json`` and
``OUT/summary.md`` aggregate the runs.  The person's motion is a demonstration the
predictor never saw: the model is trained on the synthetic sets of seed 0, the scenario
plays one generated with seed ``1000 + seed``.  The exit status is 0 only if every run
succeeded (1 otherwise; 2 for bad arguments).
"""

from __future__ import annotations

import argparse
import itertools
import json
import threading
import time
from pathlib import Path

from pickassist.bus.keys import key_for
from pickassist.cli import access_option
from pickassist.cli.arg_types import check_port, non_negative_int, positive
from pickassist.errors import UserError
from pickassist.paths import output_folder

SCENARIO_FILES = {
    "OHTH_screwdriver": "scenarios/ohth_screwdriver.json",
    "OHTH_screw": "scenarios/ohth_screw.json",
    "OHTR_screwdriver": "scenarios/ohtr_screwdriver.json",
    "OCWC": "scenarios/ocwc_env5.json",
}
HELD_OUT_SEED_OFFSET = 1000
HELP = """Bring the whole cell up, play a held-out person (the synthetic generator at seed 1000 +
seed, which the model never saw), wait for the robot's subtasks, stop the cell and report.
Each run writes OUT/<task>-s<seed>/: scenario.json, cell.log, the recording run.mcap,
report.json and report.md; OUT/summary.json and OUT/summary.md gather the runs. Exit status
0 only if every run succeeded (1 otherwise; 2 for bad arguments)."""
READY_DELAY_S = 16.0
"""The person starts moving at least this long after the world's first frame.  The whole
cell starts at once on a small machine: the world's frames stall for seconds while the
other services load, and the grasp and obstacle services' first results come 5-8 s after
the first frame (07:01 run: first grasp/pose 6.1 s, env/obstacle 7.0 s after its frame;
5.4-8.0 s in a series of runs), and for covering the robot then takes its edge of the
cloth (~3 s).  A person at a real cell starts once it is ready; with 2 s the whole reach
could be played before the first frame was even rendered.  16 s, not 12: in a series at
load ~7 the services were alive only after 6.5-12.3 s, and once the tracker first saw the
person mid-reach (OHTH_screwdriver seed 3), so the motion "started" where no task starts
and the predictor's start gate, rightly, recognised nothing."""


def _obstacle(text: str) -> dict:
    # argparse turns ArgumentTypeError into a usage error naming the option (a UserError
    # raised here, while the arguments are parsed, came out as a traceback)
    try:
        w, h = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTH,HEIGHT in metres, e.g. 0.175,0.222; got {text!r}") from None
    if not (0.02 <= w <= 0.4 and 0.02 <= h <= 0.4):
        raise argparse.ArgumentTypeError(f"width and height must lie in 0.02..0.4 m; got {text!r}")
    return {"width": w, "height": h}


def _env(text: str) -> int:
    """``--env``: a Table 1 obstacle, ``env5`` or ``5``."""
    digits = text[3:] if text.lower().startswith("env") else text
    if not digits.isdigit() or not 1 <= int(digits) <= 9:
        raise argparse.ArgumentTypeError(f"Table 1 has env1..env9 (or 1..9); got {text!r}")
    return int(digits)


def register(sub) -> None:
    p = sub.add_parser("scenario", help="run a task end to end in the simulated cell and report",
                       description=HELP)
    p.add_argument("name", choices=[*SCENARIO_FILES, "all"])
    p.add_argument("--seed", type=non_negative_int, default=0, help="first seed (held-out person = 1000 + seed)")
    p.add_argument("--runs", type=int, default=1, help="seeded runs per scenario")
    box = p.add_mutually_exclusive_group()  # (both were taken: the run used the obstacle, named env)
    box.add_argument("--env", type=_env, default=None, help="OCWC: Table 1 obstacle env1..env9 (or 1..9)")
    box.add_argument("--obstacle", type=_obstacle, default=None,
                     help="OCWC: WIDTH,HEIGHT (m), e.g. an unseen 0.175,0.222")
    p.add_argument("--model", default="out/model.msgpack",
                   help="predictor model (default out/model.msgpack; trained from the synthetic sets "
                        "if it does not exist)")
    p.add_argument("--out", type=Path, default=Path("out/scenarios"),
                   help="folder for the runs' folders and the summary (default out/scenarios)")
    p.add_argument("--timeout", type=positive(float), default=40.0,
                   help="seconds after the person's motion to wait for the robot")
    p.add_argument("--port", type=int, default=0, help="router port (0: a free one)")
    p.add_argument("--no-realtime", action="store_true",
                   help="run the router and the predictor fair-scheduled, not at SCHED_FIFO")
    access_option.add_option(p)
    p.set_defaults(func=run)


def _check_port_free(port: int) -> None:
    """UserError if something listens on 127.0.0.1:``port`` already (said before any run
    starts, and so before the earlier run's files of the same name are replaced)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # (a closed router's TIME_WAIT is free)
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            raise UserError(f"--port {port}: cannot listen on 127.0.0.1:{port} ({exc.strerror}); is another "
                            "cell or router running? choose another --port (0: a free one)") from None


def _scenario_doc(name: str, seed: int, env: int | None, obstacle: dict | None) -> dict:
    from pickassist.cell import REPO

    doc = json.loads((REPO / SCENARIO_FILES[name]).read_text())
    doc["demo"] = dict(doc.get("demo", {"source": "synth", "index": 0}),
                       seed=HELD_OUT_SEED_OFFSET + seed, index=seed % 10)
    doc["seed"] = seed
    doc["start_delay_s"] = max(float(doc.get("start_delay_s", 0.0)), READY_DELAY_S)
    if name == "OCWC":
        if obstacle is not None:
            doc["obstacle"] = obstacle
        elif env is not None:
            doc["obstacle"] = {"env": env}
    doc["name"] = f"{doc.get('name', name)}-s{seed}"
    return doc


class _Watch:
    """Follows task/status and sim/truth on the launcher's router session (no blocking)."""

    def __init__(self, session, task: str, last_subtask: str):
        from pickassist.bus.codec import decode

        self.done = threading.Event()
        self.person_end_mono: float | None = None

        def on_status(sample):
            try:
                m = decode("task_status", bytes(sample.payload))
            except Exception:
                return
            if m.get("task") == task and m["subtask"] == last_subtask and m["state"] in ("done", "failed", "aborted"):
                self.done.set()

        def on_truth(sample):
            try:
                m = decode("sim_truth", bytes(sample.payload))
            except Exception:
                return
            if m.get("phase") is not None and m["phase"] >= 1.0 and self.person_end_mono is None:
                self.person_end_mono = time.monotonic()

        self.subs = [session.declare_subscriber(key_for("task_status"), on_status),
                     session.declare_subscriber(key_for("sim_truth"), on_truth)]

    def close(self):
        for s in self.subs:
            s.undeclare()


def run_once(name: str, seed: int, args, out_dir: Path) -> dict:
    """One seeded run of scenario ``name`` in a cell of its own; ``args.model`` is a model
    file the caller has checked (``ensure_model``)."""
    from pickassist.cell import CELL_SERVICES, CellOptions
    from pickassist.executor_core.tasks import subtasks_of
    from pickassist.launcher import Launcher
    from pickassist.recording.reader import iter_messages, recording_parts
    from pickassist.scenario_report import analyse_run

    run_dir = out_dir / f"{name}-s{seed}"
    run_dir.mkdir(parents=True, exist_ok=True)
    scenario = run_dir / "scenario.json"
    scenario.write_text(json.dumps(_scenario_doc(name, seed, args.env, args.obstacle), indent=2) + "\n")
    recording = run_dir / "run.mcap"
    earlier = [p for p in recording_parts(recording) if p.exists()]  # a run of this name and seed before
    if earlier:
        print(f"  (replacing the earlier run's recording in {run_dir})", flush=True)
    for old in earlier:
        old.unlink(missing_ok=True)
    opts = CellOptions(scenario=str(scenario.resolve()), model=str(Path(args.model).resolve()),
                       record_file=str(recording.resolve()), seed=seed)
    log = open(run_dir / "cell.log", "w")
    launcher = Launcher(list(CELL_SERVICES), opts, port=args.port, out=log,
                        realtime={} if getattr(args, "no_realtime", False) else None,
                        access_dir=getattr(args, "access_dir", None))
    subtasks = subtasks_of(name)
    t0 = time.monotonic()
    watch = None
    try:
        launcher.start()  # (inside: a SIGTERM while the cell comes up stops it too)
        ok, alive_s, seen = launcher.wait_alive(timeout_s=30.0)
        watch = _Watch(launcher.router, name, subtasks[-1])
        while not watch.done.is_set():
            launcher.poll()
            if watch.person_end_mono is not None and time.monotonic() - watch.person_end_mono > args.timeout:
                break
            if time.monotonic() - t0 > 180.0:
                break
            watch.done.wait(0.2)
        time.sleep(0.5)  # the last states reach the recorder
    finally:
        if watch is not None:
            watch.close()
        launcher.stop()
        log.close()
    # A recorder the launcher restarted went on in run-2.mcap (and on): read every part.
    parts = recording_parts(recording)
    report = analyse_run(itertools.chain.from_iterable(iter_messages(p, skip_invalid=True) for p in parts),
                         name, subtasks, service_exits={c.name: c.exits_while_running for c in launcher.children})
    if len(parts) > 1:
        report["recording_parts"] = [str(p) for p in parts]
    report.update({"scenario": str(scenario), "seed": seed, "recording": str(recording),
                   "access_control": getattr(args, "access_dir", None) is not None,
                   "services_alive_s": alive_s if ok else None, "services_seen": sorted(seen),
                   "wall_s": time.monotonic() - t0})
    (run_dir / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    (run_dir / "report.md").write_text(_markdown([report]))
    return report


def _fmt(v, unit="", digits=3):
    return "–" if v is None else (f"{v:.{digits}f}{unit}" if isinstance(v, float) else str(v))


def _hand_mm(report: dict) -> float | None:
    """The robot's least distance to the person's glove (mm; negative: inside it)."""
    g = report.get("robot_to_hand")
    return None if not g else g["least_m"] * 1e3


def _markdown(reports: list[dict]) -> str:
    from pickassist.scenario_report import services_died

    lines = ["| task | seed | success | recognised at phase | robot moved at phase | pred. error at start (m) "
             "| endpoint error (m) | error when done (m) | min dist to box (m) | robot to hand (mm) "
             "| HO/FO/OC done after person (s) | longest control gap (ms) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in reports:
        rec = r.get("recognised") or {}
        pro = r.get("proactivity") or {}
        lines.append(f"| {r['task']} | {r.get('seed')} | {'yes' if r.get('success') else '**no**'} | "
                     f"{_fmt(rec.get('phase'))} | {_fmt(pro.get('person_phase'))} | "
                     f"{_fmt(r.get('prediction_error_at_start'))} | {_fmt(r.get('endpoint_error'))} | "
                     f"{_fmt(r.get('endpoint_error_at_done'))} | {_fmt(r.get('min_obstacle_distance'))} | "
                     f"{_fmt(_hand_mm(r), digits=1)} | {_fmt(r.get('finished_after_person_s'), digits=2)} | "
                     f"{_fmt((r.get('control_gaps') or {}).get('max_ms'), digits=0)} |")
    for r in reports:
        failed = [k for k, v in (r.get("checks") or {}).items() if not v]
        died = services_died(r)
        if failed or r.get("error"):
            lines.append(f"\n- {r['task']} seed {r.get('seed')}: failed {failed}"
                         + (f" {r['error']}" if r.get("error") else "")
                         + (f" (died during the run: {died})" if died else ""))
    return "\n".join(lines) + "\n"


def run(args) -> int:
    if args.runs < 1:
        raise UserError("--runs must be at least 1")
    if (args.env is not None or args.obstacle is not None) and args.name not in ("OCWC", "all"):
        raise UserError("--env and --obstacle choose the covering task's box (OCWC)")
    check_port(args.port)
    if args.port:
        _check_port_free(args.port)  # before a run replaces the last one's files
    names = list(SCENARIO_FILES) if args.name == "all" else [args.name]
    output_folder(args.out, "--out")
    from pickassist.cli.cell_cmds import ensure_model

    # a bad --model is refused before any run; the default one is checked (trained) once
    args.model = str(Path(ensure_model(args.model)).resolve())
    from pickassist.launcher import sigterm_as_interrupt

    reports = []
    # (a SIGTERM stops the running cell's services on the way out, as Ctrl-C does)
    with sigterm_as_interrupt(), access_option.credentials_dir(args.access_control) as args.access_dir:
        for name in names:
            for k in range(args.runs):
                seed = args.seed + k
                print(f"scenario {name} seed {seed} ...", flush=True)
                r = run_once(name, seed, args, args.out)
                reports.append(r)
                print(_markdown([r]), flush=True)
    summary = {"runs": len(reports), "successes": sum(bool(r.get("success")) for r in reports),
               "by_task": {n: {"runs": sum(r["task"] == n for r in reports),
                               "successes": sum(r["task"] == n and bool(r.get("success")) for r in reports)}
                           for n in names},
               "reports": [r.get("recording", "").replace("run.mcap", "report.json") for r in reports]}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    (args.out / "summary.md").write_text("# Scenario runs\n\n" + _markdown(reports))
    print(f"{summary['successes']}/{summary['runs']} runs succeeded; reports in {args.out}")
    return 0 if summary["successes"] == summary["runs"] else 1
