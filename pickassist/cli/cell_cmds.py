"""``pickassist up`` (the whole cell on an embedded router) and ``pickassist run SERVICE``."""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

from pickassist.cli import access_option
from pickassist.cli.arg_types import check_port, namespace, positive
from pickassist.errors import UserError
from pickassist.paths import input_file, output_folder

DEFAULT_MODEL = "out/model.msgpack"


def register(sub) -> None:
    from pickassist.cell import CELL_SERVICES

    p = sub.add_parser("up", help="bring the cell up: an embedded Zenoh router and every service",
                       description="Run a Zenoh router in this process and every service as a child "
                                   "process (output prefixed with its name, restarted if it dies, "
                                   "the recorder writing runs/all-<UTC time>.mcap). Ctrl-C stops everything.")
    p.add_argument("--scenario", default="scenarios/ocwc_env5.json", help="world scenario file")
    p.add_argument("--model", default=DEFAULT_MODEL,
                   help=f"predictor model (default {DEFAULT_MODEL}; trained from the synthetic sets "
                        "if it does not exist)")
    p.add_argument("--port", type=int, default=7447, help="router port on 127.0.0.1 (0: any free port)")
    p.add_argument("--namespace", type=namespace, default=None, help="key prefix of this cell")
    p.add_argument("--runs", default="runs", help="folder for the recordings")
    p.add_argument("--no-record", action="store_true", help="do not start the recorder")
    p.add_argument("--services", default=",".join(CELL_SERVICES),
                   help="comma-separated services to start (default: all)")
    p.add_argument("--duration", type=positive(float), default=None, help="stop after this many seconds")
    p.add_argument("--no-realtime", action="store_true",
                   help="run the router and the predictor fair-scheduled, not at SCHED_FIFO "
                        "(pickassist.cell.CELL_REALTIME)")
    access_option.add_option(p)
    p.set_defaults(func=up)

    r = sub.add_parser("run", help="run one service alone against a running cell (for debugging)",
                       description="Run `python -m services.SERVICE` in the foreground with the cell's "
                                   "arguments, connected to a running cell's router.")
    r.add_argument("service", choices=CELL_SERVICES, help="the service to run")
    r.add_argument("--scenario", default="scenarios/ocwc_env5.json",
                   help="world scenario file, for world (what it plays) and executor (what it prepares) "
                        "(default %(default)s)")
    r.add_argument("--model", default=DEFAULT_MODEL,
                   help=f"predictor model, for predictor (default {DEFAULT_MODEL}; trained from the "
                        "synthetic sets if it does not exist)")
    r.add_argument("--connect", default="tcp/127.0.0.1:7447",
                   help="the running cell's router endpoint (default %(default)s)")
    r.add_argument("--namespace", type=namespace, default=None,
                   help="the running cell's key prefix, if it has one")
    r.add_argument("--access-control", default=None, metavar="DIR",
                   help="the running cell's credentials directory (its up --access-control DIR): "
                        "the service connects as its own role")
    r.set_defaults(func=run_one)


def ensure_model(path: str, out_dir: str = "out") -> str:
    """The model file; the default one is (re)trained from the synthetic sets when missing
    or when it was trained on other versions of them than the generators make now (its
    stored hashes tell), so a changed generator never leaves a stale model behind.

    Nothing of the user's is lost on the way: a default-path model trained on other sets
    (``pickassist train MY_DEMOS -o out/model.msgpack``) is used as it is; a model it
    replaces is kept as ``model.msgpack.replaced`` (``.unreadable`` if it could not be read:
    one the user trained from sets they wrote into the default folders is replaced too, as
    those folders are the synthetic sets' own); a set folder under ``out_dir`` holding
    another set is moved to ``<folder>.replaced-<hash>`` before the synthetic set is written
    there.  None of these overwrites an earlier one (``-2``, ``-3``, ... after the name)."""
    p = Path(path)
    if path != DEFAULT_MODEL:
        if not p.exists():
            raise UserError(f"--model {path}: no such file (write one with `pickassist train`)")
        input_file(p, "--model", "model file")
        from pickassist.models import load_model

        load_model(p)  # a bad file is refused here, not by a predictor restarted over and over
        return path
    from pickassist.demos.format import demo_set_hash
    from pickassist.demos.synth import synth_assembly_all, synth_ocwc
    from pickassist.forecast import ForecastConfig
    from pickassist.models import load_model, save_model, train

    made = {str(Path(out_dir) / name): make for name, make in
            (("ocwc", lambda: synth_ocwc(seed=0)), ("assembly", lambda: synth_assembly_all(seed=0)))}
    sets = {folder: make() for folder, make in made.items()}
    hashes = {folder: demo_set_hash(ds) for folder, ds in sets.items()}
    if p.exists():
        try:
            _, header = load_model(p)
        except UserError as exc:  # unreadable, or of another format: kept, then trained again
            kept = _free_name(p.with_name(p.name + ".unreadable"))
            p.replace(kept)
            print(f"[launcher] {p} could not be read ({exc}); kept as {kept}, training a new one", flush=True)
        else:
            created = header["created_from"]
            if sorted(created["hashes"]) == sorted(hashes.values()):
                return path
            if sorted(created["paths"]) != sorted(made):
                print(f"[launcher] {p}: trained from {', '.join(created['paths'])}, not the synthetic "
                      "sets; using it as it is", flush=True)
                return path
    for folder, ds in sets.items():
        _write_set(Path(folder), ds, hashes[folder])
    models = train(sets, ForecastConfig())
    if p.exists():
        kept = _free_name(p.with_name(p.name + ".replaced"))
        shutil.copy2(p, kept)  # (a copy: the new one still replaces it atomically)
        print(f"[launcher] {p} was trained on other versions of the synthetic sets; kept as {kept}", flush=True)
    save_model(p, models, ForecastConfig(), hashes)  # atomic: a starting cell reads old or new
    print(f"[launcher] trained {p} ({', '.join(sorted(models))}) from {', '.join(sets)}", flush=True)
    return path


