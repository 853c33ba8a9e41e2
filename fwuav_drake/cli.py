"""The ``fwuav`` command line.

Each subcommand lives in the package that owns its work and exposes ``register(subparsers)``;
it is found through the ``fwuav.commands`` entry-point group of the installed distributions
(``pyproject.toml``), so this core package never imports the ``expert`` or ``learn`` layers
above it. A command module imports its heavy dependencies inside its handlers, so
``fwuav --help`` stays fast.
"""
from __future__ import annotations

import argparse
import re
import sys
from importlib.metadata import EntryPoint, entry_points
from typing import Any, Sequence

COMMAND_GROUP = "fwuav.commands"
#: ``--help`` order of the commands this distribution registers; others follow by name.
COMMAND_ORDER = ("simulate", "bench", "orbit", "evaluate", "expert", "train", "policy", "pipeline")


def registered(group: str) -> dict[str, EntryPoint]:
    """The entry points of ``group`` by name; ``RuntimeError`` when none is installed."""
    found = {ep.name: ep for ep in entry_points(group=group)}
    if not found:
        raise RuntimeError(f"no '{group}' entry points installed: reinstall the package (pip install -e .)")
    return found


def _ordered(names: Sequence[str]) -> list[str]:
    rank = {n: i for i, n in enumerate(COMMAND_ORDER)}
    return sorted(names, key=lambda n: (rank.get(n, len(rank)), n))


#: a value that starts with "-" and is a number or a comma-separated list of numbers (``-0.1,0,0``):
#: a flag's value, not an unknown option (argparse alone knows only single numbers)
_NUMBER = r"(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?"
NEGATIVE_NUMBERS = re.compile(rf"^-{_NUMBER}(,[-+]?{_NUMBER})*$")


class OneLineErrorParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose refusals are one line (``fwuav CMD: error: ...``) with exit
    status 2, like the errors the commands raise; subcommand parsers inherit the class. A value
    like ``-0.1,0,0`` is taken as a flag's value (``--wind -0.1,0,0``), as ``-0.1`` is."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = NEGATIVE_NUMBERS

    def error(self, message: str) -> None:  # type: ignore[override]
        if message.endswith("expected one argument"):
            message += " (a value that starts with '-' goes after '=', e.g. --wind-direction=-x)"
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every registered subcommand."""
    parser = OneLineErrorParser(prog="fwuav", description="fwuav-drake: the Monarch flapping-wing MAV on Drake")
    from . import __version__

    parser.add_argument("--version", action="version", version=f"fwuav-drake {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    commands = registered(COMMAND_GROUP)
    for name in _ordered(list(commands)):
        commands[name].load()(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``fwuav`` console script; returns the exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as stop:  # --help, --version, or a refused flag (already printed)
        return stop.code if isinstance(stop.code, int) else 2
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, RuntimeError) as err:
        print(f"fwuav {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"fwuav {args.command}: interrupted; finished work is kept", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
