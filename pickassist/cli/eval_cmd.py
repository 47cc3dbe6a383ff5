"""``pickassist eval DEMOS``: the paper's experiments on a demonstration set."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from pickassist.cli.arg_types import forecast_config, non_negative_int, positive
from pickassist.errors import UserError
from pickassist.paths import output_folder

HELP = """Reproduce the paper's experiments (§5.1-5.2) on a demonstration set and write
report.json, report.md, trials.jsonl and PNG plots into OUT."""


def _demo_numbers(text: str) -> list[int]:
    """``--test-demos``: demo numbers, none twice (``1,1`` ran demo 1 twice, and ``""``
    ran no trial at all, exit 0)."""
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}")
    if not values:
        raise argparse.ArgumentTypeError(f"no demo given, got {text!r}")
    twice = sorted({v for v in values if values.count(v) > 1})
    if twice:
        raise argparse.ArgumentTypeError(f"demo {', '.join(map(str, twice))} given more than once in {text!r}")
    return values


def _float_list(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}")
    if not values or any(not 0 < v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"observation ratios must lie in (0, 1), got {text!r}")
    twice = sorted({v for v in values if values.count(v) > 1})
    if twice:  # (each ratio's trials would be run, and reported, twice)
        raise argparse.ArgumentTypeError(f"ratio {', '.join(f'{v:g}' for v in twice)} given more than once in {text!r}")
    return values


def register(sub) -> None:
    p = sub.add_parser("eval", help="reproduce the paper's experiments on a demonstration set",
                       description=HELP)
    p.add_argument("demos", type=Path, help="demonstration set folder (with demos.json)")
    p.add_argument("-o", "--out", type=Path, default=None, help="output folder (default: DEMOS-eval, beside the set folder)")
    held_out = p.add_mutually_exclusive_group()  # (--all took no notice of --test-demos)
    held_out.add_argument("--test-demos", type=_demo_numbers, default=None,
                          help="1-based held-out demos (default: the paper's 10,40,70,90 for a set of 90 "
                               "demos or more, else the demos at 10, 40, 70 and 100 %% of the set)")
    held_out.add_argument("--all", action="store_true", help="leave-one-out over every demo")
    p.add_argument("--ratios", type=_float_list, default=None, help="observation ratios (default 0.1..0.9)")
    p.add_argument("--trials", type=positive(int), default=10, help="random held-out demos for env_trials (Fig. 15)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="seed of the trial draw")
    p.add_argument("--unseen", type=Path, default=None,
                   help="a set recorded under environments absent from DEMOS (Table 2)")
    p.add_argument("--only", type=lambda s: s.split(","), default=None,
                   help="run only these experiments: phase,env_loo,env_trials,unseen")
    p.add_argument("--n-basis", type=int, default=20)
    p.add_argument("--n-points", type=int, default=100)
    p.add_argument("--obs-noise", type=float, default=1e-4, help="observation noise variance (m^2)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--force", action="store_true", help="overwrite an earlier evaluation in OUT (else refused)")
    p.set_defaults(func=run)


EVAL_FILES = ("report.json", "report.md", "trials.jsonl")
"""What an evaluation writes into OUT, besides its plots (``fig*.png``)."""


def _refuse_earlier_eval(out: Path, force: bool) -> None:
    """UserError if ``out`` holds an evaluation's files and ``force`` is not given: like
    train, export and demos synth, an earlier result is not lost to a rerun (report.json
    was overwritten without a word).  Other files in the folder are left alone."""
    found = [n for n in EVAL_FILES if (out / n).exists()] + sorted(p.name for p in out.glob("fig*.png"))
    if found and not force:
        listed = ", ".join(found[:3]) + (", ..." if len(found) > 3 else "")
        raise UserError(f"-o {out} holds an earlier evaluation ({listed}): give another folder, "
                        f"or --force to overwrite it")


def _folders_to_make(out: Path) -> list[Path]:
    """The folders of ``out`` that do not exist yet, deepest first."""
    missing = []
    for folder in (out, *out.parents):
        if folder.exists():
            break
        missing.append(folder)
    return missing


def _remove_empty(folders: list[Path]) -> None:
    """Remove ``folders`` (deepest first) while they are empty: a run that failed leaves
    no empty output folder behind."""
    for folder in folders:
        try:
            folder.rmdir()
        except OSError:  # not empty (or gone): leave it, and its parents
            return


def _git_revision() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parent, timeout=5).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def default_out(demos: Path) -> Path:
    """``<set folder>-eval`` beside the set: of the folder itself when given its demos.json,
    and of the folder's name when given ``.`` (``with_name`` of ``.`` was a ValueError
    traceback, and of ``DIR/demos.json`` made ``DIR/demos.json-eval``)."""
    from pickassist.demos.format import INDEX_FILE

    folder = Path(os.path.abspath(demos))  # (no symlinks resolved: beside the path given)
    if folder.name == INDEX_FILE and folder.is_file():
        folder = folder.parent
    if not folder.name:  # the root folder
        raise UserError(f"{demos}: give -o OUT (no folder beside it to write DEMOS-eval in)")
    return folder.with_name(folder.name + "-eval")


def run(args) -> int:
    from pickassist.demos.format import load_demo_set
    from pickassist.evaluation.experiments import DEFAULT_RATIOS
    from pickassist.evaluation.suite import plan_for

    config = forecast_config(args)
    demo_set = load_demo_set(args.demos)
    unseen = load_demo_set(args.unseen) if args.unseen else None
    ratios = tuple(args.ratios) if args.ratios else DEFAULT_RATIOS
    plan = plan_for(demo_set, test_demos=args.test_demos, all_demos=args.all, trials=args.trials,
                    seed=args.seed, ratios=ratios, unseen=unseen, only=args.only)
    out = args.out or default_out(args.demos)
    made = _folders_to_make(out)
    output_folder(out, "-o")
    try:
        _refuse_earlier_eval(out, args.force)
        return _evaluate(args, out, demo_set, unseen, ratios, plan, config)
    except BaseException:  # (also Ctrl-C)
        _remove_empty(made)
        raise


def _evaluate(args, out: Path, demo_set, unseen, ratios: tuple, plan, config) -> int:
    """Run ``plan`` and write its report, trials and plots into ``out``."""
    from dataclasses import asdict

    from tqdm import tqdm

    from pickassist.demos.format import demo_set_hash
    from pickassist.evaluation.plots import plot_all
    from pickassist.evaluation.report import REPORT_FORMAT, check_targets, summarise, write_json, write_markdown
    from pickassist.evaluation.suite import run_plan
    from pickassist.evaluation.unseen import yz_cases

    timings: dict[str, float] = {}
    trials = []
    start_all = time.perf_counter()
    with tqdm(total=plan.n_trials(), desc="eval", unit="trial", file=sys.stderr,
              disable=args.no_progress) as bar:
        for step in plan.steps:
            start = time.perf_counter()
            sub_plan = type(plan)([step], {}, plan.test_indices, plan.trial_indices)
            trials += run_plan(demo_set, sub_plan, config, progress=bar.update)
            timings[f"{step.experiment}_seconds"] = time.perf_counter() - start
    timings["total_seconds"] = time.perf_counter() - start_all
    if args.all and "phase_seconds" in timings:
        timings["loo_all_seconds"] = timings["phase_seconds"]

    summary = summarise(trials)
    phase_distribution = None
    if demo_set.phase_axis:
        from pickassist.demos.stats import phase_distribution_kl
        phase_distribution = phase_distribution_kl(demo_set)
    plots = plot_all(out, summary, trials)
    if unseen is not None and any(s.experiment == "unseen" for s in plan.steps):
        from pickassist.evaluation.plots import plot_yz
        plot_yz(out / "fig16_unseen_yz.png", yz_cases(demo_set, unseen, config, ratio=0.2))
        plots.append("fig16_unseen_yz.png")

    with open(out / "trials.jsonl", "w") as fh:
        for t in trials:
            fh.write(json.dumps(t.as_dict()) + "\n")
    report = {
        "format": REPORT_FORMAT,
        "demo_set": {"path": str(args.demos), "task": demo_set.task, "n_demos": len(demo_set.demos),
                     "hash": demo_set_hash(demo_set), "env_names": list(demo_set.env_names),
                     "phase_axis": demo_set.phase_axis,
                     "unseen": str(args.unseen) if args.unseen else None},
        "config": {**asdict(config), "ratios": list(ratios),
                   "test_demos": [i + 1 for i in plan.test_indices],
                   "trial_demos": [i + 1 for i in plan.trial_indices],
                   "seed": args.seed, "all": bool(args.all)},
        "git_revision": _git_revision(),
        "n_trials": len(trials),
        "timings": timings,
        "phase_distribution": phase_distribution,
        "targets": check_targets(summary, trials, timings),
        "summary": summary,
        "skipped": plan.skipped,
        "plots": plots,
        "trials_file": "trials.jsonl",
    }
    write_json(out / "report.json", report)
    write_markdown(out / "report.md", report)
    for name, why in plan.skipped.items():
        if args.only is None or name in args.only:
            print(f"skipped {name}: {why}")
    print(f"wrote {out / 'report.json'}, {out / 'report.md'} and {len(plots)} plots")
    return 0
