"""``fwuav lab train``: ``fwuav train`` (:mod:`learn.commands.train`, the one training path) with
the options that were measured and not adopted, given to it as :class:`~learn.commands.train.TrainHooks`.
Each is refused in one line where it means nothing (before any work)."""
from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path
from typing import Any

from fwuav_drake.validation import float_flag, int_flag

__all__ = ["register_train", "lab_hooks"]


def register_train(lsub: argparse._SubParsersAction) -> None:
    from expert.commands.expert import SLOPE_EFFORT_WEIGHT_HELP
    from learn.commands.train import add_arguments

    p = lsub.add_parser("train", help="fwuav train with the lab's options",
                        description="fwuav train (learn/) with the options that were measured and not adopted.")
    add_arguments(p)
    g = p.add_argument_group("lab options (none of them: the shipped recipes)")
    g.add_argument("--trainer", choices=("lm", "adam", "lbfgs"), default="lm",
                   help="lm: Bayesian-regularised Levenberg-Marquardt (trainbr, default); adam/lbfgs with weight decay")
    g.add_argument("--alpha", type=float_flag(minimum=0.0, maximum=1.0), default=None,
                   help="COIL blending weight (default 0.75)")
    g.add_argument("--refit-init", choices=("projection", "random"), default=None,
                   help="COIL step-8 re-fit starts from the projected network (default) or from fresh random weights")
    g.add_argument("--ensemble", type=int_flag(minimum=2), default=None, metavar="N",
                   help="train N members (generators spawned from --seed) and fly their mean")
    g.add_argument("--lead-head", action="store_true",
                   help="bc/coil: complete the fit by a head for the orbit's leading consequence direction")
    g.add_argument("--consequence-weight", type=float_flag(minimum=1.0, min_exclusive=True), default=None,
                   metavar="KAPPA", help="bc/coil: fit the slopes in the one-period consequence metric, its leading "
                                         "direction weighted KAPPA times")
    g.add_argument("--error-integral", type=_channels_flag, default=None, metavar="CH[,CH...]",
                   help="a policy with an error-integral input over these entries of the normalised error "
                        "('position' = 0,1,2); an expert data set gets z summed along each expert run")
    g.add_argument("--integral-leak", type=float_flag(minimum=0.0, maximum=1.0), default=None,
                   help="with --error-integral: z_k = (1 - leak) z_(k-1) + e_k (default 0: the plain sum)")
    g.add_argument("--frequency-range", type=float_flag(minimum=0.0, maximum=1.0), default=None,
                   help="with --disturbed-plants (teacher nominal): wing-beat frequency factor in 1 +- this")
    g.add_argument("--steps-per-period", type=int_flag(minimum=1), default=None,
                   help="DAgger/DART roll-out integration steps per period")
    g.add_argument("--slope-effort-weight", type=float_flag(minimum=0.0), default=None,
                   help="DAgger/DART expert (not with --recipe): " + SLOPE_EFFORT_WEIGHT_HELP)
    g.add_argument("--progress-dir", default=None,
                   help="DAgger/DART: directory for per-iteration progress (default: OUT.progress)")
    p.set_defaults(func=run_lab_train)


def _channels_flag(text: str) -> tuple[int, ...]:
    if text == "position":
        return (0, 1, 2)
    try:
        channels = tuple(int(c) for c in text.split(","))
        from lab.error_integral import ErrorIntegral

        ErrorIntegral(channels=channels)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected 'position' or entries 0..11 separated by commas: {err}") from None
    return channels


