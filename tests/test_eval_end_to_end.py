"""`pickassist eval` end to end on small seeded sets (the paper's experiments, shrunk)."""

import json
from pathlib import Path

import pytest

from pickassist.cli import main
from pickassist.demos.format import save_demo_set
from pickassist.demos.synth import synth_assembly_all, synth_ocwc
from pickassist.evaluation.unseen import UNSEEN_ENVS


@pytest.fixture(scope="module")
def small_ocwc(tmp_path_factory):
    root = tmp_path_factory.mktemp("ocwc")
    save_demo_set(synth_ocwc(seed=3, n_per_env=3), root / "train")
    save_demo_set(synth_ocwc(seed=4, n_per_env=1, grid=tuple(UNSEEN_ENVS.values())), root / "unseen")
    return root


def test_eval_writes_every_experiment(small_ocwc, tmp_path):
    out = tmp_path / "eval"
    rc = main(["eval", str(small_ocwc / "train"), "-o", str(out), "--ratios", "0.2,0.6",
               "--test-demos", "1,14,27", "--trials", "3", "--unseen", str(small_ocwc / "unseen"),
               "--no-progress"])
    assert rc == 0
    report = json.loads((out / "report.json").read_text())
    assert report["format"] == "pickassist-eval/1"
    assert report["demo_set"]["n_demos"] == 27
    assert set(report["summary"]) == {"phase", "env_loo", "env_trials", "unseen"}
    # phase: 3 demos x 2 ratios x 6 arms; env_loo 3x2x1; env_trials 3x2x4; unseen 3x2x2
    assert report["n_trials"] == 36 + 6 + 24 + 12
    lines = (out / "trials.jsonl").read_text().splitlines()
    assert len(lines) == report["n_trials"]
    methods = {r["method"] for r in report["summary"]["phase"]}
    assert methods == {"suii", "oracle_index", "map", "di", "mle", "oracle"}
    for rows in report["summary"].values():
        for row in rows:
            assert row["n"] > 0 and row["hand_error_mean"] >= 0
            assert 0.0 <= row["success_rate"] <= 1.0
    names = [t["name"] for t in report["targets"]]
    assert any("SUII" in n for n in names) and any("Table 2" in n for n in names)
    for plot in report["plots"]:
        assert (out / plot).stat().st_size > 1000
    assert "fig16_unseen_yz.png" in report["plots"]
    assert report["phase_distribution"]["kl_gaussian"] >= 0
    md = (out / "report.md").read_text()
    assert "Targets" in md and "SUII" in md


def test_eval_on_a_set_without_environment_skips_what_needs_one(tmp_path, capsys):
    save_demo_set(synth_assembly_all(seed=1, n_demos=4), tmp_path / "asm")
    out = tmp_path / "eval"
    rc = main(["eval", str(tmp_path / "asm"), "-o", str(out), "--ratios", "0.3",
               "--no-progress"])
    assert rc == 0
    report = json.loads((out / "report.json").read_text())
    assert set(report["summary"]) == {"phase"}
    assert set(report["skipped"]) == {"env_loo", "env_trials", "unseen"}
    assert "skipped env_loo: the set has no environment parameters" in capsys.readouterr().out
    # asking for it alone wrote an empty report, exit 0, the reason inside report.json only
    rc = main(["eval", str(tmp_path / "asm"), "-o", str(tmp_path / "only"), "--only", "env_loo", "--no-progress"])
    assert rc == 2
    assert ("--only: nothing to run: env_loo skipped, the set has no environment parameters"
            in capsys.readouterr().err)
    assert not (tmp_path / "only" / "report.json").exists()


def test_eval_rejects_bad_arguments_with_one_line(tmp_path, capsys, small_ocwc):
    rc = main(["eval", str(small_ocwc / "train"), "-o", str(tmp_path / "x"),
               "--test-demos", "0,99", "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "out of range 1..27" in err[0]


def test_eval_on_a_missing_folder_is_a_clear_error(tmp_path, capsys):
    rc = main(["eval", str(tmp_path / "nope"), "--no-progress"])
    assert rc == 2
    assert "nope" in capsys.readouterr().err


def test_the_default_output_is_beside_the_set_folder_however_it_is_named(tmp_path, monkeypatch):
    """``pickassist eval .`` in a set's folder was a ValueError traceback ("has an empty
    name"), and ``eval DIR/demos.json`` wrote into ``DIR/demos.json-eval``."""
    from pickassist.cli.eval_cmd import default_out

    save_demo_set(synth_assembly_all(seed=1, n_demos=4), tmp_path / "asm")
    monkeypatch.chdir(tmp_path / "asm")
    assert default_out(Path(".")) == tmp_path / "asm-eval"
    assert default_out(Path("demos.json")) == tmp_path / "asm-eval"
    assert default_out(tmp_path / "asm" / "demos.json") == tmp_path / "asm-eval"
    assert default_out(Path("../asm/")) == tmp_path / "asm-eval"
    assert default_out(tmp_path / "asm") == tmp_path / "asm-eval"
    assert main(["eval", ".", "--ratios", "0.3", "--only", "phase", "--test-demos", "1,2,3", "--no-progress"]) == 0
    assert (tmp_path / "asm-eval" / "report.json").exists()


def test_an_earlier_evaluation_is_kept_unless_forced_and_a_failed_run_leaves_no_folder(tmp_path, capsys,
                                                                                        monkeypatch):
    """A rerun into the same -o overwrote report.json without a word (train, export and
    demos synth refuse without --force); a run that failed left an empty output folder."""
    save_demo_set(synth_assembly_all(seed=1, n_demos=4), tmp_path / "asm")
    out = tmp_path / "eval"
    argv = ["eval", str(tmp_path / "asm"), "-o", str(out), "--ratios", "0.3", "--only", "phase", "--no-progress"]
    assert main(argv) == 0
    capsys.readouterr()
    (out / "notes.txt").write_text("mine")
    before = (out / "report.json").read_bytes()
    assert main(argv) == 2
    assert (f"pickassist eval: error: -o {out} holds an earlier evaluation (report.json, report.md, "
            "trials.jsonl, ...): give another folder, or --force to overwrite it") in capsys.readouterr().err
    assert (out / "report.json").read_bytes() == before
    assert main(argv + ["--force"]) == 0 and (out / "notes.txt").read_text() == "mine"

    import pickassist.evaluation.suite as suite

    def fails(*a, **k):
        raise RuntimeError("a trial failed")

    monkeypatch.setattr(suite, "run_plan", fails)
    fresh = tmp_path / "new" / "eval"
    with pytest.raises(RuntimeError):
        main(["eval", str(tmp_path / "asm"), "-o", str(fresh), "--ratios", "0.3", "--no-progress"])
    assert not (tmp_path / "new").exists()
    assert main(["eval", str(tmp_path / "asm"), "-o", str(fresh), "--test-demos", "99", "--no-progress"]) == 2
    assert "--test-demos: [99] out of range 1..12" in capsys.readouterr().err and not (tmp_path / "new").exists()
