"""``fwuav policy info PATH``: print a policy checkpoint's metadata as JSON."""
from __future__ import annotations

import argparse
from fwuav_drake.fileio import strict_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("policy", help="inspect learned-policy checkpoints",
                       description="Learned-policy checkpoints (learn/checkpoints.py).")
    psub = p.add_subparsers(dest="policy_command", metavar="ACTION")
    psub.required = True
    info = psub.add_parser("info", help="print the checkpoint metadata as JSON")
    info.add_argument("path", help="policy checkpoint (.pt)")
    info.add_argument("--no-history", action="store_true", help="leave out the training history")
    info.set_defaults(func=run_info)


def run_info(args: argparse.Namespace) -> int:
    from learn.checkpoints import read_policy_metadata

    meta = read_policy_metadata(args.path)
    if args.no_history:
        meta.pop("history", None)
    print(strict_json(meta, indent=1))
    return 0
