"""``fwuav train bc|dagger|dart|coil``: imitation learning from an expert data set (``learn``).

A named recipe (``--recipe``, default ``paper``) is applied whole, by the same builder as the
pipeline's (:meth:`learn.recipes.Recipe.learner`, :meth:`~learn.recipes.Recipe.training_set`): its
MPC settings for the DAgger/DART expert, its hidden size, ensemble and lead-direction head; a recipe
whose COIL trains on pipeline stages (DAgger's aggregate, the edge draws) is refused for COIL here
in one line (``fwuav pipeline --recipe`` makes it). Unadopted options (other trainers, the error
integral, consequence weights, ad-hoc ensembles and heads) are ``fwuav lab train``.

DAgger and DART write their progress after every iteration (``OUT.progress``): an interrupted run
restarted with the same arguments keeps every finished iteration's expert labels. The last line of
standard output is a JSON summary (``f0_norm``, ``train_mse``, ``n_pairs``, ``wall_s``, the
wall-time split, the orbit and the output path); progress bars go to standard error.

Without ``--orbit`` the policy is trained on the orbit the data set stores (a shipped orbit, e.g.
``reference-verbatim`` for ``data/expert/reference-verbatim-orbit``), never on another orbit of its
variant; an explicit ``--orbit`` that is not the data set's is refused in one line.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

from fwuav_drake.fileio import strict_json
from fwuav_drake.validation import float_flag, int_flag, seed_flag

__all__ = ["register", "add_arguments", "run", "TrainHooks", "DEFAULTS"]

#: The defaults of the flags that only matter with a parent flag: given without it, refused.
DEFAULTS = {"wind_max": 0.15, "mass_range": 0.04, "teacher": "nominal"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train a policy by BC, DAgger, DART or COIL",
                       description="Imitation learning of the wing-deviation policy (learn/).")
    add_arguments(p)
    p.set_defaults(func=run)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of ``fwuav train`` (``fwuav lab train`` adds its own to these)."""
    from learn.recipes import RECIPES

    p.add_argument("algorithm", choices=("bc", "dagger", "dart", "coil"))
    p.add_argument("--data", required=True, help="data set: an expert data-set directory or a demonstrations .npz")
    p.add_argument("--orbit", default=None,
                   help="orbit file (default: the shipped orbit the data set was made on, as stored in it; "
                        "a data set that stores none: the default orbit of its variant)")
    p.add_argument("--seed", type=seed_flag(), default=0, help="seed of every random choice (default 0)")
    p.add_argument("--out", required=True, help="policy checkpoint to write (.pt); DAgger/DART progress in OUT.progress")
    p.add_argument("--recipe", default=None, metavar="NAME",
                   help=f"a named recipe ({', '.join(RECIPES)}; default paper), applied whole: MPC settings of the "
                        "DAgger/DART expert (a --data set must have been made with them), hidden size, ensemble, "
                        "lead-direction head; the checkpoint records its name (docs/pipeline.md, 'Recipes')")
    p.add_argument("--hidden", type=int_flag(minimum=1), default=None,
                   help="hidden units (default 36; DAgger 60; a recipe's own size)")
    p.add_argument("--epochs", type=int_flag(minimum=1), default=25, help="trainer epochs per fit (default 25)")
    p.add_argument("--iterations", type=int_flag(minimum=1), default=None, help="algorithm iterations (COIL, DAgger, DART; default 5)")
    p.add_argument("--periods", type=int_flag(minimum=1), default=None, help="DAgger/DART roll-out periods (default 5)")
    p.add_argument("--directions", type=int_flag(minimum=1), default=None, help="DAgger/DART initial directions (default 10 / 15)")
    p.add_argument("--workers", type=int_flag(minimum=0, maximum=1024), default=0, help="processes for expert labels (DAgger/DART; 0: in-process)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="DAgger/DART: label on a Dask cluster (e.g. tcp://host:8786) instead of --workers")
    p.add_argument("--mpc-steps-per-period", type=int_flag(minimum=1), default=None,
                   help="DAgger/DART: the MPC expert's integration steps per period (default: its own, 100)")
    p.add_argument("--mpc-iterations", type=int_flag(minimum=1), default=None,
                   help="DAgger/DART: the MPC expert's iteration limit (SQP iterations of its default solver; default: its own)")
    g = p.add_argument_group("disturbed plants (DAgger; the robust policy, lab/NOTES.md 'Robustness')")
    g.add_argument("--disturbed-plants", type=int_flag(minimum=1), default=None, metavar="N",
                   help="each iteration draws N plants with a random steady wind and thorax mass and deals the "
                        "roll-outs to them (default: the nominal plant)")
    g.add_argument("--wind-max", type=float_flag(minimum=0.0), default=None,
                   help=f"with --disturbed-plants: largest horizontal wind speed [m/s] (default {DEFAULTS['wind_max']})")
    g.add_argument("--mass-range", type=float_flag(minimum=0.0, maximum=1.0), default=None,
                   help=f"with --disturbed-plants: thorax mass factor in 1 +- this (default {DEFAULTS['mass_range']})")
    g.add_argument("--teacher", choices=("knowing", "nominal"), default=None,
                   help="with --disturbed-plants: the MPC expert predicts with the nominal model (nominal, default, "
                        "as the shipped robust policy and the library) or with the disturbed plant (knowing)")
    g.add_argument("--label-radius", type=float_flag(minimum=0.0, min_exclusive=True), default=None, metavar="R",
                   help="label the visited period-end states with normalised error <= R (default 1, the paper's; a "
                        "disturbed plant's states lie farther out)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


@dataclass(frozen=True)
class TrainHooks:
    """What ``fwuav lab train`` changes in the one training path (each None: the shipped behaviour).

    Attributes:
        check: refuses bad lab flags before any work (``check(args)``).
        recipe: the recipe actually trained (``recipe(recipe, args) -> Recipe``).
        demonstrations: the training set actually used (``demonstrations(demos, args) -> demos``).
        settings: extra learner settings (``settings(args) -> dict``: trainer, COIL's alpha, ...).
        adapt: wraps the plain learner (``adapt(args, orbit) -> (learner -> learner)`` or None).
        mpc: the DAgger/DART expert's MPC settings (``mpc(config, args) -> config``).
    """

    check: Callable[[Any], None] | None = None
    recipe: Callable[[Any, Any], Any] | None = None
    demonstrations: Callable[[Any, Any], Any] | None = None
    settings: Callable[[Any], dict] | None = None
    adapt: Callable[[Any, Any], Any] | None = None
    mpc: Callable[[Any, Any], Any] | None = None


def _refuse_senseless(args: argparse.Namespace) -> None:
    """One line for each flag that means nothing with the others (before any work)."""
    interactive = args.algorithm in ("dagger", "dart")
    for flag, value in (("--scheduler", args.scheduler), ("--mpc-steps-per-period", args.mpc_steps_per_period),
                        ("--mpc-iterations", args.mpc_iterations), ("--directions", args.directions)):
        if value is not None and not interactive:
            raise ValueError(f"{flag} sets the expert or roll-outs of dagger/dart; {args.algorithm} has none")
    if args.periods is not None and not interactive:
        raise ValueError(f"--periods sets the roll-outs of dagger/dart; {args.algorithm} has none")
    if args.iterations is not None and args.algorithm == "bc":
        raise ValueError("--iterations sets COIL's, DAgger's or DART's iterations; bc has none")
    if args.workers and not interactive:
        raise ValueError(f"--workers runs expert labels of dagger/dart; {args.algorithm} has none")
    if args.label_radius is not None and args.algorithm != "dagger":
        raise ValueError(f"--label-radius selects the DAgger roll-out states to label; {args.algorithm} has none")
    if args.disturbed_plants is not None and args.algorithm != "dagger":
        raise ValueError(f"--disturbed-plants sets DAgger's roll-out plants; {args.algorithm} has no roll-outs on them")
    for name in DEFAULTS:
        if getattr(args, name) is not None and args.disturbed_plants is None:
            raise ValueError(f"--{name.replace('_', '-')} sets the disturbed plants: it needs --disturbed-plants")


def _training_box(args: argparse.Namespace) -> Any:
    """DAgger's random training plants, built (and so checked) once, before any work (None: nominal)."""
    if args.disturbed_plants is None:
        return None
    from learn.training_disturbances import SteadyDisturbanceBox

    pick = {k: DEFAULTS[k] if getattr(args, k) is None else getattr(args, k) for k in DEFAULTS}
    freq = getattr(args, "frequency_range", None)  # ``fwuav lab train`` only
    if freq and pick["teacher"] == "knowing":
        raise ValueError("--frequency-range: the knowing teacher's MPC predicts with the nominal stroke clock; "
                         "train frequency errors with --teacher nominal")
    return SteadyDisturbanceBox(horizontal_wind_max=pick["wind_max"], thorax_mass_range=pick["mass_range"],
                                frequency_range=freq or 0.0), pick["teacher"]


def _load(args: argparse.Namespace, recipe: Any) -> tuple[Any, Any, bool]:
    """``(demonstrations, orbit, complete)`` of ``--data`` (checked against the recipe and the orbit)."""
    from fwuav_drake.orbit import load_orbit, stored_orbit
    from learn.checkpoints import check_same_orbit
    from learn.demonstrations import load_training_set
    from learn.recipes import check_dataset_recipe

    if args.recipe is not None and (Path(args.data) / "manifest.json").exists():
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
    return demos, orbit, complete


def run(args: argparse.Namespace, hooks: TrainHooks = TrainHooks()) -> int:
    import numpy as np

    from fwuav_drake.orbit import shipped_orbit_name
    from learn.checkpoints import save_policy
    from learn.demonstrations import Demonstrations
    from learn.recipes import PAPER, get_recipe, record_recipe
    from learn.trainers import BayesianLMTrainer

    t0 = time.perf_counter()
    _refuse_senseless(args)
    if hooks.check is not None:
        hooks.check(args)
    box = _training_box(args)
    recipe = PAPER if args.recipe is None else get_recipe(args.recipe)
    if hooks.recipe is not None:
        recipe = hooks.recipe(recipe, args)
    if recipe.builds_on is not None and args.algorithm != "coil":
        raise ValueError(f"recipe {recipe.name!r} trains COIL only")
    demos, orbit, complete = _load(args, recipe)
    if hooks.demonstrations is not None:
        demos = hooks.demonstrations(demos, args)
    meta = dict(demos.metadata, variant=orbit.variant, orbit=orbit.fingerprint(), scales=orbit.scales.tolist())
    demos = Demonstrations(inputs=demos.inputs, targets=demos.targets, is_zero_pair=demos.is_zero_pair, metadata=meta)
    demos = recipe.training_set(args.algorithm, demos, sources={})
    kw: dict[str, Any] = {"trainer": BayesianLMTrainer(epochs=args.epochs)}
    if args.hidden is not None:
        kw["hidden"] = args.hidden
    if hooks.settings is not None:
        kw.update(hooks.settings(args))
    train_kw: dict[str, Any] = {}
    with contextlib.ExitStack() as stack:
        if args.iterations is not None:
            kw["iterations"] = args.iterations
        if args.algorithm in ("dagger", "dart"):
            kw["expert"] = _expert(args, recipe, orbit, stack, hooks, box)
            if args.periods is not None:
                kw["periods"] = args.periods
            if args.directions is not None:
                kw["n_directions"] = args.directions
            if args.label_radius is not None:
                kw["label_radius"] = args.label_radius
            if box is not None:
                kw.update(disturbances=box[0], n_disturbances=args.disturbed_plants,
                          expert_knows_disturbance=box[1] == "knowing")
            train_kw["checkpoint_dir"] = getattr(args, "progress_dir", None) or (str(args.out) + ".progress")
        adapt = None if hooks.adapt is None else hooks.adapt(args, orbit)
        learner = recipe.learner(args.algorithm, orbit=orbit, adapt=adapt, **kw)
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


def _expert(args: argparse.Namespace, recipe: Any, orbit: Any, stack: contextlib.ExitStack, hooks: TrainHooks,
            box: Any) -> Any:
    """The DAgger/DART MPC expert: the recipe's settings, the flags' reductions, its labelling processes."""
    from expert.expert_policy import ExpertPolicy
    from fwuav_drake.executors import open_executor

    config = recipe.mpc_config()
    if hooks.mpc is not None:
        config = hooks.mpc(config, args)
    if args.mpc_steps_per_period is not None:
        config = replace(config, steps_per_period=args.mpc_steps_per_period)
    if args.mpc_iterations is not None:
        config = replace(config, major_iterations_limit=args.mpc_iterations)
    executor = stack.enter_context(open_executor(workers=max(1, args.workers), scheduler=args.scheduler,
                                                 pool_of_one=args.workers >= 1))
    return ExpertPolicy(orbit=orbit, config=config, executor=executor, seed=args.seed, strict=False)
