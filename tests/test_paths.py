"""A folder where a file belongs, or a file where a folder belongs: one line naming the
option and the path, exit status 2, nothing written (pickassist.paths)."""

from __future__ import annotations

from pathlib import Path

import pytest

from pickassist.cli import main
from pickassist.demos.format import save_demo_set
from pickassist.demos.synth import synth_ocwc
from pickassist.errors import UserError
from pickassist.paths import input_file, output_file, output_folder

RECORDING = Path(__file__).parent / "recordings" / "OCWC.mcap"


def test_input_file_names_a_folder_a_missing_file_and_passes_a_file(tmp_path):
    f = tmp_path / "a.json"
    f.write_text("{}")
    assert input_file(f) == f
    with pytest.raises(UserError, match=r"^--model .*: is a folder, not a model file$"):
        input_file(tmp_path, "--model", "model file")
    with pytest.raises(UserError, match=r"no\.json: no such file$"):
        input_file(tmp_path / "no.json")


def test_output_file_makes_its_folder_and_refuses_a_folder_or_a_file_in_the_way(tmp_path):
    out = output_file(tmp_path / "new" / "deeper" / "m.msgpack", "-o")
    assert out.parent.is_dir() and not out.exists()
    with pytest.raises(UserError, match=r"^-o .*: is a folder; give a file name$"):
        output_file(tmp_path, "-o")
    (tmp_path / "afile").write_text("x")
    with pytest.raises(UserError, match=r"afile/m\.msgpack: .*afile is a file, not a folder$"):
        output_file(tmp_path / "afile" / "m.msgpack", "-o")


def test_output_folder_makes_it_and_refuses_a_file(tmp_path):
    assert output_folder(tmp_path / "a" / "b").is_dir()
    (tmp_path / "afile").write_text("x")
    with pytest.raises(UserError, match=r"^--out .*afile: is a file, not a folder$"):
        output_folder(tmp_path / "afile", "--out")
    with pytest.raises(UserError, match=r"a part of .* is a file"):
        output_folder(tmp_path / "afile" / "sub", "--out")


