"""argparse types shared by the sub-commands: a bad value is a usage error naming the
option (argparse turns ``ArgumentTypeError`` into one), before anything starts or
connects."""

from __future__ import annotations

import argparse
import re

from pickassist.errors import UserError

_NUMBER = r"(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
NEGATIVE_VALUES = re.compile(rf"^-{_NUMBER}(?:\s*,\s*-?{_NUMBER})*$")
"""What argparse takes for a value, not an option, though it starts with ``-``: a negative
number or a comma-separated list that starts with one (``--obstacle -0.1,0.2,0.3``).
argparse's own pattern has no lists, and no exponents."""


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser, reading :data:`NEGATIVE_VALUES` as values: ``--obstacle
    -0.1,0.2,0.3`` was argparse's "expected one argument" instead of the option's own
    check of its range.  The sub-command parsers are of this class too."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        # (argparse 3.11-3.13 sets this in __init__ and matches arguments that start with a
        # prefix character against it; no option of ours looks like a negative number)
        self._negative_number_matcher = NEGATIVE_VALUES

_KIND_NAMES = {int: "a whole number", float: "a number"}


def _number(kind, text: str):
    try:
        return kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {_KIND_NAMES[kind]}, got {text!r}") from None


def positive(kind):
    """A number of ``kind`` (``int``, ``float``) over 0: durations, timeouts, counts."""
    def parse(text: str):
        value = _number(kind, text)
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be over 0, got {text!r}")
        return value
    parse.__name__ = f"positive {kind.__name__}"
    return parse


def non_negative_int(text: str) -> int:
    """A whole number of 0 or more: seeds (numpy's generators take no negative seed)."""
    value = _number(int, text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {text!r}")
    return value


def check_port(port: int) -> int:
    """A router port on 127.0.0.1 (0: any free one), else UserError naming ``--port``: the
    commands that bring up a cell check it before anything starts."""
    if not 0 <= port <= 65535:
        raise UserError(f"--port {port} outside 0..65535")
    return port


def key_expr(text: str) -> str:
    """A Zenoh key expression: Zenoh's own parser says what is wrong with one (it raised
    ZError, with a traceback, only when the subscriber was declared)."""
    import zenoh

    from pickassist.bus.session import zenoh_reason

    try:
        zenoh.KeyExpr(text)
    except zenoh.ZError as exc:
        raise argparse.ArgumentTypeError(f"{text!r} is not a key expression: {zenoh_reason(exc)}") from None
    return text


def namespace(text: str) -> str:
    """A cell's key prefix (:func:`pickassist.bus.keys.check_namespace`): refused at the
    command, not by every service the launcher then restarts over and over."""
    from pickassist.bus.keys import check_namespace

    try:
        check_namespace(text)
    except UserError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def forecast_config(args: argparse.Namespace):
    """The :class:`~pickassist.forecast.ForecastConfig` of ``--n-basis``, ``--n-points``
    and ``--obs-noise``; UserError naming each option whose value it cannot use."""
    from pickassist.forecast import ForecastConfig

    config = ForecastConfig(n_basis=args.n_basis, n_points=args.n_points, obs_noise=args.obs_noise)
    problems = config.problems()
    if problems:
        raise UserError("; ".join(f"--{name.replace('_', '-')}: {why}" for name, why in problems))
    return config


def camera_name(text: str) -> str:
    """``--camera``: one key segment (``camera/<name>/rgbd``); was refused only when the
    subscription was made, as "camera_frame name ''"."""
    from pickassist.bus.keys import check_segment

    try:
        return check_segment(text, "camera name")
    except UserError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
