"""``pickassist regress check|regenerate|executor``: the replay regression recordings in
tests/recordings, and any recording's executor inputs through today's executor core."""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

from pickassist.errors import UserError
from pickassist.paths import input_file, output_folder

RECORDINGS = Path(__file__).resolve().parents[2] / "tests" / "recordings"


def register(sub) -> None:
    p = sub.add_parser("regress", help="replay regression recordings: check them, record them anew, "
                                       "or replay a recording's executor inputs",
                       description="check: feed each kept recording's inputs to the predictor's core (its "
                                   "first hand-camera frames to the tracker's, its kept scene frames to the "
                                   "obstacle's) and compare with what they published. regenerate: run the "
                                   "scenarios again, keep their recordings (camera frames left out but the hand "
                                   "camera's first 12 and 6 scene ones) and say what changed. executor "
                                   "RECORDING: feed a recording's executor inputs to a fresh executor core "
                                   "on simulated control ticks and report its subtasks, its diagnostics "
                                   "and the TCP's least distance to the true box.")
    a = p.add_subparsers(dest="regress_command", metavar="ACTION")
    c = a.add_parser("check", help="replay every kept recording through the predictor's, tracker's and obstacle's cores")
    c.add_argument("--dir", type=Path, default=RECORDINGS)
    c.set_defaults(func=check)
    r = a.add_parser("regenerate", help="record the scenarios anew into --dir")
    r.add_argument("--dir", type=Path, default=RECORDINGS)
    # One hand-over (plain IProMP: the assembly models have no environment) and the
    # covering (EIProMP, conditioned on the measured box): ~330 KB each without frames.
    r.add_argument("--tasks", default="OHTH_screwdriver,OCWC",
                   help="scenarios to record (default: the kept ones, OHTH_screwdriver,OCWC)")
    r.add_argument("--model", default="out/model.msgpack")
    r.set_defaults(func=regenerate)
    e = a.add_parser("executor", help="feed a recording's inputs to a fresh executor core and report what it does",
                     description="The recorded task/intent, plan/robot, grasp/pose, env/obstacle and hands "
                                 "messages, each at its log time, into the executor's core on simulated "
                                 "control ticks: its subtasks, its diagnostics and the TCP's least distance "
                                 "to the true box. Not an exact replay (the executor runs on the clock): "
                                 "what today's executor would do with that run's inputs.")
    e.add_argument("recording", type=Path)
    # (default: the service's own; not imported here, the executor core loads pybullet)
    e.add_argument("--acceleration-scale", type=float, default=None,
                   help="the executor service's --acceleration-scale (default: the cell's)")
    e.add_argument("--all-diagnostics", action="store_true", help="also plan_slowed and control_late")
    e.add_argument("--repredict", type=Path, default=None, metavar="MODEL",
                   help="make the intents and plans anew with today's predictor and this model from the "
                        "recorded hands (each at its hand's log time plus the run's median hand-to-plan "
                        "delay) instead of replaying the recorded ones")
    e.set_defaults(func=executor)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _recordings(folder: Path) -> list[Path]:
    if not folder.is_dir():  # (was "no recordings" for a missing folder, or for a file)
        raise UserError(f"--dir {folder}: {'is a file, not a folder' if folder.exists() else 'no such folder'}")
    files = sorted(folder.glob("*.mcap"))
    if not files:
        raise UserError(f"{folder}: no recordings (make them with `pickassist regress regenerate`)")
    if not (folder / "model.msgpack").exists():
        raise UserError(f"{folder}: model.msgpack missing (the model the recordings were made with)")
    return files