@pytest.mark.parametrize("argv, expected", [
    (["info", "{dir}"], "{dir}: is a folder, not a recording"),
    (["replay", "{dir}"], "{dir}: is a folder, not a recording"),
    (["record", "recover", "{dir}"], "{dir}: is a folder, not a recording"),
    (["export", str(RECORDING), "{dir}"], "{dir}: is a folder; give a file name"),
    (["record", "recover", str(RECORDING), "-o", "{dir}"], "-o {dir}: is a folder; give a file name"),
    (["record", "--out", "{dir}", "--force"], "--out {dir}: is a folder; give a file name"),
    (["record", "--dir", "{file}"], "--dir {file}: is a file, not a folder"),
    (["record", "--run-config", "{dir}"], "--run-config {dir}: is a folder, not a file"),
    (["train", "{demos}", "-o", "{file}/m.msgpack"], "-o {file}/m.msgpack: {file} is a file, not a folder"),
    (["eval", "{demos}", "-o", "{file}"], "-o {file}: is a file, not a folder"),
    (["regress", "regenerate", "--dir", "{file}"], "--dir {file}: is a file, not a folder"),
    (["up", "--model", "{dir}"], "--model {dir}: is a folder, not a model file"),
    (["up", "--scenario", "{dir}"], "--scenario {dir}: is a folder, not a file"),
    (["run", "predictor", "--model", "{dir}"], "--model {dir}: is a folder, not a model file"),
    (["topics", "--config", "{dir}"], "Zenoh configuration {dir}: Is a directory"),
])
def test_a_folder_or_file_in_the_wrong_place_is_one_line_naming_it(tmp_path, capsys, argv, expected):
    folder, afile, demos = tmp_path / "folder", tmp_path / "afile", tmp_path / "demos"
    folder.mkdir()
    afile.write_text("not a folder")
    save_demo_set(synth_ocwc(seed=1, n_per_env=1), demos)
    fill = {"dir": str(folder), "file": str(afile), "demos": str(demos)}
    assert main([a.format(**fill) for a in argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == f"pickassist {argv[0]}: error: {expected.format(**fill)}"
    assert "Traceback" not in "\n".join(err)
    assert afile.read_text() == "not a folder" and list(folder.iterdir()) == []


@pytest.mark.parametrize("argv, option", [
    (["export", str(RECORDING), "{special}", "--force"], ""),
    (["export", str(RECORDING), "{special}"], ""),
    (["record", "recover", str(RECORDING), "-o", "{special}", "--force"], "-o "),
    (["train", "{demos}", "-o", "{special}", "--force"], "-o "),
    # (a socket here: before the fix the recorder opened a FIFO to write, and waited for a reader)
    (["record", "--out", "{special}", "--force", "--connect", "tcp/127.0.0.1:9"], ""),
])
def test_an_output_that_is_not_a_regular_file_is_refused_even_with_force(tmp_path, capsys, argv, option):
    """``--force`` onto a FIFO (as root, even /dev/null) replaced it with a regular file:
    the output is written beside it and renamed onto it."""
    import os
    import socket
    import stat

    special = tmp_path / "special"
    if argv[0] == "record" and argv[1] != "recover":
        sock = socket.socket(socket.AF_UNIX)
        sock.bind(str(special))
        sock.close()
        kind, is_kind = "a socket", stat.S_ISSOCK
    else:
        os.mkfifo(special)
        kind, is_kind = "a named pipe (FIFO)", stat.S_ISFIFO
    save_demo_set(synth_ocwc(seed=1, n_per_env=1), tmp_path / "demos")
    fill = {"special": str(special), "demos": str(tmp_path / "demos")}
    assert main([a.format(**fill) for a in argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == (f"pickassist {argv[0]}: error: {option}{special}: is {kind}, not a regular "
                       "file; give a file to write (it would be replaced by one)")
    assert is_kind(os.stat(special).st_mode)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos", "special"]


def test_a_device_is_not_replaced_by_an_export(tmp_path):
    from pickassist.paths import refuse_special
    from pickassist.recording.export import export_json

    with pytest.raises(UserError, match=r"^/dev/null: is a character device, not a regular file"):
        export_json(RECORDING, "/dev/null", force=True)
    assert Path("/dev/null").is_char_device()
    assert refuse_special(tmp_path / "missing") == tmp_path / "missing"
    assert refuse_special(Path(__file__)) == Path(__file__)


def test_force_onto_a_symbolic_link_writes_the_file_it_points_to(tmp_path):
    """As a shell's ``>``: the link stays, its file gets the new output (it was replaced by
    a regular file, the link and the file it pointed to parted)."""
    target = tmp_path / "kept" / "export.mcap"
    target.parent.mkdir()
    target.write_bytes(b"an earlier export")
    link = tmp_path / "latest.mcap"
    link.symlink_to(target)
    assert output_file(link) == target
    assert main(["export", str(RECORDING), str(link), "--force"]) == 0
    assert link.is_symlink() and link.resolve() == target
    assert target.read_bytes()[:8] == b"\x89MCAP0\r\n"  # the new export, in the linked file


def test_the_cache_is_a_private_folder_of_this_user_or_none(tmp_path, monkeypatch):
    """What is cached steers the robot (its URDF, the self-filter's capsules): a folder
    another user made or may write in is not used (it was a predictable one in /tmp)."""
    import os
    import stat

    from pickassist import paths

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    d = paths.cache_dir()
    assert d == tmp_path / "xdg" / "pickassist" and stat.S_IMODE(d.stat().st_mode) == 0o700
    d.chmod(0o777)  # loosened: made private again
    assert paths.cache_dir() == d and stat.S_IMODE(d.stat().st_mode) == 0o700

    monkeypatch.setattr(paths, "_PRIVATE_CACHE", [])
    uid = os.getuid()
    monkeypatch.setattr(os, "getuid", lambda: uid + 1)  # as if another user had made it
    other = paths.cache_dir()
    assert other != d and stat.S_IMODE(other.stat().st_mode) == 0o700 and other.name.startswith("pickassist-cache-")
    assert paths.cache_dir() == other  # one for the process
    monkeypatch.undo()

    monkeypatch.setattr(paths, "_PRIVATE_CACHE", [])
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "link"))
    (tmp_path / "link").mkdir()
    (tmp_path / "link" / "pickassist").symlink_to(tmp_path / "elsewhere", target_is_directory=True)
    assert paths.cache_dir().name.startswith("pickassist-cache-")  # a link is not followed


def test_a_cached_urdf_that_is_not_the_models_is_written_again(tmp_path, monkeypatch):
    from pickassist.robot import model

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    path = Path(model._cached_urdf("<robot name='a'/>", "test"))
    assert path.read_text() == "<robot name='a'/>" and path.parent == tmp_path / "pickassist"
    path.write_text("<robot name='planted'/>")  # same name, other text
    assert model._cached_urdf("<robot name='a'/>", "test") == str(path)
    assert path.read_text() == "<robot name='a'/>"
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary file left
