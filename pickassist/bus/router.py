"""A Zenoh router as a process: ``python -m pickassist.bus.router --port 7447``.

Opens a session in router mode from ``config/router.json5`` listening on
``tcp/127.0.0.1:<port>``, prints ``ready <port>`` on stdout once listening, and runs until
SIGINT or SIGTERM.  Tests start one per test on a free port (``tests/conftest.py``,
fixture ``zenoh_router``) and stop it by its PID.  ``--connect ENDPOINT`` (repeatable) links
it to another router, as a host's router links to the cell's other hosts' ``zenohd``: the
services on either side then see each other's keys and liveliness tokens.
``--access-control DIR`` holds every client to its role (:mod:`pickassist.bus.access`):
a cell whose hosts all connect to this one router (not with ``--connect``).
"""

from __future__ import annotations

import argparse
import signal
import sys

import zenoh

from pickassist.bus.session import DEFAULT_PORT, open_router, router_refused
from pickassist.cli.arg_types import check_port
from pickassist.errors import UserError


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pickassist.bus.router", description=__doc__.splitlines()[0])
    ap.add_argument("--port", type=int, default=DEFAULT_PORT, help="TCP port on 127.0.0.1 (default %(default)s)")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="another router to link to, e.g. tcp/127.0.0.1:7448 (repeatable, or "
                         "comma-separated)")
    ap.add_argument("--access-control", default=None, metavar="DIR",
                    help="admit only the users of the credentials directory DIR, each held to its role "
                         "(pickassist.bus.access; made there if it has none; copy a role's "
                         "DIR/<role>.credentials to the host that runs it)")
    ap.add_argument("--namespace", default=None, help="the cell's key prefix (for the access rules)")
    args = ap.parse_args(argv)
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        session = open_router(check_port(args.port), connect=",".join(args.connect),
                              access_dir=args.access_control, namespace=args.namespace)
    except UserError as exc:  # a --port outside 0..65535, a bad --connect endpoint or DIR
        print(f"router: error: {exc}", file=sys.stderr, flush=True)
        return 2
    except zenoh.ZError as exc:  # the port is taken
        print(f"router: error: {router_refused(args.port, exc)}", file=sys.stderr, flush=True)
        return 2
    print(f"ready {args.port}", flush=True)
    try:
        signal.sigwait({signal.SIGINT, signal.SIGTERM})
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