def check(args) -> int:
    import threadpoolctl

    from pickassist.cstdout import c_stdout_to_stderr
    from pickassist.recording.reader import scan
    from pickassist.regression import replay_obstacle, replay_predictor, replay_tracker

    # Replays are exact only on the kernels the recording was made with (pickassist/__init__).
    kernels = sorted({i.get("architecture", "?") for i in threadpoolctl.threadpool_info()
                      if i.get("internal_api") == "openblas"})
    print(f"OpenBLAS kernels: {', '.join(kernels) or 'none loaded'}")
    bad = 0
    for f in _recordings(args.dir):
        # a cut-off or damaged file replays only its readable part, or nothing: that
        # part agreeing with itself says nothing about the rest
        readable = scan(f, keep_messages=False)
        if readable.damaged:
            bad += 1
            print(f"{f.name}: DAMAGED recording ({readable.problem}; {readable.message_count} messages "
                  "readable): restore it (git checkout) or make it anew (`pickassist regress regenerate`)")
            continue
        with c_stdout_to_stderr():  # pybullet's warnings as the self filter loads the arm
            results = (("predictor", replay_predictor(f, args.dir / "model.msgpack")),
                       ("tracker", replay_tracker(f)), ("obstacle", replay_obstacle(f)))
        for core, r in results:
            # nothing recorded to compare with is no check at all
            status = "ok" if r.ok and any(r.recorded.values()) else "DIFFERS" if not r.ok else "NOTHING RECORDED"
            bad += status != "ok"
            print(f"{f.name} {core}: {status} recorded {r.recorded} replayed {r.produced}")
            for line in r.mismatches:
                print(f"  {line}")
    return 1 if bad else 0


def executor(args) -> int:
    from pickassist.cstdout import c_stdout_to_stderr
    from pickassist.recording.reader import scan

    input_file(args.recording, kind="recording")  # (a folder was "no such recording")
    res = scan(args.recording, keep_messages=False)
    res.require_messages()
    if res.damaged:  # (replayed silently before; replay, info and export warn)
        print(f"warning: {res.warning()}", file=sys.stderr, flush=True)
    with c_stdout_to_stderr():  # pybullet's banner and warnings as the arm model loads
        from pickassist.executor_core.config import DEFAULT_ACCELERATION_SCALE
        from pickassist.executor_replay import INPUT_KEYS, replay_executor

        _require_inputs(args.recording, INPUT_KEYS)
        scale = DEFAULT_ACCELERATION_SCALE if args.acceleration_scale is None else args.acceleration_scale
        predictor = None
        if args.repredict is not None:
            from pickassist.models import load_model
            from pickassist.predictor_core import PredictorCore

            models, _ = load_model(args.repredict)  # a bad or mismatched file: UserError naming it
            _warn_of_tasks_not_in(models, args.recording, args.repredict)
            predictor = PredictorCore(models)
        r = replay_executor(args.recording, acceleration_scale=scale, predictor=predictor)
    t0 = min([s["stamp_ns"] for s in r.statuses + r.diagnostics], default=0)
    quiet = set() if args.all_diagnostics else {"plan_slowed", "control_late"}
    events = sorted([(s["stamp_ns"], f"{s['task']} {s['subtask']} {s['state']} {s.get('event', '')}".rstrip())
                     for s in r.statuses]
                    + [(d["stamp_ns"], f"diag {d['code']}: {d['message']}") for d in r.diagnostics
                       if d["code"] not in quiet], key=lambda e: e[0])
    for stamp, line in events:
        print(f"{(stamp - t0) * 1e-9:8.2f} s  {line}")
    done = r.done()
    print(f"subtasks done: {', '.join(done) or 'none'}")
    if r.min_box_distance is not None:
        print(f"least TCP distance to the true box: {r.min_box_distance * 1000:.1f} mm "
              f"at {(r.min_box_distance_at_ns - t0) * 1e-9:.2f} s")
    return 0


def _require_inputs(recording: Path, keys: tuple[str, ...]) -> None:
    """UserError naming ``recording`` if none of its messages on ``keys`` (the executor's
    inputs) is a PickAssist message: a foreign recording, or a json copy made by export,
    replayed nothing and said "subtasks done: none", exit 0."""
    from pickassist.recording.reader import describe_channels, iter_messages

    left_out: dict[str, list] = {}
    for m in iter_messages(recording, keys=keys):
        if m.message is not None:
            return
        left_out.setdefault(m.key, [m.key, m.error, 0])[2] += 1
    names = [k.removesuffix("/*") for k in keys]  # (hands/*: every hand)
    inputs = f"{', '.join(names[:-1])} or {names[-1]}"
    if not left_out:
        raise UserError(f"{recording}: no executor input in it (no {inputs} message): "
                        f"not a recording of a cell run")
    raise UserError(f"{recording}: no executor input in it: none of its {inputs} messages is a "
                    f"PickAssist message: {describe_channels(tuple(c) for c in left_out.values())}")


