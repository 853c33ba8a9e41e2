"""``fwuav train bc|dagger|dart|coil``: imitation learning from an expert data set (``learn``).

DAgger and DART write their progress after every iteration (``--progress-dir``, default
``OUT.progress``): an interrupted run restarted with the same arguments keeps every finished
iteration's expert labels. The last line of standard output is a JSON summary (``f0_norm``, ``train_mse``, ``n_pairs``,
``wall_s``, the wall-time split, the orbit and the output path); progress bars go to standard error.

Without ``--orbit`` the policy is trained on the orbit the data set stores (a shipped orbit, e.g.
``reference-verbatim`` for ``data/expert/reference-verbatim-orbit``), never on another orbit of its
variant; an explicit ``--orbit`` that is not the data set's is refused in one line.
"""
from __future__ import annotations

import argparse
import contextlib
import time

from expert.commands.expert import SLOPE_EFFORT_WEIGHT_HELP
from fwuav_drake.fileio import strict_json
from fwuav_drake.validation import float_flag, int_flag, seed_flag
from learn.recipes import RECIPES


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train a policy by BC, DAgger, DART or COIL",
                       description="Imitation learning of the wing-deviation policy (learn/).")
    p.add_argument("algorithm", choices=("bc", "dagger", "dart", "coil"))
    p.add_argument("--data", required=True, help="data set: an expert data-set directory or a demonstrations .npz")
    p.add_argument("--orbit", default=None,
                   help="orbit file (default: the shipped orbit the data set was made on, as stored in it; "
                        "a data set that stores none: the default orbit of its variant)")
    p.add_argument("--seed", type=seed_flag(), default=0, help="seed of every random choice (default 0)")
    p.add_argument("--out", required=True, help="policy checkpoint to write (.pt)")
    p.add_argument("--hidden", type=int_flag(minimum=1), default=None, help="hidden units (default 36; DAgger 60)")
    p.add_argument("--epochs", type=int_flag(minimum=1), default=25, help="trainer epochs per fit (default 25)")
    p.add_argument("--trainer", choices=("lm", "adam", "lbfgs"), default="lm",
                   help="lm: Bayesian-regularised Levenberg-Marquardt (trainbr, default); adam/lbfgs with weight decay")
    p.add_argument("--iterations", type=int_flag(minimum=1), default=5, help="algorithm iterations (COIL, DAgger, DART; default 5)")
    p.add_argument("--alpha", type=float_flag(minimum=0.0, maximum=1.0), default=0.75, help="COIL blending weight (default 0.75)")
    p.add_argument("--refit-init", choices=("projection", "random"), default="projection",
                   help="COIL step-8 re-fit starts from the projected network (default) or from fresh random "
                        "weights (the reference; its ||f(0)|| is then ~1e-2, see docs/learning.md)")
    p.add_argument("--ensemble", type=int_flag(minimum=2), default=None, metavar="N",
                   help="train N members (each with its own generator spawned from --seed) and fly their mean; dagger/"
                        "dart: the run as without it, then N fits on its aggregated data (not the paper's: it "
                        "flies one network; docs/learning.md 'Ensembles')")
    p.add_argument("--consequence-weight", type=float_flag(minimum=1.0, min_exclusive=True), default=None, metavar="KAPPA",
                   help="bc/coil: fit the slopes in the one-period consequence metric at the orbit, its leading "
                        "direction weighted KAPPA times (not the paper's; docs/learning.md 'Consequence-weighted fits')")
    p.add_argument("--lead-head", action="store_true",
                   help="bc/coil: complete the fit by a second one (the same settings and seed) of the slopes' component "
                        "along the orbit's leading consequence direction, flown on that direction (not the paper's; "
                        "docs/learning.md 'A dedicated network for the leading consequence direction')")
    p.add_argument("--periods", type=int_flag(minimum=1), default=5, help="DAgger/DART roll-out periods (default 5)")
    p.add_argument("--directions", type=int_flag(minimum=1), default=None, help="DAgger/DART initial directions (default 10 / 15)")
    p.add_argument("--label-radius", type=float_flag(minimum=0.0, min_exclusive=True), default=None, metavar="R",
                   help="DAgger: label the visited period-end states with normalised error <= R (default 1, the "
                        "paper's; a disturbed plant's states lie farther out, docs/learning.md 'Robustness')")
    p.add_argument("--steps-per-period", type=int_flag(minimum=1), default=None, help="roll-out integration steps per period")
    p.add_argument("--workers", type=int_flag(minimum=0, maximum=1024), default=0, help="processes for expert labels (DAgger/DART; 0: in-process)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="DAgger/DART: label on a Dask cluster (e.g. tcp://host:8786) instead of --workers")
    p.add_argument("--mpc-steps-per-period", type=int_flag(minimum=1), default=None,
                   help="DAgger/DART: the MPC expert's integration steps per period (default: its own, 100)")
    p.add_argument("--mpc-iterations", type=int_flag(minimum=1), default=None,
                   help="DAgger/DART: the MPC expert's iteration limit (SQP iterations of its default solver; default: its own)")
    objective = p.add_mutually_exclusive_group()
    objective.add_argument("--slope-effort-weight", type=float_flag(minimum=0.0), default=None,
                           help="DAgger/DART expert: " + SLOPE_EFFORT_WEIGHT_HELP)
    objective.add_argument("--recipe", default=None, metavar="NAME",
                           help=f"a named recipe ({', '.join(RECIPES)}; default paper): the DAgger/DART expert gets "
                                "its MPC settings, an expert data set given as --data must have been made with them, "
                                "and the checkpoint records its name (docs/pipeline.md, 'Recipes')")
    g = p.add_argument_group("error integral and disturbed plants (issue 19; none of it: the paper's recipe)")
    g.add_argument("--error-integral", type=_channels_flag, default=None, metavar="CH[,CH...]",
                   help="train a policy with an error-integral input over these entries of the normalised error "
                        "('position' = 0,1,2; docs/learning.md, 'Robustness'); an expert data set gets z summed "
                        "along each expert run")
    g.add_argument("--integral-leak", type=float_flag(minimum=0.0, maximum=1.0), default=0.0,
                   help="z_k = (1 - leak) z_(k-1) + e_k (default 0: the plain sum)")
    g.add_argument("--disturbed-plants", type=int_flag(minimum=0), default=0, metavar="N",
                   help="DAgger: each iteration draws N plants with a random steady wind and thorax mass and deals "
                        "the roll-outs to them (default 0: the nominal plant)")
    g.add_argument("--wind-max", type=float_flag(minimum=0.0), default=0.15,
                   help="with --disturbed-plants: largest horizontal wind speed [m/s] (default 0.15)")
    g.add_argument("--mass-range", type=float_flag(minimum=0.0, maximum=1.0), default=0.04,
                   help="with --disturbed-plants: thorax mass factor in 1 +- this (default 0.04)")
    g.add_argument("--frequency-range", type=float_flag(minimum=0.0, maximum=1.0), default=0.0,
                   help="with --disturbed-plants --teacher nominal: wing-beat frequency factor in 1 +- this "
                        "(default 0: the nominal frequency)")
    g.add_argument("--teacher", choices=("knowing", "nominal"), default="knowing",
                   help="with --disturbed-plants: the MPC expert predicts with the disturbed plant (knowing, default) "
                        "or with the nominal model")
    p.add_argument("--progress-dir", default=None,
                   help="DAgger/DART: directory for per-iteration progress; a rerun with the same arguments "
                        "resumes there (default: OUT.progress)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _channels_flag(text: str) -> tuple[int, ...]:
    if text == "position":
        return (0, 1, 2)
    try:
        channels = tuple(int(c) for c in text.split(","))
        from fwuav_drake.error_integral import ErrorIntegral

        ErrorIntegral(channels=channels)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected 'position' or entries 0..11 separated by commas: {err}") from None
    return channels


def _trainer(args):
    from learn.trainers import BayesianLMTrainer, FirstOrderTrainer

    if args.trainer == "lm":
        return BayesianLMTrainer(epochs=args.epochs)
    return FirstOrderTrainer(optimizer=args.trainer, epochs=args.epochs)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from fwuav_drake.orbit import load_orbit, shipped_orbit_name, stored_orbit
    from learn.algorithms import ALGORITHMS
    from learn.demonstrations import Demonstrations
    from learn.demonstrations import load_training_set
    from learn.checkpoints import check_same_orbit, save_policy

    import sys

    from learn.recipes import PAPER, check_dataset_recipe, get_recipe, record_recipe

    t0 = time.perf_counter()
    if args.scheduler and args.algorithm not in ("dagger", "dart"):
        raise ValueError(f"--scheduler places the expert labels of dagger/dart; {args.algorithm} has none")
    if args.slope_effort_weight is not None and args.algorithm not in ("dagger", "dart"):
        raise ValueError(f"--slope-effort-weight sets the MPC expert of dagger/dart; {args.algorithm} has none "
                         f"(its data set's expert was set when it was made)")
    if args.label_radius is not None and args.algorithm != "dagger":
        raise ValueError(f"--label-radius selects the DAgger roll-out states to label; {args.algorithm} has none")
    if args.disturbed_plants and args.algorithm != "dagger":
        raise ValueError(f"--disturbed-plants sets DAgger's roll-out plants; {args.algorithm} has no roll-outs on them")
    if args.error_integral is not None and args.algorithm == "dart":
        raise ValueError("--error-integral: DART labels the expert's own noisy runs, which carry no integral; use dagger")
    if args.consequence_weight is not None and args.algorithm not in ("bc", "coil"):
        raise ValueError(f"--consequence-weight weights the offline fits of bc/coil; {args.algorithm} is not one")
    if args.lead_head and (args.algorithm not in ("bc", "coil") or args.error_integral is not None):
        raise ValueError(f"--lead-head completes the state-feedback fits of bc/coil; {args.algorithm}"
                         f"{' with --error-integral' if args.error_integral is not None else ''} is not one")
    if args.ensemble is not None and args.error_integral is not None:
        raise ValueError("--ensemble: an ensemble policy takes the 12 errors only (no --error-integral)")
    training_box = None  # DAgger's random training plants, built (and so checked) once, before any work
    if args.error_integral is not None or args.disturbed_plants:  # bad values refused before any work
        from fwuav_drake.error_integral import ErrorIntegral
        from learn.integral_policy import SteadyDisturbanceBox

        ErrorIntegral(channels=args.error_integral or (0,), leak=args.integral_leak)
        training_box = SteadyDisturbanceBox(horizontal_wind_max=args.wind_max, thorax_mass_range=args.mass_range,
                                            frequency_range=args.frequency_range)
        if args.frequency_range and args.teacher == "knowing":
            raise ValueError("--frequency-range: the knowing teacher's MPC predicts with the nominal stroke clock; "
                             "train frequency errors with --teacher nominal")
    recipe = PAPER if args.recipe is None else get_recipe(args.recipe)
    from pathlib import Path

    if args.recipe is not None and (Path(args.data) / "manifest.json").exists():
        import json

        check_dataset_recipe(json.loads((Path(args.data) / "manifest.json").read_text()), recipe, args.data)
    demos = load_training_set(args.data)
    complete = demos.metadata.get("expert_dataset", {}).get("complete", True)
    if not complete:
        print(f"fwuav train: warning: {args.data} is an unfinished expert data set ({len(demos)} pairs, "
              "no zero pairs yet)", file=sys.stderr)
    if args.orbit is not None:
        orbit = load_orbit(args.orbit)
    else:  # the data set's own orbit, never the variant's default when that is another one
        orbit = stored_orbit(demos.metadata.get("orbit"), variant=demos.variant or "consistent",
                             what=f"the data set {args.data}")
    if demos.variant is not None and demos.variant != orbit.variant:
        raise ValueError(f"the data set {args.data} was made with the {demos.variant!r} variant, the orbit is {orbit.variant!r}")
    if demos.metadata.get("orbit") is not None:
        check_same_orbit(demos.metadata["orbit"], orbit.fingerprint(), Path(args.data), what="data set")
    if args.error_integral is not None:
        demos = _with_integral(demos, args)
    meta = dict(demos.metadata, variant=orbit.variant, orbit=orbit.fingerprint(), scales=orbit.scales.tolist())
    demos = Demonstrations(inputs=demos.inputs, targets=demos.targets, is_zero_pair=demos.is_zero_pair, metadata=meta)
    cls = ALGORITHMS[args.algorithm]
    kw = {"trainer": _trainer(args)}
    if args.hidden is not None:
        kw["hidden"] = args.hidden
    with contextlib.ExitStack() as stack:
        if args.algorithm == "coil":
            kw.update(iterations=args.iterations, alpha=args.alpha, refit_from_projection=args.refit_init == "projection")
        elif args.algorithm in ("dagger", "dart"):
            from dataclasses import replace

            from expert.expert_policy import ExpertPolicy
            from expert.mpc import MPCConfig
            from fwuav_drake.executors import open_executor

            config = recipe.mpc_config(MPCConfig())
            if args.slope_effort_weight is not None:
                config = replace(config, slope_effort_weight=args.slope_effort_weight)
            if args.mpc_steps_per_period is not None:
                config = replace(config, steps_per_period=args.mpc_steps_per_period)
            if args.mpc_iterations is not None:
                config = replace(config, major_iterations_limit=args.mpc_iterations)
            executor = stack.enter_context(open_executor(workers=max(1, args.workers), scheduler=args.scheduler,
                                                         pool_of_one=args.workers >= 1))
            kw.update(expert=ExpertPolicy(orbit=orbit, config=config, executor=executor, seed=args.seed, strict=False),
                      orbit=orbit,
                      iterations=args.iterations, periods=args.periods, steps_per_period=args.steps_per_period)
            if args.directions is not None:
                kw["n_directions"] = args.directions
            if args.label_radius is not None:
                kw["label_radius"] = args.label_radius
            if args.disturbed_plants:
                kw.update(disturbances=training_box, n_disturbances=args.disturbed_plants,
                          expert_knows_disturbance=args.teacher == "knowing")
        train_kw = {}
        if args.algorithm in ("dagger", "dart"):
            train_kw["checkpoint_dir"] = args.progress_dir or (str(args.out) + ".progress")
        learner = cls(**kw)
        if args.consequence_weight is not None:
            from learn.consequence_metric import ConsequenceWeightedLearner, consequence_metric

            learner = ConsequenceWeightedLearner(learner=learner, metric=consequence_metric(orbit, kappa=args.consequence_weight))
        if args.ensemble is not None:
            from learn.ensemble import EnsembleLearner

            learner = EnsembleLearner(learner=learner, members=args.ensemble)
        if args.lead_head:
            from learn.lead_direction import LeadDirectionHeadLearner, leading_consequence_direction

            learner = LeadDirectionHeadLearner(learner=learner, lead=leading_consequence_direction(orbit))
        policy, history = learner.train(demos, rng=np.random.default_rng(args.seed), progress=not args.no_progress,
                                        **train_kw)
    record_recipe(policy, recipe)
    path = save_policy(policy, args.out)
    final = history.final
    summary = {
        "algorithm": args.algorithm, "out": str(path), "seed": args.seed,
        "orbit": str(args.orbit or f"shipped:{shipped_orbit_name(orbit.fingerprint())}"),
        "f0_norm": final["f0_norm"], "train_mse": final["train_mse"],
        "n_pairs": int(final.get("n_pairs_after", final["n_pairs"])), "n_parameters": policy.network.n_parameters,
        **({"ensemble_members": policy.ensemble_members} if policy.ensemble_members > 1 else {}),
        "data_complete": bool(complete), "wall_s": time.perf_counter() - t0,
        **{k: v for k, v in history.totals.items() if k != "wall_s"},
    }
    print(strict_json(summary))
    return 0


def _with_integral(demos, args):
    """The training set with ``[e, z]`` inputs: an expert data set's pairs with ``z`` along each
    run; a demonstrations file that already holds the same integral as it is."""
    from pathlib import Path

    from fwuav_drake.error_integral import ErrorIntegral
    from learn.integral_policy import integral_demonstrations

    spec = ErrorIntegral(channels=args.error_integral, leak=args.integral_leak)
    if demos.error_integral is not None:
        if demos.error_integral != spec:
            raise ValueError(f"the data set {args.data} holds the error integral {demos.error_integral.to_dict()}, "
                             f"not the requested {spec.to_dict()}")
        return demos
    if not (Path(args.data) / "manifest.json").exists():
        raise ValueError(f"--error-integral needs an expert data-set directory (z is summed along its runs), "
                         f"{args.data} is a demonstrations file without one")
    return integral_demonstrations(args.data, spec)
