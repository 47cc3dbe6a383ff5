"""Bad option values of the cell's commands are usage errors naming the option, before a
router, a service or a training starts (pickassist.cli.arg_types)."""

from __future__ import annotations

import pytest

from pickassist.cli import main

SEGMENT_RULE = "is not a valid key segment (letters, digits, '_', '.', '-'"
UP_SAFE = ["--port", "0", "--duration", "1", "--no-realtime"]
"""For ``up`` runs that should be refused: were the check ever made after the cell
started, it would bind a free port (not 7447) and end after a second, not hang."""


@pytest.mark.parametrize("argv, expected", [
    (["up", "--duration", "-1"], "argument --duration: must be over 0, got '-1'"),
    (["up", "--namespace", "a//b"], f"argument --namespace: namespace segment '' {SEGMENT_RULE}"),
    (["up", "--namespace", "x y"], f"argument --namespace: namespace segment 'x y' {SEGMENT_RULE}"),
    (["run", "world", "--namespace", "*"], f"argument --namespace: namespace segment '*' {SEGMENT_RULE}"),
    (["scenario", "OCWC", "--timeout", "0"], "argument --timeout: must be over 0, got '0'"),
    (["scenario", "OCWC", "--seed", "-2"], "argument --seed: must be 0 or more, got '-2'"),
    (["scenario", "OCWC", "--seed", "two"], "argument --seed: expected a whole number, got 'two'"),
    (["demos", "synth", "ocwc", "out/x", "--seed", "-1"], "argument --seed: must be 0 or more, got '-1'"),
    (["topics", "--namespace", "a//b"], f"argument --namespace: namespace segment '' {SEGMENT_RULE}"),
    # a list that starts with a negative number is the option's value, checked by its type
    (["scenario", "OCWC", "--obstacle", "-0.1,0.2"],
     "argument --obstacle: width and height must lie in 0.02..0.4 m; got '-0.1,0.2'"),
    (["eval", "demos", "--ratios", "-0.1,0.5"], "argument --ratios: observation ratios must lie in (0, 1), "
                                                 "got '-0.1,0.5'"),
    (["eval", "demos", "--ratios", "-1e-3"], "argument --ratios: observation ratios must lie in (0, 1)"),
    (["eval", "demos", "--ratios", "0.2,0.5,0.2"], "argument --ratios: ratio 0.2 given more than once in '0.2,0.5,0.2'"),
    # ran 0 trials, exit 0; ran demo 1 twice; --all took no notice of --test-demos
    (["eval", "demos", "--test-demos", ""], "argument --test-demos: no demo given, got ''"),
    (["eval", "demos", "--test-demos", "1,2,1"], "argument --test-demos: demo 1 given more than once in '1,2,1'"),
    (["eval", "demos", "--all", "--test-demos", "1"], "argument --test-demos: not allowed with argument --all"),
])
def test_a_bad_option_value_is_a_usage_error(capsys, argv, expected):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert f": error: {expected}" in err and "Traceback" not in err


@pytest.mark.parametrize("argv, expected", [
    (["up", "--services", "", *UP_SAFE], "--services: none given; choose from world, tracker"),
    (["up", "--services", " , ", *UP_SAFE], "--services: none given"),
    (["regress", "regenerate", "--tasks", ""], "--tasks: none given; choose from OHTH_screwdriver"),
])
def test_an_empty_list_is_refused_not_run_as_nothing(capsys, argv, expected):
    """``up --services ''`` reported "all 0 services alive" and ran a router alone;
    ``regress regenerate --tasks ''`` regenerated nothing and said nothing."""
    assert main(argv) == 2
    assert expected in capsys.readouterr().err


def test_scenario_refuses_a_bad_model_or_port_before_its_first_run(tmp_path, capsys):
    """It printed "scenario OCWC seed 0 ..." and started the run before the model was read,
    and the port was refused by the router of the first run."""
    assert main(["scenario", "OCWC", "--model", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    out, err = capsys.readouterr()
    assert "is a folder, not a model file" in err and "seed 0" not in out
    assert main(["scenario", "OCWC", "--port", "99999", "--out", str(tmp_path / "o")]) == 2
    assert "--port 99999 outside 0..65535" in capsys.readouterr().err


@pytest.mark.parametrize("argv, expected", [
    (["train", "nope", "-o", "/proc/m.msgpack"], "-o /proc/m.msgpack: cannot write in /proc"),
    (["demos", "synth", "handover_screw", "/proc/ds"], "OUT /proc/ds: cannot make folder /proc/ds"),
    (["up", "--services", "recorder", "--runs", "/proc/runs", *UP_SAFE], "--runs /proc/runs: cannot make folder"),
    (["up", "--services", "world,recorder", "--runs", __file__, *UP_SAFE], "is a file, not a folder"),
])
def test_an_output_that_cannot_be_written_is_refused_before_anything_starts(capsys, argv, expected):
    """A traceback from the writer before (train, demos synth), or a recorder restarted
    over and over by the launcher (up --runs); /proc takes no new file, even from root."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert expected in err and "Traceback" not in err


@pytest.mark.parametrize("service", ["tracker", "obstacle", "grasp"])
def test_an_empty_camera_name_is_a_usage_error_naming_the_option(capsys, service):
    """It was refused only as the subscription was made: "camera_frame name ''"."""
    import importlib

    with pytest.raises(SystemExit) as exc:
        importlib.import_module(f"services.{service}.service").main(["--camera", ""])
    assert exc.value.code == 2
    assert "argument --camera: camera name '' is not a valid key segment" in capsys.readouterr().err


def test_small_option_values_name_what_was_given(tmp_path, capsys):
    """--expect-size 0x0 was taken (and every frame then refused); --flush-interval 5 did not
    say what it got; a model file holding a list said "format 'list'"."""
    import msgpack

    from pickassist.errors import UserError
    from pickassist.models import load_model
    from services.recorder.recorder import main as recorder_main
    from services.tracker.service import main as tracker_main

    assert tracker_main(["--expect-size", "0x0", "--connect", "tcp/127.0.0.1:9"]) == 2
    assert "--expect-size '0x0': width and height must lie in 1..8192 pixels" in capsys.readouterr().err
    assert recorder_main(["--out", str(tmp_path / "r.mcap"), "--flush-interval", "5",
                          "--connect", "tcp/127.0.0.1:9"]) == 2
    assert "--flush-interval must be in (0, 1] seconds, got 5" in capsys.readouterr().err
    listed = tmp_path / "list.msgpack"
    listed.write_bytes(msgpack.packb([1, 2, 3]))
    with pytest.raises(UserError, match=r"not a PickAssist model file \(a msgpack list, not a map"):
        load_model(listed)