def _warn_of_tasks_not_in(models: dict, recording: Path, model: Path) -> None:
    """Say so if the run decided a task the model does not hold: repredicted, that run
    cannot come out as it did (it exited 0 without a word)."""
    from pickassist.bus.keys import key_for
    from pickassist.recording.reader import iter_messages

    decided = {m.message.get("decided") for m in iter_messages(recording, keys=[key_for("task_intent")],
                                                               skip_invalid=True)} - {None}
    missing = sorted(decided - set(models))
    if missing:
        print(f"warning: {recording} decided {', '.join(missing)}, which {model} has no model of "
              f"(it has {', '.join(sorted(models))}): the repredicted run cannot decide it",
              file=sys.stderr, flush=True)


def _counts(path: Path) -> dict:
    from pickassist.recording.reader import summary

    return {c["key"]: c["count"] for c in summary(path)["channels"]}


def _keep_model(model: Path, kept: Path) -> None:
    """``model`` copied to ``kept``, beside the recordings; nothing to copy if it is that
    file already (``--model tests/recordings/model.msgpack`` was a SameFileError traceback)."""
    if kept.exists() and model.samefile(kept):
        return
    shutil.copyfile(model, kept)


def regenerate(args) -> int:
    from pickassist.cli.cell_cmds import ensure_model
    from pickassist.cli.scenario_cmd import SCENARIO_FILES, run_once
    from pickassist.cstdout import c_stdout_to_stderr
    from pickassist.regression import replay_obstacle, replay_predictor, replay_tracker, trim_recording
    from pickassist.scenario_report import services_died

    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    unknown = [t for t in tasks if t not in SCENARIO_FILES]
    if unknown or not tasks:
        raise UserError(f"--tasks: {'unknown ' + str(unknown) if unknown else 'none given'}; "
                        f"choose from {', '.join(SCENARIO_FILES)}")
    model = Path(ensure_model(args.model))
    output_folder(args.dir, "--dir")
    _keep_model(model, args.dir / "model.msgpack")
    run_args = argparse.Namespace(env=None, obstacle=None, model=str(model), timeout=20.0, port=0)
    failed = 0
    with tempfile.TemporaryDirectory() as tmp:
        for task in tasks:
            report = run_once(task, 0, run_args, Path(tmp))
            dst = args.dir / f"{task}.mcap"
            died = services_died(report)
            if died:  # its recording may have a gap: not a test to keep
                print(f"{task}: a service died during the run ({died}); {dst} is left as it was")
                failed += 1
                continue
            old = _counts(dst) if dst.exists() else {}
            old_replay = None
            if dst.exists():
                old_replay = {k: v for k, v in replay_predictor(dst, model).produced.items()}
            new = trim_recording(report["recording"], dst)
            r = replay_predictor(dst, args.dir / "model.msgpack")
            print(f"{task}: {'reproduces' if r.ok else 'DOES NOT reproduce'}; outputs {r.recorded}")
            with c_stdout_to_stderr():
                perception = (("tracker", replay_tracker(dst)), ("obstacle", replay_obstacle(dst)))
            for core, rc in perception:
                print(f"{task} {core}: {'reproduces' if rc.ok else 'DOES NOT reproduce'}; outputs {rc.recorded}")
            for key in sorted(set(old) | set(new)):
                if old.get(key) != new.get(key):
                    print(f"  {key}: {old.get(key, 0)} -> {new.get(key, 0)} messages")
            if old_replay is not None and old_replay != r.produced:
                print(f"  predictor outputs from the old inputs: {old_replay}, now {r.produced}")
    return 1 if failed else 0
