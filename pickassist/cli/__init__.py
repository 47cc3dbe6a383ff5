"""The ``pickassist`` command line.

Each sub-command lives in its own module with a ``register(subparsers)`` function that
adds its parser and sets ``func``; this module only assembles them.  User mistakes
(:class:`pickassist.errors.UserError`) print one line and exit 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from pickassist import __version__
from pickassist.cli.arg_types import ArgumentParser
from pickassist.errors import UserError

# Modules providing sub-commands, in the order they appear in --help.
COMMAND_MODULES = [
    "pickassist.cli.demos_cmd",
    "pickassist.cli.eval_cmd",
    "pickassist.cli.train_cmd",
    "pickassist.cli.cell_cmds",
    "pickassist.cli.scenario_cmd",
    "pickassist.cli.regress_cmd",
    "pickassist.cli.bus_cmds",
    "pickassist.cli.access_cmd",
]


def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(
        prog="pickassist",
        description="Proactive robot assistance: EIProMP prediction, demonstrations, the cell.",
    )
    parser.add_argument("--version", action="version", version=f"pickassist {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        rc = args.func(args)
    except UserError as exc:
        print(f"pickassist {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `pickassist info FILE | head`: the reader went away
        sys.stderr.close()
        return 0
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
