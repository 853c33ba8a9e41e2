"""``fwuav bench NAME``: benchmarks that print one JSON object on standard output."""
from __future__ import annotations

import argparse
import importlib
import json

#: benchmark name -> "module:function"; each function takes the parsed args, returns a dict.
BENCHMARKS = {
    "coil": "learn.benchmarks:bench_coil",
    "orbit": "expert.orbit_bench:bench_orbit",
    "evaluate": "learn.evaluation.bench:bench_evaluate",
    "dynamics": "fwuav_drake.benchmarks:bench_dynamics",
    "expert": "expert.bench:bench_expert",
    "diagram": "fwuav_drake.systems_bench:bench_diagram",
}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="run a benchmark and print JSON",
                       description="Benchmarks; each prints one JSON object.")
    p.add_argument("name", choices=sorted(BENCHMARKS), help="which benchmark")
    p.add_argument("--quick", action="store_true", help="fewer repetitions (smoke run)")
    p.add_argument("--variant", choices=("reference", "consistent"), default=None,
                   help="model variant (default: the benchmark's own; consistent for coil, reference otherwise)")
    p.add_argument("--problems", type=int, default=None, help="expert: MPC problems to solve (default 20)")
    p.add_argument("--baseline-problems", type=int, default=None,
                   help="expert: problems also solved by the baseline (default 1)")
    p.add_argument("--baseline-cap-s", type=float, default=None,
                   help="expert: time cap per baseline solve [s] (default 900; a capped time is a lower bound)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    module, func = BENCHMARKS[args.name].split(":")
    result = getattr(importlib.import_module(module), func)(args)
    print(json.dumps(result))
    return 0
