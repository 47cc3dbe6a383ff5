"""Model files: `pickassist train` writes them, the predictor loads them; bad files are refused."""

import msgpack
import numpy as np
import pytest

from pickassist.cli import main
from pickassist.demos.format import demo_set_hash, save_demo_set
from pickassist.demos.synth import synth_assembly_all, synth_ocwc
from pickassist.errors import UserError
from pickassist.forecast import ForecastConfig, IndexForecaster, observe
from pickassist.models import MODEL_FORMAT, load_model, save_model, train


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("sets")
    ocwc, asm = synth_ocwc(seed=2, n_per_env=2), synth_assembly_all(seed=2, n_demos=4)
    save_demo_set(ocwc, root / "ocwc")
    save_demo_set(asm, root / "asm")
    return root, ocwc, asm


@pytest.fixture(scope="module")
def model_file(sets, tmp_path_factory):
    root, _, _ = sets
    out = tmp_path_factory.mktemp("model") / "model.msgpack"
    assert main(["train", str(root / "ocwc"), str(root / "asm"), "-o", str(out)]) == 0
    return out


def test_train_names_the_cell_tasks(model_file):
    models, header = load_model(model_file)
    assert set(models) == {"OCWC", "OHTH_screwdriver", "OHTH_screw", "OHTR_screwdriver"}
    assert models["OCWC"].forecaster.kind == "eipromp"
    assert models["OHTH_screw"].forecaster.kind == "ipromp"  # no environment in that set
    assert header["format"] == MODEL_FORMAT and len(header["created_from"]["hashes"]) == 2


def test_loaded_model_forecasts_exactly_like_the_fitted_one(sets, model_file):
    _, ocwc, asm = sets
    models, _ = load_model(model_file)
    for name, ds, env in (("OCWC", ocwc, True), ("OHTR_screwdriver", asm.by_task()["fetch_screwdriver"], False)):
        fitted = IndexForecaster(ds, kind="eipromp" if env else "ipromp")
        demo = ds.demos[1]
        t, h, _ = observe(demo, 0.4)
        kw = {"env": demo.env} if env else {}
        a = fitted.forecast(t, h, **kw)
        b = models[name].forecaster.forecast(t, h, **kw)
        np.testing.assert_array_equal(a.human_mean, b.human_mean)
        np.testing.assert_array_equal(a.robot_cov, b.robot_cov)
        np.testing.assert_array_equal(a.t, b.t)


def test_hash_mismatch_is_refused(sets, model_file):
    _, ocwc, _ = sets
    load_model(model_file, expect_hash=demo_set_hash(ocwc))
    with pytest.raises(UserError, match="trained on demonstration sets"):
        load_model(model_file, expect_hash="0" * 64)


def _rewrite(src, dst, mutate):
    doc = msgpack.unpackb(src.read_bytes(), raw=False)
    mutate(doc)
    dst.write_bytes(msgpack.packb(doc, use_bin_type=True))
    return dst


def _negate_cov(doc):
    cov = doc["tasks"]["OCWC"]["promp"]["cov"]
    cov["data"] = (-np.frombuffer(cov["data"], "<f8")).tobytes()


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.update(format="pickassist-model/99"), "is not 'pickassist-model/1'"),
    (lambda d: d["tasks"]["OCWC"].pop("suii"), "tasks.OCWC: missing field 'suii'"),
    (lambda d: d["tasks"]["OCWC"]["promp"].update(n_basis="20"), "tasks.OCWC.promp.n_basis: expected int"),
    (lambda d: d["tasks"]["OCWC"]["promp"]["mean"].update(shape=[3]), "tasks.OCWC.promp.mean: shape [3]"),
    (lambda d: d["tasks"]["OCWC"]["suii"]["reference"].update(
        data=np.full(300, np.nan).tobytes()), "tasks.OCWC.suii.reference: contains NaN"),
    (lambda d: d["tasks"]["OCWC"].update(kind="lstm"), "unknown kind 'lstm'"),
    (lambda d: d["tasks"]["OCWC"].update(env=None), "needs its environment regression"),
    (lambda d: d["config"].update(extra=1), "config: fields"),
    (lambda d: d.update(tasks={}), "no task in the model"),
    # each of these loaded, and the predictor then failed on every hand sample
    (lambda d: d["config"].update(obs_noise=float("inf")), "config.obs_noise: must be over 0 and finite"),
    (lambda d: d["config"].update(n_basis=100000), "config.n_basis: must be a whole number in 2..100"),
    (_negate_cov, "tasks.OCWC.promp.cov: not positive semi-definite"),
])
def test_bad_model_files_name_the_field(model_file, tmp_path, mutate, message):
    bad = _rewrite(model_file, tmp_path / "bad.msgpack", mutate)
    with pytest.raises(UserError, match=message.replace("[", r"\[").replace("(", r"\(")) as exc:
        load_model(bad)
    assert str(bad) in str(exc.value)