def _check(args: argparse.Namespace) -> None:
    """One line for each lab flag that means nothing with the others."""
    offline, interactive = args.algorithm in ("bc", "coil"), args.algorithm in ("dagger", "dart")
    if args.alpha is not None and args.algorithm != "coil":
        raise ValueError(f"--alpha is COIL's blending weight; {args.algorithm} has none")
    if args.refit_init is not None and args.algorithm != "coil":
        raise ValueError(f"--refit-init sets COIL's step-8 re-fit; {args.algorithm} has none")
    if args.integral_leak is not None and args.error_integral is None:
        raise ValueError("--integral-leak sets the error integral: it needs --error-integral")
    if args.frequency_range is not None and args.disturbed_plants is None:
        raise ValueError("--frequency-range sets the disturbed plants: it needs --disturbed-plants")
    for flag, value in (("--steps-per-period", args.steps_per_period), ("--slope-effort-weight", args.slope_effort_weight),
                        ("--progress-dir", args.progress_dir)):
        if value is not None and not interactive:
            raise ValueError(f"{flag} sets the roll-outs or expert of dagger/dart; {args.algorithm} has none")
    if args.slope_effort_weight is not None and args.recipe is not None:
        raise ValueError("--slope-effort-weight: the recipe sets the expert's MPC; give one of them")
    if args.error_integral is not None and args.algorithm == "dart":
        raise ValueError("--error-integral: DART labels the expert's own noisy runs, which carry no integral; use dagger")
    if args.consequence_weight is not None and not offline:
        raise ValueError(f"--consequence-weight weights the offline fits of bc/coil; {args.algorithm} is not one")
    if args.lead_head and (not offline or args.error_integral is not None):
        raise ValueError(f"--lead-head completes the state-feedback fits of bc/coil; {args.algorithm}"
                         f"{' with --error-integral' if args.error_integral is not None else ''} is not one")
    if args.ensemble is not None and args.error_integral is not None:
        raise ValueError("--ensemble: an ensemble policy takes the 12 errors only (no --error-integral)")
    if args.error_integral is not None:
        from lab.error_integral import ErrorIntegral

        ErrorIntegral(channels=args.error_integral, leak=args.integral_leak or 0.0)


def _recipe(recipe: Any, args: argparse.Namespace) -> Any:
    """The recipe with the ad-hoc ensemble and head; its name says what was added."""
    extra = {}
    if args.ensemble is not None:
        extra["ensemble"] = args.ensemble
    if args.lead_head:
        extra["lead_head"] = True
    if not extra:
        return recipe
    added = "+".join(([f"ensemble-{args.ensemble}"] if args.ensemble else []) + (["lead-head"] if args.lead_head else []))
    return replace(recipe, name=f"{recipe.name}+{added}", summary=f"{recipe.summary}; lab: {added}", **extra)


def _settings(args: argparse.Namespace) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if args.trainer != "lm":
        from lab.trainers import FirstOrderTrainer

        out["trainer"] = FirstOrderTrainer(optimizer=args.trainer, epochs=args.epochs)
    if args.alpha is not None:
        out["alpha"] = args.alpha
    if args.refit_init is not None:
        out["refit_from_projection"] = args.refit_init == "projection"
    if args.steps_per_period is not None:
        out["steps_per_period"] = args.steps_per_period
    return out


def _adapt(args: argparse.Namespace, orbit: Any) -> Any:
    if args.consequence_weight is None:
        return None
    from lab.consequence_metric import ConsequenceWeightedLearner, consequence_metric

    metric = consequence_metric(orbit, kappa=args.consequence_weight)
    return lambda learner: ConsequenceWeightedLearner(learner=learner, metric=metric)


def _mpc(config: Any, args: argparse.Namespace) -> Any:
    return config if args.slope_effort_weight is None else replace(config, slope_effort_weight=args.slope_effort_weight)


def _demonstrations(demos: Any, args: argparse.Namespace) -> Any:
    """With ``--error-integral``: ``[e, z]`` inputs, ``z`` along each run of an expert data set; a
    demonstrations file that already holds the same integral as it is."""
    if args.error_integral is None:
        return demos
    from lab.error_integral import ErrorIntegral
    from lab.integral_policy import integral_demonstrations

    spec = ErrorIntegral(channels=args.error_integral, leak=args.integral_leak or 0.0)
    if demos.controller_state is not None:
        if demos.controller_state != spec:
            raise ValueError(f"the data set {args.data} holds the controller state {demos.controller_state!r}, "
                             f"not the requested error integral {spec.to_dict()}")
        return demos
    if not (Path(args.data) / "manifest.json").exists():
        raise ValueError(f"--error-integral needs an expert data-set directory (z is summed along its runs), "
                         f"{args.data} is a demonstrations file without one")
    return integral_demonstrations(args.data, spec)


def lab_hooks() -> Any:
    """The :class:`learn.commands.train.TrainHooks` of the lab's options."""
    from learn.commands.train import TrainHooks

    return TrainHooks(check=_check, recipe=_recipe, demonstrations=_demonstrations, settings=_settings, adapt=_adapt,
                      mpc=_mpc)


def run_lab_train(args: argparse.Namespace) -> int:
    from learn.commands.train import run

    return run(args, lab_hooks())
