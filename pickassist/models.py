"""Trained predictor models: ``pickassist train`` writes them, the predictor loads them.

A model file is one msgpack map (never pickle: a user hands these files around)::

    {"format": "pickassist-model/1",
     "created_from": {"hashes": [sha256 of each training set], "paths": [...]},
     "config": {ForecastConfig fields},
     "tasks": {"<cell task name>": {
         "kind": "eipromp" | "ipromp",
         "demo_label": "<label in the demonstration set>",
         "human_columns": [...], "robot_columns": [...], "env_names": [...],
         "n_demos": int, "train_hash": "<sha256 of that task's demos>",
         "suii": {"axis", "n_points", "step_pattern", "tolerance", "start", "step",
                  "reference": array (N, Dh), "reference_t": array (N,)},
         "promp": {"n_basis", "width", "n_dims", "n_human", "mean": array, "cov": array},
         "env": {"beta", "env_mean", "env_noise", "weight_ref"} | null}}}

Arrays are ``{"dtype": "<f8", "shape": [...], "data": bytes}`` (little-endian, C order).
Loading checks every field and shape and raises :class:`pickassist.errors.UserError`
naming the file and the field; it never executes anything from the file.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Mapping

import msgpack
import numpy as np

from pickassist.bus.arrays import pack_array
from pickassist.demos.format import DemoSet, demo_set_hash
from pickassist.errors import UserError
from pickassist.forecast import ForecastConfig, IndexForecaster
from pickassist.paths import input_file, output_file
from pickassist.phase.suii import SUII
from pickassist.primitives.basis import GaussianBasis
from pickassist.primitives.environment import EIProMP
from pickassist.primitives.interaction import IProMP
from pickassist.primitives.promp import ProMP

__all__ = ["MODEL_FORMAT", "CELL_TASK_OF_LABEL", "TaskModel", "train", "save_model", "load_model"]

MODEL_FORMAT = "pickassist-model/1"
MAX_MODEL_BYTES = 256 * 1024 * 1024

CELL_TASK_OF_LABEL = {
    "handover_screwdriver": "OHTH_screwdriver",
    "handover_screw": "OHTH_screw",
    "fetch_screwdriver": "OHTR_screwdriver",
    "OCWC": "OCWC",
}
"""Demonstration labels (as the synthetic sets write them) → the cell's task names
(DESIGN §5, paper Tables 3-4).  A label not listed keeps its own name."""


@dataclass(frozen=True)
class TaskModel:
    """One task's forecaster and what it was trained on."""

    name: str
    forecaster: IndexForecaster
    demo_label: str
    human_columns: tuple[str, ...]
    robot_columns: tuple[str, ...]
    env_names: tuple[str, ...]
    n_demos: int
    train_hash: str


def train(demo_sets: Mapping[str, DemoSet], config: ForecastConfig = ForecastConfig(),
          kind: str = "eipromp") -> dict[str, TaskModel]:
    """Fit one forecaster per task label found in the given sets (keyed by their paths)."""
    models: dict[str, TaskModel] = {}
    for path, ds in demo_sets.items():
        for label, sub in ds.by_task().items():
            name = CELL_TASK_OF_LABEL.get(label, label)
            if name in models:
                raise UserError(f"{path}: task {label!r} ({name}) appears in more than one set")
            if sub.phase_axis is None:
                raise UserError(f"{path}: task {label!r} has no phase_axis; the predictor's SUII "
                                "needs one (demos.json \"phase_axis\")")
            if len(sub.demos) < 2:
                raise UserError(f"{path}: task {label!r} has {len(sub.demos)} demo; need at least 2")
            task_kind = kind if sub.env_names else "ipromp"
            try:
                # values that overflow the fit (1e200) printed numpy's RuntimeWarnings before
                # the error; a non-finite result is refused by the fit itself
                with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                    fc = IndexForecaster(sub, kind=task_kind, config=config)
            except UserError as exc:  # (it did not say which set, nor where the values are)
                raise UserError(f"{path}: task {label!r}: cannot fit its model: {exc}"
                                f"{_largest_value(sub) if 'non-finite' in str(exc) else ''}") from None
            models[name] = TaskModel(name, fc, label, sub.human_columns, sub.robot_columns,
                                     sub.env_names, len(sub.demos), demo_set_hash(sub))
    if not models:
        raise UserError("no tasks to train")
    return models


def _largest_value(ds: DemoSet) -> str:
    """Where the set's largest value is, for an error on a fit that overflowed."""
    columns = (*ds.human_columns, *ds.robot_columns)
    size, demo, col = max((float(np.abs(np.hstack([d.human, d.robot]))[:, j].max()), d.name, columns[j])
                          for d in ds.demos for j in range(len(columns)))
    return f" (the largest value is {size:.3g}, in demo {demo!r}, column {col!r}: values that large overflow the fit)"


