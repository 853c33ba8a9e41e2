"""The ``fwuav`` command line. Each subcommand lives in its own module that exposes
``register(subparsers)``; modules of other packages (``expert``, ``learn``) are imported lazily
only when present, so ``fwuav --help`` stays fast."""
from __future__ import annotations

import argparse
import importlib
import sys
from typing import Sequence

#: Modules that add subcommands, in ``--help`` order.
COMMAND_MODULES = (
    "fwuav_drake.commands.simulate",
    "fwuav_drake.commands.bench",
    "fwuav_drake.commands.orbit",
    "fwuav_drake.commands.evaluate",
    "fwuav_drake.commands.expert",
    "fwuav_drake.commands.train",
    "fwuav_drake.commands.policy",
    "fwuav_drake.commands.pipeline",
)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every registered subcommand."""
    parser = argparse.ArgumentParser(prog="fwuav", description="fwuav-drake: the Monarch flapping-wing MAV on Drake")
    from . import __version__

    parser.add_argument("--version", action="version", version=f"fwuav-drake {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``fwuav`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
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
