"""What every service's ``main`` shares: the bus options and the start-up contract.

``python -m services.<name>`` takes ``--namespace``, ``--config`` and ``--connect``
(:func:`add_bus_arguments`); :func:`start` builds the service, turns a user mistake into
one line on stderr and exit status 2, prints one JSON line saying what started, and runs
it until SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Callable

from pickassist.errors import UserError

__all__ = ["add_bus_arguments", "start"]


def add_bus_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--namespace", default=None, help="key prefix of this cell")
    ap.add_argument("--config", default=None, help="Zenoh configuration name or file (default client)")
    ap.add_argument("--connect", default=None, help="connect endpoint(s), e.g. tcp/127.0.0.1:7447")


def start(name: str, build: Callable[[], object], info: dict | Callable[[], dict] | None = None) -> int:
    """Build the service (``build()`` returns an object with ``run()``) and run it.

    A :class:`UserError` from either (``run()`` opens the session: Zenoh refuses an endpoint
    or a listening port in use only then) is one line on stderr and exit status 2.
    """
    try:
        svc = build()
        details = info() if callable(info) else (info or {})
    except UserError as exc:
        return _refused(name, exc)
    print(json.dumps({"service": name, **details}), flush=True)
    try:
        return svc.run()
    except UserError as exc:
        return _refused(name, exc)


def _refused(name: str, exc: UserError) -> int:
    print(f"{name}: error: {exc}", file=sys.stderr, flush=True)
    return 2