def _task_to_dict(m: TaskModel) -> dict:
    fc = m.forecaster
    s, model = fc.suii, fc.model
    promp = model.promp
    env = None
    if isinstance(model, EIProMP):
        env = {k: pack_array(getattr(model, k), "<f8")
               for k in ("beta", "env_mean", "env_noise", "weight_ref")}
    return {
        "kind": "eipromp" if env is not None else "ipromp",
        "demo_label": m.demo_label, "human_columns": list(m.human_columns),
        "robot_columns": list(m.robot_columns), "env_names": list(m.env_names),
        "n_demos": m.n_demos, "train_hash": m.train_hash,
        "suii": {"axis": s.axis, "n_points": s.n_points, "step_pattern": s.step_pattern,
                 "tolerance": s.tolerance, "start": s.start, "step": s.step,
                 "reference": pack_array(s.reference, "<f8"),
                 "reference_t": pack_array(s.reference_t, "<f8")},
        "promp": {"n_basis": promp.basis.n_basis, "width": promp.basis.width,
                  "n_dims": promp.n_dims, "n_human": model.n_human,
                  "mean": pack_array(promp.mean, "<f8"), "cov": pack_array(promp.cov, "<f8")},
        "env": env,
    }


def save_model(path: str | Path, models: Mapping[str, TaskModel], config: ForecastConfig,
               sources: Mapping[str, str]) -> Path:
    """Write a model file; ``sources`` maps each training set's path to its hash."""
    doc = {"format": MODEL_FORMAT,
           "created_from": {"paths": list(sources), "hashes": list(sources.values())},
           "config": asdict(config),
           "tasks": {name: _task_to_dict(m) for name, m in sorted(models.items())}}
    path = output_file(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(msgpack.packb(doc, use_bin_type=True))
    tmp.replace(path)  # never leave a half-written model where the predictor looks
    return path


class _Reader:
    """Field access that names the file and the field path in every error."""

    def __init__(self, path: Path):
        self.path = path

    def fail(self, where: str, msg: str) -> UserError:
        return UserError(f"{self.path}: {where}: {msg}")

    def get(self, obj: Any, key: str, where: str, kind: type | tuple) -> Any:
        if not isinstance(obj, dict) or key not in obj:
            raise self.fail(where, f"missing field {key!r}")
        value = obj[key]
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
            raise self.fail(f"{where}.{key}", f"expected {getattr(kind, '__name__', kind)}, "
                                              f"got {type(value).__name__}")
        return value

    def array(self, obj: Any, key: str, where: str, shape: tuple) -> np.ndarray:
        raw = self.get(obj, key, where, dict)
        w = f"{where}.{key}"
        if set(raw) != {"dtype", "shape", "data"} or raw.get("dtype") != "<f8":
            raise self.fail(w, "expected an array {dtype: '<f8', shape, data}")
        shp = raw["shape"]
        if not (isinstance(shp, list) and all(isinstance(v, int) and v >= 0 for v in shp)):
            raise self.fail(w, f"bad shape {shp!r}")
        if len(shp) != len(shape) or any(e is not None and e != v for e, v in zip(shape, shp)):
            raise self.fail(w, f"shape {shp} does not match the expected {list(shape)}")
        data = raw["data"]
        if not isinstance(data, bytes) or len(data) != 8 * math.prod(shp):
            raise self.fail(w, f"data has {len(data) if isinstance(data, bytes) else '?'} bytes "
                               f"for shape {shp}")
        a = np.frombuffer(data, dtype="<f8").reshape(shp).astype(float)
        if not np.all(np.isfinite(a)):
            raise self.fail(w, "contains NaN or inf")
        return a


    def psd(self, obj: Any, key: str, where: str, n: int) -> np.ndarray:
        """An (n, n) covariance: symmetric and positive semi-definite (the predictor's
        conditioning factors it; a file with a negated one was taken and every hand sample
        then failed in the predictor with a LinAlgError)."""
        a = self.array(obj, key, where, (n, n))
        scale = float(np.abs(a).max(initial=0.0))
        if float(np.abs(a - a.T).max(initial=0.0)) > 1e-9 * max(scale, 1e-300):
            raise self.fail(f"{where}.{key}", "a covariance must be symmetric")
        lowest = float(np.linalg.eigvalsh(a).min(initial=0.0)) if n else 0.0
        if lowest < -1e-9 * scale:
            raise self.fail(f"{where}.{key}", f"not positive semi-definite (smallest eigenvalue {lowest:.3g})")
        return a


def _names(r: _Reader, obj, key, where) -> tuple[str, ...]:
    v = r.get(obj, key, where, list)
    if not all(isinstance(x, str) for x in v):
        raise r.fail(f"{where}.{key}", "expected a list of strings")
    return tuple(v)


def _task_from_dict(r: _Reader, name: str, d: Any, config: ForecastConfig) -> TaskModel:
    w = f"tasks.{name}"
    kind = r.get(d, "kind", w, str)
    if kind not in ("eipromp", "ipromp"):
        raise r.fail(f"{w}.kind", f"unknown kind {kind!r} (eipromp or ipromp)")
    human = _names(r, d, "human_columns", w)
    robot = _names(r, d, "robot_columns", w)
    env_names = _names(r, d, "env_names", w)
    s = r.get(d, "suii", w, dict)
    ws = f"{w}.suii"
    n_points = r.get(s, "n_points", ws, int)
    if n_points != config.n_points:
        raise r.fail(f"{ws}.n_points", f"{n_points} differs from config.n_points {config.n_points}")
    try:
        suii = SUII.from_reference(
            r.get(s, "axis", ws, int), n_points,
            r.array(s, "reference", ws, (n_points, len(human))),
            r.array(s, "reference_t", ws, (n_points,)),
            r.get(s, "start", ws, float), r.get(s, "step", ws, float),
            step_pattern=r.get(s, "step_pattern", ws, str), tolerance=r.get(s, "tolerance", ws, float))
    except ValueError as exc:
        raise r.fail(ws, str(exc)) from None
    p = r.get(d, "promp", w, dict)
    wp = f"{w}.promp"
    n_basis = r.get(p, "n_basis", wp, int)
    n_dims = r.get(p, "n_dims", wp, int)
    n_human = r.get(p, "n_human", wp, int)
    if n_dims != len(human) + len(robot) or n_human != len(human):
        raise r.fail(wp, f"n_dims {n_dims} / n_human {n_human} do not match the columns "
                         f"({len(human)} human, {len(robot)} robot)")
    nw = n_basis * n_dims
    try:
        basis = GaussianBasis(n_basis, r.get(p, "width", wp, float))
        promp = ProMP(basis, n_dims, r.array(p, "mean", wp, (nw,)), r.psd(p, "cov", wp, nw))
        env = d.get("env") if isinstance(d, dict) else None
        if kind == "eipromp":
            if not isinstance(env, dict):
                raise r.fail(f"{w}.env", "an eipromp model needs its environment regression")
            ne = len(env_names)
            we = f"{w}.env"
            model = EIProMP(promp, n_human, n_dims - n_human, r.array(env, "beta", we, (nw, ne)),
                            r.array(env, "env_mean", we, (ne,)), r.psd(env, "env_noise", we, ne),
                            r.array(env, "weight_ref", we, (nw,)))
        else:
            model = IProMP(promp, n_human, n_dims - n_human)
    except UserError as exc:
        if str(exc).startswith(str(r.path)):
            raise
        raise r.fail(wp, str(exc)) from None
    fc = IndexForecaster.from_parts(suii, model, kind, n_human, config)
    return TaskModel(name, fc, r.get(d, "demo_label", w, str), human, robot, env_names,
                     r.get(d, "n_demos", w, int), r.get(d, "train_hash", w, str))


def load_model(path: str | Path, expect_hash: str | None = None) -> tuple[dict[str, TaskModel], dict]:
    """Read a model file; returns the task models and the file's header.

    ``expect_hash`` refuses a model trained on another demonstration set.
    """
    path = input_file(path, kind="model file")
    r = _Reader(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise UserError(f"{path}: cannot read model file: {exc.strerror}") from None
    if size > MAX_MODEL_BYTES:
        raise UserError(f"{path}: {size} bytes is larger than a model file can be")
    try:
        doc = msgpack.unpackb(path.read_bytes(), raw=False, strict_map_key=True)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError) as exc:
        raise UserError(f"{path}: not a PickAssist model file (msgpack: {exc})") from None
    if not isinstance(doc, dict):  # (was "format 'list' is not ...")
        raise UserError(f"{path}: not a PickAssist model file (a msgpack {type(doc).__name__}, not a map "
                        f"with format {MODEL_FORMAT!r})")
    if doc.get("format") != MODEL_FORMAT:
        raise UserError(f"{path}: format {doc.get('format')!r} is not {MODEL_FORMAT!r}")
    cfg_raw = r.get(doc, "config", "model", dict)
    known = {f.name for f in fields(ForecastConfig)}
    if set(cfg_raw) != known:
        raise r.fail("config", f"fields {sorted(cfg_raw)} differ from {sorted(known)}")
    try:
        config = ForecastConfig(**cfg_raw)
    except TypeError as exc:
        raise r.fail("config", str(exc)) from None
    problems = config.problems()
    if problems:  # the first is enough to name the field
        raise r.fail(f"config.{problems[0][0]}", problems[0][1])
    created = r.get(doc, "created_from", "model", dict)
    hashes = r.get(created, "hashes", "created_from", list)
    if expect_hash is not None and expect_hash not in hashes:
        raise UserError(f"{path}: trained on demonstration sets {hashes}, not on {expect_hash}")
    tasks = r.get(doc, "tasks", "model", dict)
    if not tasks:
        raise r.fail("tasks", "no task in the model")
    models = {str(name): _task_from_dict(r, str(name), d, config) for name, d in tasks.items()}
    return models, {"format": doc["format"], "created_from": created, "config": config}
