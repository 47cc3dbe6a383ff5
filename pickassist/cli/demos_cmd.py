"""``pickassist demos``: write seeded synthetic demonstration sets and check folders.

* ``pickassist demos synth {ocwc,ocwc-unseen,handover_screwdriver,handover_screw,fetch_screwdriver,assembly}
  OUT [--seed N] [--force]`` writes a ``pickassist-demos/1`` folder (``assembly`` = all
  three assembly tasks in one set; ``ocwc-unseen`` = the covering task under the three
  obstacle sizes of Table 2 that no ``ocwc`` demo saw).
* ``pickassist demos check DIR`` loads and validates a folder and prints a summary: demos,
  tasks, durations, environment ranges and, for a set with a phase axis and environment
  parameters (OCWC-like), the phase distribution's KL figures (paper §5.2.2).
"""

from __future__ import annotations

import argparse

import numpy as np

from pickassist.cli.arg_types import non_negative_int
from pickassist.errors import UserError

SYNTH_KINDS = ("ocwc", "ocwc-unseen", "handover_screwdriver", "handover_screw", "fetch_screwdriver", "assembly")

HELP = """Write seeded synthetic demonstration sets and check demonstration folders. synth KIND
OUT writes a pickassist-demos/1 folder (assembly: the three assembly tasks in one set;
ocwc-unseen: the covering task under Table 2's three obstacle sizes that no ocwc demo saw).
check DIR validates a folder and prints a summary (demos, tasks, durations, environment
ranges, and the phase distribution's KL figures for a covering-like set)."""


def register(subparsers) -> None:
    p = subparsers.add_parser("demos", help="synthesise or check demonstration sets",
                              description=HELP)
    sub = p.add_subparsers(dest="demos_command", metavar="ACTION")
    s = sub.add_parser("synth", help="write a seeded synthetic demonstration set")
    s.add_argument("kind", choices=SYNTH_KINDS)
    s.add_argument("out", help="folder to write (demos.json + one CSV per demo)")
    s.add_argument("--seed", type=non_negative_int, default=0, help="random seed (default 0)")
    s.add_argument("--force", action="store_true", help="overwrite an existing set's files")
    s.set_defaults(func=_synth)
    c = sub.add_parser("check", help="validate a demonstration folder and print a summary")
    c.add_argument("dir", help="folder holding demos.json")
    c.set_defaults(func=_check)

    def _no_action(args: argparse.Namespace) -> int:
        p.print_help()
        return 2

    p.set_defaults(func=_no_action)


def _make(kind: str, seed: int):
    from pickassist.demos import synth

    if kind == "ocwc":
        return synth.synth_ocwc(seed=seed)
    if kind == "ocwc-unseen":
        # Table 2's unseen obstacles; seed offset so no demo repeats a training one.
        from pickassist.evaluation.unseen import UNSEEN_ENVS

        return synth.synth_ocwc(seed=seed + 1000, grid=tuple(UNSEEN_ENVS.values()))
    if kind == "assembly":
        return synth.synth_assembly_all(seed=seed)
    return synth.synth_assembly(kind, seed=seed)


def _synth(args: argparse.Namespace) -> int:
    from pickassist.demos.format import demo_set_hash, save_demo_set
    from pickassist.paths import output_folder

    output_folder(args.out, "OUT")  # made, and written in, before the set is generated
    ds = _make(args.kind, args.seed)
    out = save_demo_set(ds, args.out, force=args.force)
    print(f"wrote {len(ds.demos)} demos ({', '.join(ds.tasks)}) to {out} "
          f"[seed {args.seed}, hash {demo_set_hash(ds)[:12]}]")
    return 0


def _range(a: np.ndarray) -> str:
    return f"{a.min():.3f} .. {a.max():.3f}"


def summary_lines(ds) -> list[str]:
    """Human-readable summary of a DemoSet (used by ``demos check``)."""
    from pickassist.demos.format import demo_set_hash
    from pickassist.demos.stats import phase_distribution_kl

    lines = [f"task {ds.task!r}: {len(ds.demos)} demos, hash {demo_set_hash(ds)[:12]}",
             f"human columns: {', '.join(ds.human_columns)}",
             f"robot columns: {', '.join(ds.robot_columns)}",
             f"phase axis: {ds.phase_axis if ds.phase_axis else '(none)'}"]
    for label, sub in ds.by_task().items():
        dur = np.array([d.duration for d in sub.demos])
        rows = np.array([d.t.shape[0] for d in sub.demos])
        lines.append(f"  {label}: {len(sub.demos)} demos, duration {_range(dur)} s "
                     f"(mean {dur.mean():.3f}), {rows.min()}..{rows.max()} samples")
    if ds.env_names:
        envs = ds.envs
        for k, name in enumerate(ds.env_names):
            vals = np.unique(envs[:, k])
            lines.append(f"env {name}: {_range(envs[:, k])} ({vals.size} distinct)")
        if ds.phase_axis is not None and len(ds.demos) >= 3:
            try:
                kl = phase_distribution_kl(ds)
            except ValueError as exc:
                lines.append(f"phase distribution: {exc}")
            else:
                lines.append(f"phase distribution (alpha = mean duration / duration, "
                             f"{kl['bins']} bins): KL to Gaussian {kl['kl_gaussian']:.3f}, "
                             f"KL to uniform {kl['kl_uniform']:.3f}")
    return lines


def _check(args: argparse.Namespace) -> int:
    from pickassist.demos.format import load_demo_set

    ds = load_demo_set(args.dir)
    if not ds.demos:  # pragma: no cover - load_demo_set already rejects this
        raise UserError(f"{args.dir}: no demonstrations")
    print(f"{args.dir}: OK")
    for line in summary_lines(ds):
        print(line)
    return 0