def _free_name(path: Path) -> Path:
    """``path``, or ``path-2``, ``path-3``, ... whichever does not exist yet."""
    k, out = 1, path
    while out.exists():
        k += 1
        out = path.with_name(f"{path.name}-{k}")
    return out


def _write_set(folder: Path, ds, h: str) -> None:
    """The synthetic set ``ds`` (hash ``h``) into ``folder``, moving another set found there
    to ``<folder>.replaced-<its hash>`` first (a user's, or an older generator's)."""
    from pickassist.demos.format import demo_set_hash, load_demo_set, save_demo_set

    if (folder / "demos.json").exists():
        try:
            old = demo_set_hash(load_demo_set(folder))
        except UserError:
            old = "unreadable"
        if old == h:
            return
        aside = _free_name(folder.with_name(f"{folder.name}.replaced-{old[:12]}"))
        folder.replace(aside)
        print(f"[launcher] {folder} held another demonstration set; moved to {aside}", flush=True)
    save_demo_set(ds, folder, force=True)


def scenario_file(path: str) -> str:
    """``--scenario``'s file as an absolute path, read and checked: a relative path is the
    user's, else one of the cell's own scenarios (``scenarios/...`` from any directory).
    The services run in the repository, so a path relative to the user's directory meant
    another file there; a bad file is refused here, not by a world restarted over and over."""
    from pickassist.cell import REPO
    from pickassist.world_core.scenario import load_scenario

    p = Path(path)
    if not p.is_file() and not p.is_absolute() and (REPO / p).is_file():
        p = REPO / p
    input_file(p, "--scenario")
    load_scenario(p)
    return str(p.resolve())


def up(args) -> int:
    from pickassist.cell import CELL_SERVICES, CellOptions
    from pickassist.launcher import Launcher, sigterm_as_interrupt

    names = [s.strip() for s in args.services.split(",") if s.strip()]
    unknown = [s for s in names if s not in CELL_SERVICES]
    if unknown:
        raise UserError(f"--services: unknown {unknown}; choose from {', '.join(CELL_SERVICES)}")
    if not names:
        raise UserError(f"--services: none given; choose from {', '.join(CELL_SERVICES)}")
    twice = sorted({s for s in names if names.count(s) > 1})
    if twice:
        raise UserError(f"--services: {', '.join(twice)} given more than once")
    if args.no_record:
        names = [s for s in names if s != "recorder"]
        if not names:
            raise UserError("--services recorder with --no-record: nothing to start")
    check_port(args.port)
    # absolute paths: the services run in the repository, not in the user's directory
    scenario = scenario_file(args.scenario) if "world" in names else args.scenario
    model = str(Path(ensure_model(args.model)).resolve()) if "predictor" in names else args.model
    # checked here, not by a recorder restarted over and over
    runs_dir = output_folder(args.runs, "--runs") if "recorder" in names else Path(args.runs)
    opts = CellOptions(scenario=scenario, model=model, runs_dir=str(runs_dir.resolve()))
    # (SIGTERM also while the cell comes up, before run() takes the signals over)
    with sigterm_as_interrupt(), access_option.credentials_dir(args.access_control) as creds:
        launcher = Launcher(names, opts, port=args.port, namespace=args.namespace,
                            realtime={} if args.no_realtime else None, access_dir=creds).start()
        return _supervise(launcher, names, args.duration)


def _supervise(launcher, names, duration) -> int:
    try:  # (Ctrl-C or SIGTERM while the services come up stops them too; run() does after)
        ok, seconds, seen = launcher.wait_alive(timeout_s=15.0)
    except BaseException:
        launcher.stop()
        raise
    if ok:
        launcher.say("launcher", f"all {len(names)} services alive after {seconds:.1f} s")
    else:
        launcher.say("launcher", f"after {seconds:.0f} s only {sorted(seen)} are alive; "
                                 f"missing {sorted(set(names) - seen)}")
    until = None
    if duration is not None:
        import time
        t_end = time.monotonic() + duration
        until = lambda: time.monotonic() >= t_end  # noqa: E731
    return launcher.run(until=until)


def run_one(args) -> int:
    from pickassist.cell import CellOptions, service_command

    scenario, model = args.scenario, args.model
    if args.service == "predictor":
        model = str(Path(ensure_model(model)).resolve())  # as `up` does: read, or trained
    if args.service in ("world", "executor"):  # (the executor takes what it prepares from it)
        scenario = scenario_file(scenario)
    cmd = service_command(args.service, CellOptions(scenario=scenario, model=model),
                          connect=args.connect, namespace=args.namespace)
    if args.access_control is not None:
        from pickassist.bus import access

        creds = Path(args.access_control, f"{args.service}.credentials")
        access.read_credentials(creds, f"--access-control {args.access_control}: {creds.name}")
        os.environ[access.CREDENTIALS_ENV] = str(creds.resolve())
    sys.stdout.flush()
    os.execv(cmd[0], cmd)  # the service replaces this process: signals go straight to it
    return 0  # pragma: no cover
