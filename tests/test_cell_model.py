"""The cell's default model: trained when missing, kept while current, retrained when stale."""

import msgpack

from pickassist.cli.cell_cmds import DEFAULT_MODEL, ensure_model
from pickassist.models import load_model


def test_default_model_is_trained_kept_and_retrained_when_stale(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert ensure_model(DEFAULT_MODEL) == DEFAULT_MODEL
    assert "trained" in capsys.readouterr().out
    model = tmp_path / DEFAULT_MODEL
    models, header = load_model(model)
    assert {"OCWC", "OHTH_screwdriver", "OHTH_screw", "OHTR_screwdriver"} <= set(models)
    stamp = model.stat().st_mtime_ns
    ensure_model(DEFAULT_MODEL)  # current: kept as it is
    assert model.stat().st_mtime_ns == stamp and "trained" not in capsys.readouterr().out
    # a model trained on other sets (an older generator) is replaced
    doc = msgpack.unpackb(model.read_bytes(), raw=False)
    doc["created_from"]["hashes"] = ["0" * 64, "1" * 64]
    model.write_bytes(msgpack.packb(doc, use_bin_type=True))
    stale = model.read_bytes()
    ensure_model(DEFAULT_MODEL)
    assert "trained" in capsys.readouterr().out
    assert sorted(load_model(model)[1]["created_from"]["hashes"]) != ["0" * 64, "1" * 64]
    assert (tmp_path / "out" / "model.msgpack.replaced").read_bytes() == stale  # kept, not lost


def test_nothing_of_the_users_is_lost_at_the_default_path(tmp_path, monkeypatch, capsys):
    """A user's own model at out/model.msgpack is used, not retrained over; an unreadable
    file there is kept aside; a set folder holding another set is moved aside."""
    monkeypatch.chdir(tmp_path)
    ensure_model(DEFAULT_MODEL)
    capsys.readouterr()
    model = tmp_path / DEFAULT_MODEL
    doc = msgpack.unpackb(model.read_bytes(), raw=False)
    doc["created_from"] = {"paths": ["my/demos"], "hashes": ["2" * 64]}
    mine = msgpack.packb(doc, use_bin_type=True)
    model.write_bytes(mine)
    ensure_model(DEFAULT_MODEL)
    assert model.read_bytes() == mine and "using it as it is" in capsys.readouterr().out
    model.write_bytes(b"not a model")
    (tmp_path / "out" / "ocwc" / "demos.json").write_text("{}")  # another (here: broken) set
    ensure_model(DEFAULT_MODEL)
    said = capsys.readouterr().out
    assert (tmp_path / "out" / "model.msgpack.unreadable").read_bytes() == b"not a model"
    assert (tmp_path / "out" / "ocwc.replaced-unreadable" / "demos.json").read_text() == "{}"
    assert "kept as" in said and "moved to" in said and "trained" in said
    assert load_model(model)[0]  # and a new model
    model.write_bytes(b"a second bad file")  # kept beside the first, not over it
    ensure_model(DEFAULT_MODEL)
    assert (tmp_path / "out" / "model.msgpack.unreadable").read_bytes() == b"not a model"
    assert (tmp_path / "out" / "model.msgpack.unreadable-2").read_bytes() == b"a second bad file"
