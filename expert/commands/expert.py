"""``fwuav expert``: the MPC expert's data sets (``dataset``, ``info``) and one closed-loop run (``run``)."""
from __future__ import annotations

import argparse

import numpy as np

from fwuav_drake.fileio import strict_json
from fwuav_drake.validation import float_flag, int_flag, seed_flag

#: The help of ``--slope-effort-weight`` (``fwuav expert dataset``, ``fwuav train dagger|dart``).
SLOPE_EFFORT_WEIGHT_HELP = ("lambda of a slope-effort term lambda/2 sum u^2 in the MPC objective (default 0: the "
                            "paper's objective; the 'smooth-expert' recipe uses 1e-3, docs/learning.md)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("expert", help="MPC expert: demonstration data sets and runs",
                       description="The MPC expert (expert/): generate/resume data sets, summarise them, run it.")
    esub = p.add_subparsers(dest="expert_command", metavar="SUBCOMMAND")
    esub.required = True

    d = esub.add_parser("dataset", help="generate or resume a demonstration data set (kill-safe)",
                        description="Sample initial conditions (decisions.md), run 3 MPC periods each, store the "
                                    "accepted pairs in atomic shards with a manifest. Re-running with the same "
                                    "arguments resumes and ends with the same data set.")
    d.add_argument("--orbit", default=None, help="orbit file (default: the shipped orbit of --variant)")
    d.add_argument("--variant", choices=("reference", "consistent"), default="consistent",
                   help="with no --orbit: which shipped orbit (default consistent)")
    d.add_argument("--n-ics", type=int_flag(minimum=1, maximum=1_000_000), required=True, help="initial conditions (upper bound with --target-pairs)")
    d.add_argument("--seed", type=seed_flag(), required=True, help="seed of the initial conditions and retries")
    d.add_argument("--out", required=True, help="data-set directory")
    d.add_argument("--workers", type=int_flag(minimum=1, maximum=1024), default=1, help="local worker processes (default 1)")
    d.add_argument("--scheduler", default=None, help="Dask scheduler address (e.g. tcp://host:8786)")
    d.add_argument("--periods", type=int_flag(minimum=1, maximum=1000), default=3, help="MPC periods per initial condition (default 3)")
    d.add_argument("--target-pairs", type=int_flag(minimum=1), default=None,
                   help="stop when the runs in IC order give this many expert pairs (the paper's 1287)")
    d.add_argument("--n-zero", type=int_flag(minimum=0), default=300, help="zero pairs appended (default 300)")
    d.add_argument("--solver", choices=("snopt", "ipopt", "sqp"), default="sqp",
                   help="sqp (default: the project's Gauss-Newton SQP), or snopt/ipopt started from the SQP point")
    d.add_argument("--major-iterations", type=int_flag(minimum=1), default=None, help="MPC iteration limit: SQP iterations (default solver) or SNOPT 'Major iterations limit' / IPOPT max_iter")
    d.add_argument("--steps-per-period", type=int_flag(minimum=1, maximum=100_000), default=100, help="CG4 steps per period (default 100)")
    d.add_argument("--feasibility-tolerance", type=float_flag(minimum=0.0, min_exclusive=True), default=None,
                   help="largest accepted shooting defect [units of PV] (default 1e-3)")
    d.add_argument("--slope-effort-weight", type=float_flag(minimum=0.0), default=None, help=SLOPE_EFFORT_WEIGHT_HELP)
    d.add_argument("--plant-disturbance", type=_disturbance_file, default=None, metavar="FILE.json",
                   help="fly the nominal MPC on a disturbed plant: a JSON file of a disturbance "
                        "(fwuav_drake.disturbances, e.g. {\"wind\": [0.1, 0, 0]}); recorded in the manifest")
    d.add_argument("--max-initial-error", type=float_flag(minimum=0.0, min_exclusive=True), default=None,
                   help="keep only initial conditions with weighted error ||X0 - X_d||_W below this (the "
                        "evaluation set's region is < 1; default: every draw, the paper's data)")
    d.add_argument("--no-progress", action="store_true", help="no progress bar")
    d.set_defaults(func=run_dataset)

    i = esub.add_parser("info", help="print a JSON summary of a data set")
    i.add_argument("dir", help="data-set directory")
    i.set_defaults(func=run_info)

    r = esub.add_parser("run", help="closed-loop MPC from one perturbed state; prints JSON")
    r.add_argument("--orbit", default=None)
    r.add_argument("--variant", choices=("reference", "consistent"), default="consistent")
    r.add_argument("--state", type=_state_flag, default=None,
                   help="18 comma-separated numbers (default: a seeded perturbation)")
    r.add_argument("--seed", type=seed_flag(), default=0)
    r.add_argument("--periods", type=int_flag(minimum=1, maximum=1000), default=3)
    r.add_argument("--weights", choices=("default", "reference-old"), default="default",
                   help="W = 1/PV (default) or the reference's [15 x3, 1.5 x9, 5 x3, 1 x3]")
    r.add_argument("--solver", choices=("snopt", "ipopt", "sqp"), default="sqp",
                   help="sqp (default: the project's Gauss-Newton SQP), or snopt/ipopt started from the SQP point")
    r.add_argument("--mode", choices=("full", "rti"), default="full",
                   help="full (default: a converged solve every period) or rti (after the first period one "
                        "prepared Gauss-Newton step per period: the real-time iteration)")
    r.set_defaults(func=run_single)


