"""Checks of the files and folders a user names on the command line.

A folder given where a file belongs (``--model runs/``), or a file where a folder belongs
(``--out report.json``), otherwise ends in ``IsADirectoryError`` or ``FileExistsError``
deep inside a writer, with a traceback.  These checks turn it into one
:class:`~pickassist.errors.UserError` naming the option and the path, before anything
is read or written.
"""

from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path

from pickassist.errors import UserError

__all__ = ["cache_dir", "input_file", "os_reason", "output_file", "output_folder", "refuse_existing",
           "refuse_special", "write_atomic"]


def _named(path: Path, what: str | None) -> str:
    return f"{what} {path}" if what else str(path)


def input_file(path: str | os.PathLike, what: str | None = None, kind: str = "file") -> Path:
    """``path`` as a Path if it is a readable file, else UserError naming it.

    ``what`` names the option it came from (``"--model"``); ``kind`` what the file is
    (``"recording"``), for the message.
    """
    p = Path(path)
    if p.is_dir():
        raise UserError(f"{_named(p, what)}: is a folder, not a {kind}")
    if not p.exists():
        raise UserError(f"{_named(p, what)}: no such {kind}")
    if not os.access(p, os.R_OK):
        raise UserError(f"{_named(p, what)}: not readable (permission denied)")
    return p


def output_file(path: str | os.PathLike, what: str | None = None) -> Path:
    """``path`` as a Path a file can be written to, its folder made; UserError if it is a
    folder or its folder cannot be made (a file is in the way).  A symbolic link gives the
    file it points to, as a shell's ``>`` does: outputs are written beside their file and
    renamed onto it, which put a regular file in the link's place."""
    p = Path(path)
    if p.is_symlink():
        p = Path(os.path.realpath(p))
    if p.is_dir():
        raise UserError(f"{_named(p, what)}: is a folder; give a file name")
    _make_folder(p.parent, what, p)
    return p


def output_folder(path: str | os.PathLike, what: str | None = None) -> Path:
    """``path`` as a Path of an existing folder (made with its parents if missing);
    UserError if it or one of its parents is a file."""
    p = Path(path)
    _make_folder(p, what, p)
    return p


def _make_folder(folder: Path, what: str | None, named: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        where = "" if folder == named else f" {folder}"
        raise UserError(f"{_named(named, what)}:{where} is a file, not a folder") from None
    except NotADirectoryError:
        raise UserError(f"{_named(named, what)}: a part of {folder} is a file, not a folder") from None
    except PermissionError:
        raise UserError(f"{_named(named, what)}: cannot make folder {folder} (permission denied)") from None
    except OSError as exc:  # a read-only file system, /proc, ...
        raise UserError(f"{_named(named, what)}: cannot make folder {folder} ({os_reason(exc)})") from None
    # an existing folder may still refuse files (permissions, an immutable or read-only
    # mount, /sys): found by writing one, as the access bits do not tell root the answer
    try:
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".write-check-"):
            pass
    except OSError as exc:
        raise UserError(f"{_named(named, what)}: cannot write in {folder} ({os_reason(exc)})") from None


def read_text(path: Path, where: str) -> str:
    """``path``'s UTF-8 text; UserError starting with ``where`` (the file, and what it is
    for) if it cannot be read or is not text (a recording or a binary given by mistake).
    A missing file is left to the caller, as FileNotFoundError: some look elsewhere."""
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise UserError(f"{where}: not UTF-8 text: {exc.reason} at byte {exc.start}") from None
    except FileNotFoundError:
        raise
    except OSError as exc:  # a folder, or not readable
        raise UserError(f"{where}: {exc.strerror}") from None


def os_reason(exc: OSError) -> str:
    """Why an operating-system call failed, for a message: ``permission denied``."""
    return (exc.strerror or type(exc).__name__).lower()


_SPECIAL_FILES = ((stat.S_ISFIFO, "a named pipe (FIFO)"), (stat.S_ISCHR, "a character device"),
                  (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def refuse_special(path: Path, what: str | None = None) -> Path:
    """``path``, unless it exists and is not a regular file (a FIFO, ``/dev/null``): outputs
    are written beside it and renamed onto it, which replaced such a file with a regular
    one, even with ``--force`` meant for an earlier output (UserError naming ``what``)."""
    try:
        mode = os.stat(path).st_mode
    except OSError:  # missing (or unreadable: the writer says so)
        return path
    if stat.S_ISREG(mode) or stat.S_ISDIR(mode):  # (a folder is output_file's to name)
        return path
    kind = next((name for test, name in _SPECIAL_FILES if test(mode)), "not a regular file")
    raise UserError(f"{_named(path, what)}: is {kind}, not a regular file; give a file to write "
                    f"(it would be replaced by one)")


def refuse_existing(path: Path, force: bool, what: str | None = None) -> Path:
    """``path``, unless it exists and ``force`` is not given: a recording, an export or a
    model made before is not lost to a typo (UserError naming ``what``, the option); nor,
    even with ``force``, a file that is not a regular one (:func:`refuse_special`)."""
    refuse_special(path, what)
    if path.exists() and not force:
        raise UserError(f"{_named(path, what)} exists: give another file, or --force to overwrite it")
    return path


_PRIVATE_CACHE: list[Path] = []


def cache_dir() -> Path:
    """This user's cache folder: ``$XDG_CACHE_HOME/pickassist`` (``~/.cache/pickassist``).

    What is cached there steers the robot (the URDF the executor's IK and clearance checks
    load, the self-filter's capsules, the grasp's gripper model), so the folder is made
    private (0700) and used only if this user owns it and no one else may write in it;
    otherwise (or where it cannot be made: a read-only home) a private temporary folder
    for this process, removed at its exit.  (The cache was a predictable folder in /tmp
    that another user could have made first and filled.)
    """
    root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "pickassist"
    try:
        root.mkdir(mode=0o700, parents=True, exist_ok=True)
        st = root.lstat()
        if stat.S_ISDIR(st.st_mode) and st.st_uid == os.getuid():
            if st.st_mode & 0o077:
                root.chmod(0o700)
            return root
    except OSError:
        pass
    if not _PRIVATE_CACHE:
        import atexit
        import shutil

        d = Path(tempfile.mkdtemp(prefix="pickassist-cache-"))
        atexit.register(shutil.rmtree, d, ignore_errors=True)
        _PRIVATE_CACHE.append(d)
    return _PRIVATE_CACHE[0]


def write_atomic(path: Path, data: bytes | str) -> None:
    """Write ``path`` through a temporary file of an unpredictable name beside it, renamed
    onto it: a concurrent reader sees the old file or the new one, never half of one."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
