"""Access control for the compose cell: the router's configuration and the secrets' names.

``compose.access.yaml``, merged over ``compose.yaml`` (``docker compose -f compose.yaml -f
compose.access.yaml up``), runs the cell under the rules of :mod:`pickassist.bus.access`:

- the ``zenoh`` router container runs ``config/compose-router-access.json5``, which is
  ``config/compose-router.json5`` with user-password authentication against the
  dictionary mounted as the secret :data:`ROUTER_SECRET`, and the ``access_control`` rules
  of every role (:func:`router_config_text` writes it; ``pickassist access compose-config``
  regenerates the file when the roles change, and a test fails while it is out of date);
- each service container gets its role's credentials as the secret named after the role,
  at ``/run/secrets/<role>``, and :data:`~pickassist.bus.access.CREDENTIALS_ENV` pointing
  there;
- the secrets are the files ``pickassist access credentials secrets`` writes
  (:func:`~pickassist.bus.access.write_credentials`) beside ``compose.yaml``; they are not
  in the repository nor in the image.

The configuration holds no password, so it is committed; the passwords exist only in the
user's ``secrets/``.  Pure apart from reading the base configuration: no Zenoh session.
"""

from __future__ import annotations

import json

import json5

from pickassist.bus import access
from pickassist.bus.session import config_path, with_access_control
from pickassist.paths import read_text

BASE_CONFIG = "compose-router"
"""The compose router's configuration without access control (``config/``)."""
ACCESS_CONFIG = "compose-router-access"
"""The one with it, made from :data:`BASE_CONFIG` by :func:`router_config_text`."""
SECRETS_DIR = "secrets"
"""Where ``compose.access.yaml`` takes the credentials from, beside ``compose.yaml``."""
SECRETS_MOUNT = "/run/secrets"
"""Where compose mounts a container's secrets (one file per secret, named after it)."""
ROUTER_SECRET = "router_dictionary"
"""The secret holding the router's :data:`~pickassist.bus.access.DICTIONARY_FILE`."""

_HEADER = """\
// Made by `pickassist access compose-config` from compose-router.json5 and the roles of
// pickassist.bus.access (do not edit: run that command again; tests/test_compose.py
// fails while this file is out of date).  The compose router with access control, for
// compose.access.yaml: it admits only the users of the dictionary mounted as the secret
// router_dictionary (`pickassist access credentials secrets` writes it) and lets each
// role put and receive only its own keys.  No password is in this file.
"""


def secret_path(secret: str) -> str:
    """Where a container finds the secret ``secret``."""
    return f"{SECRETS_MOUNT}/{secret}"


def router_config(namespace: str | None = None) -> dict:
    """The compose router's configuration with the cell's access control (keys of ``namespace``)."""
    path = config_path(BASE_CONFIG)
    base = json5.loads(read_text(path, f"Zenoh configuration {path}"))
    return with_access_control(base, secret_path(ROUTER_SECRET), namespace)


def router_config_text(namespace: str | None = None) -> str:
    """:func:`router_config` as the text of ``config/compose-router-access.json5``."""
    cfg = router_config(namespace)
    acl = cfg.pop("access_control")
    lines = [json.dumps(cfg, indent=2).removesuffix("\n}") + ",", '  "access_control": {']
    for field, value in acl.items():  # a rule, subject or policy a line (JSON5: trailing commas)
        if isinstance(value, list):
            lines += [f'    "{field}": [', *(f"      {json.dumps(item)}," for item in value), "    ],"]
        else:
            lines.append(f'    "{field}": {json.dumps(value)},')
    return _HEADER + "\n".join(lines + ["  },", "}"]) + "\n"


def credentials_secrets(roles=None) -> dict[str, str]:
    """Compose's secret per role (named after it) and the router's, each with the file of
    ``secrets/`` it is read from (the names :func:`~pickassist.bus.access.write_credentials`
    gives them)."""
    files = {name: f"./{SECRETS_DIR}/{name}.credentials" for name in (roles or access.ROLES)}
    files[ROUTER_SECRET] = f"./{SECRETS_DIR}/{access.DICTIONARY_FILE}"
    return files
