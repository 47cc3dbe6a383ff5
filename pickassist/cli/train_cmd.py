"""``pickassist train DEMOS... -o MODEL``: fit the predictor's models and write a model file."""

from __future__ import annotations

from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("train", help="fit EIProMP models per task and write a model file",
                       description="Fit one EIProMP (IProMP for a set without environment "
                                   "parameters) per task found in the given demonstration "
                                   "sets and write them to one msgpack model file.")
    p.add_argument("demos", nargs="+", type=Path, help="demonstration set folders")
    p.add_argument("-o", "--out", type=Path, required=True, help="model file to write (.msgpack)")
    p.add_argument("--kind", choices=("eipromp", "ipromp"), default="eipromp")
    p.add_argument("--n-basis", type=int, default=20)
    p.add_argument("--n-points", type=int, default=100)
    p.add_argument("--obs-noise", type=float, default=1e-4, help="observation noise variance (m^2)")
    p.add_argument("--force", action="store_true", help="replace an existing model file")
    p.set_defaults(func=run)


def run(args) -> int:
    from pickassist.cli.arg_types import forecast_config
    from pickassist.demos.format import demo_set_hash, load_demo_set
    from pickassist.models import save_model, train
    from pickassist.paths import output_file, refuse_existing

    config = forecast_config(args)
    refuse_existing(output_file(args.out, "-o"), args.force, "-o")  # before the training, not after it
    sets = {str(p): load_demo_set(p) for p in args.demos}
    models = train(sets, config, kind=args.kind)
    path = save_model(args.out, models, config, {k: demo_set_hash(v) for k, v in sets.items()})
    for name, m in sorted(models.items()):
        print(f"{name}: {m.forecaster.kind} from {m.n_demos} demos ({m.demo_label}), "
              f"env {list(m.env_names) or '-'}")
    print(f"wrote {path}")
    return 0
