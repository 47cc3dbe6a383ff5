"""``--access-control [DIR]`` of ``up``, ``scenario`` and ``run``: the cell's bus under
Zenoh access control (:mod:`pickassist.bus.access`)."""

from __future__ import annotations

import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from pickassist.bus import access
from pickassist.errors import UserError

HELP = ("hold every process to its role on the bus (pickassist.bus.access): the router admits only "
        "the users of the credentials directory DIR (made there if it has none) and lets each put "
        "and receive only its own keys; without DIR, a private temporary directory removed when "
        "the cell stops")


def add_option(parser) -> None:
    parser.add_argument("--access-control", nargs="?", const="", default=None, metavar="DIR", help=HELP)


@contextmanager
def credentials_dir(value: str | None) -> Iterator[Path | None]:
    """The credentials directory of ``--access-control``'s value (None: off).  Made (with
    every role's credentials) before the cell starts, so a bad DIR is an error up front; a
    temporary one is removed afterwards, a given one kept (other hosts use its files)."""
    if value is None:
        yield None
        return
    if value == "":
        d = Path(tempfile.mkdtemp(prefix="pickassist-access-"))
        try:
            yield access.write_credentials(d)
        finally:
            shutil.rmtree(d, ignore_errors=True)
        return
    d = Path(value).resolve()  # (the services run in the repository, not here)
    if d.exists() and not d.is_dir():
        raise UserError(f"--access-control {value}: not a directory")
    yield access.write_credentials(d)