def test_garbage_and_truncated_files(model_file, tmp_path):
    junk = tmp_path / "junk.msgpack"
    junk.write_bytes(b"\x80\x03}q\x00.")  # a pickle header: never unpickled
    with pytest.raises(UserError, match="not 'pickassist-model/1'|not a PickAssist model"):
        load_model(junk)
    cut = tmp_path / "cut.msgpack"
    cut.write_bytes(model_file.read_bytes()[:1000])
    with pytest.raises(UserError, match="not a PickAssist model file"):
        load_model(cut)
    with pytest.raises(UserError, match="no such model file"):
        load_model(tmp_path / "missing.msgpack")


def test_train_refuses_a_set_without_phase_axis(sets, tmp_path):
    _, ocwc, _ = sets
    from dataclasses import replace
    no_axis = replace(ocwc, phase_axis=None)
    with pytest.raises(UserError, match="no phase_axis"):
        train({"x": no_axis})


def test_train_cli_bad_input_is_one_line(tmp_path, capsys):
    assert main(["train", str(tmp_path / "nope"), "-o", str(tmp_path / "m.msgpack")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope" in err[0]


@pytest.mark.parametrize("options, says", [
    (["--n-basis", "100000"], "--n-basis: must be a whole number in 2..100 (n_points), got 100000"),
    (["--obs-noise", "inf"], "--obs-noise: must be over 0 and finite (a variance, m^2), got inf"),
    (["--n-points", "5", "--obs-noise", "-1"], "--n-points: must be a whole number in 10..2000, got 5; "
                                               "--obs-noise: must be over 0"),
])
def test_train_and_eval_name_the_option_they_cannot_use(tmp_path, capsys, options, says):
    """The message named every option ("--n-basis must be >= 2, --n-points >= 10, ...")
    but not the wrong one; 100000 basis functions ran out of memory (75 GB), and an
    infinite noise wrote a model the predictor could not use."""
    for cmd in (["train", str(tmp_path / "nope"), "-o", str(tmp_path / "m.msgpack")],
                ["eval", str(tmp_path / "nope"), "-o", str(tmp_path / "e")]):
        assert main(cmd + options) == 2
        err = capsys.readouterr().err
        assert says in err and "Traceback" not in err
    assert not (tmp_path / "m.msgpack").exists()


def test_train_replaces_a_model_file_only_with_force(model_file, tmp_path, capsys):
    kept = tmp_path / "kept.msgpack"
    kept.write_bytes(model_file.read_bytes())
    assert main(["train", str(tmp_path / "nope"), "-o", str(kept)]) == 2
    assert f"-o {kept} exists: give another file, or --force to overwrite it" in capsys.readouterr().err
    assert kept.read_bytes() == model_file.read_bytes()


def test_save_is_atomic(sets, tmp_path):
    _, ocwc, _ = sets
    models = train({"ocwc": ocwc})
    path = save_model(tmp_path / "m.msgpack", models, ForecastConfig(), {"ocwc": demo_set_hash(ocwc)})
    assert path.exists() and not (tmp_path / "m.msgpack.tmp").exists()


def test_a_set_whose_values_overflow_the_fit_is_named_without_numpy_warnings(sets, tmp_path, capsys):
    """Values x1e200 printed numpy's RuntimeWarnings ("overflow encountered in matmul"),
    then "error: ProMP cov: non-finite value at row 0, column 0" naming no set."""
    import warnings
    from dataclasses import replace

    _, ocwc, _ = sets
    huge = replace(ocwc, demos=[replace(d, human=d.human * 1e200, robot=d.robot * 1e200) for d in ocwc.demos])
    save_demo_set(huge, tmp_path / "huge")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a numpy warning would end the command with a traceback
        assert main(["train", str(tmp_path / "huge"), "-o", str(tmp_path / "m.msgpack")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"pickassist train: error: {tmp_path / 'huge'}: task 'OCWC': "
                                               "cannot fit its model: ProMP cov: non-finite value")
    assert "(the largest value is " in err[0] and "values that large overflow the fit)" in err[0]
    assert not (tmp_path / "m.msgpack").exists()
