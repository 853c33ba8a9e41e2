"""``fwuav bench NAME``: benchmarks that print one JSON object on standard output, with the
machine (processor model, vector extensions, load) under ``"machine"``."""
from __future__ import annotations

import argparse

from ..cli import registered
from ..fileio import strict_json
from ..validation import float_flag, int_flag

#: Entry-point group of the benchmarks: name -> function(parsed args) -> JSON-ready dict.
BENCHMARK_GROUP = "fwuav.benchmarks"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="run a benchmark and print JSON",
                       description="Benchmarks; each prints one JSON object.")
    p.add_argument("name", choices=sorted(registered(BENCHMARK_GROUP)), help="which benchmark")
    p.add_argument("--quick", action="store_true", help="fewer repetitions (smoke run)")
    p.add_argument("--variant", choices=("reference", "consistent"), default=None,
                   help="model variant (default: the benchmark's own; consistent for coil, reference otherwise)")
    p.add_argument("--problems", type=int_flag(minimum=1), default=None, help="expert: MPC problems to solve (default 20)")
    p.add_argument("--baseline-problems", type=int_flag(minimum=0), default=None,
                   help="expert: problems also solved by the baseline (default 1)")
    p.add_argument("--baseline-cap-s", type=float_flag(minimum=0.0, min_exclusive=True), default=None,
                   help="expert: time cap per baseline solve [s] (default 900; a capped time is a lower bound)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..benchmarks import machine_info

    result = registered(BENCHMARK_GROUP)[args.name].load()(args)
    result.setdefault("machine", machine_info())  # every benchmark names the processor it ran on
    print(strict_json(result))
    return 0
