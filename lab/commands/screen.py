"""``fwuav lab screen``: the contraction screen on held-out draws (``lab.contraction_screen``).

Prints, per policy, the first-period rises, near-rises and largest error ratio over the held-out
draws (JSON on standard output, a table on standard error).
"""
from __future__ import annotations

import argparse
import sys


def _seeds(text: str) -> tuple[int, ...]:
    from fwuav_drake.validation import SEED_MAX

    try:
        seeds = tuple(int(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integer seeds, got {text!r}") from None
    if not seeds or any(s < 0 or s > SEED_MAX for s in seeds) or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"expected distinct seeds in [0, {SEED_MAX}], got {text!r}")
    return seeds


def register_screen(esub: argparse._SubParsersAction) -> None:
    from fwuav_drake.validation import float_flag, int_flag
    from lab.contraction_screen import ScreenSettings
    from learn.commands.evaluate_proxy import add_policy_args

    d = ScreenSettings()
    q = esub.add_parser("screen", help="first-period error ratios on held-out draws of initial conditions",
                        description="Count, per policy, the runs whose W-error rises in the first period (and the "
                                    "near-rises) on held-out draws: the evaluation set's rule with other seeds.")
    q.add_argument("--orbit", default=None, help="orbit file (default: the shipped orbit the checkpoints were trained on)")
    q.add_argument("--variant", choices=("reference", "consistent"), default=None, help="checks the checkpoints' variant")
    add_policy_args(q)
    q.add_argument("--ic-seeds", type=_seeds, default=d.seeds,
                   help=f"stream seeds of the held-out draws (default {','.join(map(str, d.seeds))}; 1 is the evaluation set)")
    q.add_argument("--periods", type=int_flag(minimum=2, maximum=100_000), default=d.periods,
                   help=f"periods per run (default {d.periods})")
    q.add_argument("--min-initial-error", type=float_flag(minimum=0.0), default=d.min_initial_error,
                   help=f"count only runs with a larger initial W-error (default {d.min_initial_error:g})")
    q.add_argument("--workers", type=int_flag(minimum=1, maximum=1024), default=1, help="worker processes (default 1)")
    q.add_argument("--out", default=None, help="also write the JSON here")
    q.set_defaults(func=run_screen_command)


def run_screen_command(args: argparse.Namespace) -> int:
    from lab.contraction_screen import EVALUATION_SET_SEED, ScreenSettings, contraction_screen
    from learn.commands.evaluate_proxy import load_named_policies, write_result

    settings = ScreenSettings(seeds=args.ic_seeds, periods=args.periods, min_initial_error=args.min_initial_error)
    paths, orbit, policies = load_named_policies(args)
    if EVALUATION_SET_SEED in settings.seeds:
        print(f"fwuav lab screen: warning: seed {EVALUATION_SET_SEED} is the evaluation set's own; choosing on it "
              f"tunes to it", file=sys.stderr)
    result = contraction_screen(policies, orbit, settings, workers=args.workers)
    text = write_result(result, args, orbit, paths)
    n = sum(result["conditions"].values())
    print(f"screen: {n} conditions (seeds {','.join(map(str, settings.seeds))}) x {settings.periods} periods "
          f"({orbit.variant}); runs with E0 > {settings.min_initial_error:g}", file=sys.stderr)
    for name, m in result["methods"].items():
        near = "  ".join(f"E1/E0>{k} {v:5d}" for k, v in m["near_rises"].items())
        mx = "-" if m["max_ratio"] is None else f"{m['max_ratio']:.3f}"
        print(f"  {name:12s} rises {m['rises']:4d}  {near}  max E1/E0 {mx}  later rises {m['later_rises']}  "
              f"diverged {m['diverged']}  ({m['wall_s']:.0f} s)", file=sys.stderr)
    print(text)
    return 0
