"""``pickassist access``: credentials and router configuration for a cell under access control.

* ``pickassist access credentials DIR`` makes a password per role in DIR
  (:func:`pickassist.bus.access.write_credentials`; roles that have one keep it): the
  secrets of ``compose.access.yaml`` (DIR ``secrets``), or the files to copy to the
  hosts of a cell spread over several.
* ``pickassist access compose-config [-o FILE]`` writes the compose router's configuration
  with access control (:mod:`pickassist.bus.compose_access`; default
  ``config/compose-router-access.json5``, the file compose mounts).
"""

from __future__ import annotations

from pathlib import Path

from pickassist.cli.arg_types import namespace


def register(sub) -> None:
    p = sub.add_parser("access", help="credentials and router configuration for access control on the bus",
                       description="Access control on the bus (pickassist.bus.access): every process "
                                   "authenticates as its role and may put and receive only its own keys.")
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    c = actions.add_parser("credentials", help="make a password per role in DIR (kept where there is one)",
                           description="Write <role>.credentials for each role and the router's "
                                       "router.dictionary into DIR (made private: mode 0700, files 0600). "
                                       "A role whose file is there keeps its password.")
    c.add_argument("dir", type=Path, metavar="DIR", help="credentials directory (compose.access.yaml: secrets)")
    c.set_defaults(func=_credentials)
    g = actions.add_parser("compose-config", help="write the compose router's configuration with access control",
                           description="Write config/compose-router.json5 with user-password authentication "
                                       "and the roles' rules, for compose.access.yaml.")
    g.add_argument("-o", "--out", type=Path, default=None,
                   help="file to write (default config/compose-router-access.json5)")
    g.add_argument("--namespace", type=namespace, default=None,
                   help="the cell's key prefix, if its services use one")
    g.set_defaults(func=_compose_config)


def _credentials(args) -> int:
    from pickassist.bus import access
    from pickassist.errors import UserError

    if args.dir.exists() and not args.dir.is_dir():
        raise UserError(f"access credentials {args.dir}: not a directory")
    d = access.write_credentials(args.dir)
    print(f"{d}: credentials of {', '.join(access.ROLES)} and the router's {access.DICTIONARY_FILE}")
    return 0


def _compose_config(args) -> int:
    from pickassist.bus import compose_access
    from pickassist.bus.session import config_path
    from pickassist.errors import UserError
    from pickassist.paths import os_reason, output_file, refuse_special, write_atomic

    out = args.out if args.out is not None else config_path(compose_access.ACCESS_CONFIG)
    path = refuse_special(output_file(out, "-o"), "-o")
    try:  # (a router (re)starting meanwhile reads the old file or the new one)
        write_atomic(path, compose_access.router_config_text(args.namespace))
    except OSError as exc:
        raise UserError(f"-o {out}: cannot write ({os_reason(exc)})") from None
    print(f"wrote {path}")
    return 0
