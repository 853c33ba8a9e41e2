"""``fwuav evaluate robustness``: every condition of a disturbance set for a list of policies and
the MPC expert (``learn.evaluation.robustness``); writes ``OUT.json`` and the table ``OUT.md``."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Callable


def register_robustness(esub: argparse._SubParsersAction, orbit_args: Callable[[argparse.ArgumentParser], None]) -> None:
    from fwuav_drake.validation import float_flag, int_flag
    from learn.evaluation.robustness import RobustnessSettings

    d = RobustnessSettings()
    q = esub.add_parser("robustness", help="diverged runs and final errors per disturbance condition and controller",
                        description="Fly policies (nominal orbit, nominal policy) and the MPC expert on disturbed "
                                    "plants: every condition of a disturbance set, on a small fixed subset of the "
                                    "evaluation set. Writes OUT (JSON) and the markdown table next to it (.md).")
    orbit_args(q)
    q.add_argument("--policy", dest="policies", action="append", default=[], metavar="NAME=PATH.pt",
                   help="a policy checkpoint (repeat)")
    q.add_argument("--policies-dir", default=None, help="every train-<method>/policy.pt of a pipeline folder")
    q.add_argument("--disturbance-set", default="default", metavar="FILE|NAME",
                   help="a shipped set (default, quick) or a JSON file of conditions (default: default)")
    q.add_argument("--condition", dest="conditions", action="append", default=[], metavar="NAME",
                   help="run only this condition of the set (repeat)")
    q.add_argument("--n-hardest", type=int_flag(minimum=0), default=d.n_hardest,
                   help=f"policies: hardest initial conditions (default {d.n_hardest})")
    q.add_argument("--n-spread", type=int_flag(minimum=0), default=d.n_spread,
                   help=f"policies: conditions spread over the rest (default {d.n_spread})")
    q.add_argument("--periods", type=int_flag(minimum=1, maximum=100_000), default=d.periods,
                   help=f"policies: periods per run (default {d.periods})")
    q.add_argument("--expert-n-ics", type=int_flag(minimum=0), default=d.expert_n_ics,
                   help=f"MPC expert: runs, spread over the policies' (default {d.expert_n_ics}; 0 = no expert; "
                        "1-3 s per run and period)")
    q.add_argument("--expert-periods", type=int_flag(minimum=1, maximum=100_000), default=d.expert_periods,
                   help=f"MPC expert: periods per run (default {d.expert_periods})")
    q.add_argument("--expert-slope-effort", type=float_flag(minimum=0.0), default=0.0, metavar="LAMBDA",
                   help="the expert's MPC slope-effort weight (default 0, the paper's objective; the smooth-expert "
                        "data set used 1e-3)")
    q.add_argument("--workers", type=int_flag(minimum=1, maximum=1024), default=1,
                   help="processes for the policies' runs and the expert's labels (default 1)")
    q.add_argument("--out", required=True, help="result JSON (the table goes to the same name with .md)")
    q.set_defaults(func=run_robustness_command)


def run_robustness_command(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from fwuav_drake.fileio import atomic_write_text, strict_json
    from learn.checkpoints import load_policy
    from learn.evaluation import evaluation_initial_conditions
    from learn.evaluation.disturbance_sets import load_disturbance_set
    from learn.evaluation.robustness import RobustnessSettings, robustness_table, run_robustness

    from .evaluation_orbit import command_orbit
    from .evaluate_proxy import policy_paths

    settings = RobustnessSettings(n_hardest=args.n_hardest, n_spread=args.n_spread, periods=args.periods,
                                  expert_n_ics=args.expert_n_ics, expert_periods=args.expert_periods)
    conditions = load_disturbance_set(args.disturbance_set)
    if args.conditions:
        names = [c.name for c in conditions]
        unknown = [n for n in args.conditions if n not in names]
        if unknown:
            raise ValueError(f"--condition {unknown} not in the set {args.disturbance_set!r}; its conditions: {names}")
        conditions = tuple(c for c in conditions if c.name in args.conditions)
    paths = policy_paths(args) if (args.policies or args.policies_dir) else {}
    if not paths and settings.expert_n_ics == 0:
        raise ValueError("nothing to run: give --policy/--policies-dir, or the expert (--expert-n-ics > 0)")
    out = Path(args.out)
    if out.suffix == ".md":
        raise ValueError(f"--out {out}: the JSON result cannot end in .md (the table is written to OUT.md)")
    # --velocity or --orbit; else the shipped orbit the checkpoints were trained on (as `evaluate proxy`);
    # the expert alone: the default
    orbit = command_orbit(args, list(paths.values()))
    policies = {name: load_policy(p, orbit=orbit, variant=args.variant) for name, p in paths.items()}
    kept = evaluation_initial_conditions(orbit, n_base=args.n_base, seed=args.ic_seed).kept_only()
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    if settings.expert_n_ics:
        from expert.expert_policy import ExpertPolicy
        from expert.mpc import MPCConfig
        from fwuav_drake.executors import open_executor

        mpc = replace(MPCConfig(), slope_effort_weight=args.expert_slope_effort)
        with open_executor(workers=args.workers) as executor:
            expert = ExpertPolicy(orbit=orbit, config=mpc, executor=executor, seed=0, strict=False)
            result = run_robustness(policies, orbit, kept, conditions, settings=settings, expert=expert,
                                    expert_name="MPC expert", workers=args.workers, log=log)
        result["expert_mpc"] = mpc.to_dict()
    else:
        result = run_robustness(policies, orbit, kept, conditions, settings=settings, workers=args.workers, log=log)
    result["policies"] = {name: str(p) for name, p in paths.items()}
    result["disturbance_set"] = str(args.disturbance_set)
    text = strict_json(result, indent=1)
    atomic_write_text(out, text + "\n")
    table = robustness_table(result)
    atomic_write_text(out.with_suffix(".md"), table)
    print(table, file=sys.stderr)
    print(strict_json({"out": str(out), "table": str(out.with_suffix(".md"))}))
    return 0