def _disturbance_file(text: str):
    from fwuav_drake.disturbances import Disturbance
    from fwuav_drake.fileio import read_json_file

    try:
        data = read_json_file(text, "disturbance file")
        if not isinstance(data, dict):
            raise ValueError(f"disturbance file {text} does not hold a JSON object")
        return Disturbance.from_dict(data)
    except (OSError, ValueError) as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _state_flag(text: str) -> np.ndarray:
    """``--state``: 18 finite comma-separated numbers."""
    try:
        x = np.array([float(v) for v in text.split(",")])
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 18 comma-separated numbers, got {text!r}") from None
    if x.shape != (18,) or not np.all(np.isfinite(x)):
        raise argparse.ArgumentTypeError(f"expected 18 finite comma-separated numbers, got {x.size}: {text!r}")
    return x


def _orbit(args: argparse.Namespace):
    from fwuav_drake.orbit import default_orbit, load_orbit

    return load_orbit(args.orbit) if args.orbit else default_orbit(args.variant)


def _config(args: argparse.Namespace, **kw):
    from expert.mpc import MPCConfig

    # "is not None", never truthiness: a given 0 is refused by the flag's type, not replaced by the default
    if getattr(args, "major_iterations", None) is not None:
        kw["major_iterations_limit"] = args.major_iterations
    if getattr(args, "feasibility_tolerance", None) is not None:
        kw["major_feasibility_tolerance"] = args.feasibility_tolerance
        kw["max_defect"] = max(args.feasibility_tolerance, 1e-2)
    if getattr(args, "steps_per_period", None) is not None:
        kw["steps_per_period"] = args.steps_per_period
    if getattr(args, "slope_effort_weight", None) is not None:
        kw["slope_effort_weight"] = args.slope_effort_weight
    if getattr(args, "mode", None) is not None:
        kw["mode"] = args.mode
    return MPCConfig(solver=args.solver, **kw)


def run_dataset(args: argparse.Namespace) -> int:
    from expert.mpc_dataset import dataset_info, generate_dataset

    out = generate_dataset(orbit=_orbit(args), n_ics=args.n_ics, seed=args.seed, out=args.out,
                           config=_config(args), periods=args.periods, target_pairs=args.target_pairs,
                           n_zero=args.n_zero, workers=args.workers, scheduler=args.scheduler,
                           progress=not args.no_progress, plant_disturbance=args.plant_disturbance,
                           max_initial_error=args.max_initial_error)
    print(strict_json(dataset_info(out)))
    return 0


def run_info(args: argparse.Namespace) -> int:
    from expert.mpc_dataset import dataset_info

    print(strict_json(dataset_info(args.dir)))
    return 0


def run_single(args: argparse.Namespace) -> int:
    from expert.mpc import REFERENCE_OLD_WEIGHTS, run_mpc
    from fwuav_drake.tracking import perturb_states, sample_unit_blocks

    orbit = _orbit(args)
    if args.state is not None:
        from fwuav_drake.state import validate_state

        x0 = validate_state(args.state, name="--state")[0]
    else:
        dX = sample_unit_blocks(np.random.default_rng(args.seed), 1) * orbit.scales
        x0 = perturb_states(orbit.X0, dX)[0]
    kw = {"weights": tuple(REFERENCE_OLD_WEIGHTS)} if args.weights == "reference-old" else {}
    run = run_mpc(x0, args.periods, orbit=orbit, config=_config(args, **kw), rng=np.random.default_rng(args.seed))
    print(strict_json({"variant": orbit.variant, "weights": args.weights,
                      "period_errors": run.period_errors.tolist(), "accepted": run.accepted.tolist(),
                      "status": run.statuses, "solve_s": run.solve_times.tolist(),
                      "cost": [s.cost for s in run.solutions]}))
    return 0
