"""``fwuav evaluate``: the closed-loop Monte-Carlo evaluation of a hover policy.

* ``fwuav evaluate ics --orbit PATH``: the evaluation set (JSON: ``n_total``, ``n_kept``, ``per_scale``).
* ``fwuav evaluate policy --policy zero|PATH --out RESULT.npz``: run the Monte Carlo (resumable:
  finished chunks are kept in ``RESULT.npz.parts/`` until the result is written), print the metrics;
  ``--wind``, ``--gust``, ``--mass-scale``, ... disturb the plant (:mod:`.disturbance_flags`).
* ``fwuav evaluate robustness``: every condition of a disturbance set (:mod:`.evaluate_robustness`).
* ``fwuav evaluate report --eval NAME=RESULT.npz ... --out DIR``: figures and the comparison table.
* ``fwuav evaluate summary RESULT.npz``: the metrics of a saved result.
"""
from __future__ import annotations

import argparse
import hashlib
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from fwuav_drake.executors import add_scheduler_args, check_scheduler_args
from fwuav_drake.fileio import strict_json
from fwuav_drake.validation import float_flag, int_flag, npz_out_path, seed_flag, vector3_flag

from .disturbance_flags import add_disturbance_args, disturbance_from_args
from .evaluation_orbit import command_orbit, orbit_label
from .evaluate_proxy import register_proxy
from .evaluate_envelope import register_envelope
from .evaluate_robustness import register_robustness


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="closed-loop Monte-Carlo evaluation of a policy",
                       description="Closed-loop Monte-Carlo evaluation (the paper's 12291 x 200-period test).")
    esub = p.add_subparsers(dest="evaluate_command", metavar="WHAT")
    esub.required = True

    def orbit_args(q: argparse.ArgumentParser) -> None:
        q.add_argument("--orbit", default=None,
                       help="orbit file (default: the shipped orbit the policy checkpoint was trained on, "
                            "else the default orbit of --variant)")
        q.add_argument("--variant", choices=("reference", "consistent"), default=None,
                       help="model variant: checks a checkpoint's; picks the default orbit when neither --orbit "
                            "nor a checkpoint is given (default consistent)")
        q.add_argument("--velocity", type=vector3_flag(), default=None, metavar="VX,VY,VZ",
                       help="fly the member of --variant's shipped orbit families at this mean velocity [m/s] "
                            "(e.g. 0.5,0,0; 0,0,0 is the hover orbit) instead of --orbit")
        q.add_argument("--n-base", type=int_flag(minimum=1), default=1500,
                       help="base perturbation draws (default 1500, at most 100000)")
        q.add_argument("--ic-seed", type=seed_flag(), default=1, help="seed of the MATLAB-compatible stream (default 1)")

    q = esub.add_parser("ics", help="count the evaluation initial conditions")
    orbit_args(q)
    q.set_defaults(func=run_ics)

    q = esub.add_parser("policy", help="evaluate a policy from the evaluation set")
    orbit_args(q)
    q.add_argument("--policy", required=True,
                   help="'zero', 'lqr' (the discrete LQR of the orbit's period map, designed on the orbit flown), "
                        "a learned-policy checkpoint (.pt) or a constant schedule (.npy/.json, 60 slopes)")
    q.add_argument("--out", required=True, help="result file (.npz); partial chunks go to OUT.parts/")
    q.add_argument("--n-ics", type=int_flag(minimum=1), default=None,
                   help="evaluate only this many kept initial conditions, spread evenly over the set (reduced run; "
                        "more than the set holds is refused)")
    q.add_argument("--periods", type=int_flag(minimum=1, maximum=100_000), default=200, help="flapping periods per run (default 200)")
    q.add_argument("--steps-per-period", type=int_flag(minimum=10, maximum=100_000), default=100,
                   help="integration steps per period, a multiple of 10 (default 100)")
    q.add_argument("--no-projection", action="store_true", help="do not project slopes onto zero sum (reference behaviour)")
    q.add_argument("--no-clip", action="store_true", help="do not clip slopes to 0.5 f")
    q.add_argument("--divergence-threshold", type=float_flag(minimum=0.0), default=1e3,
                   help="weighted error above which a run counts as diverged and stops (default 1e3; 0 = none)")
    q.add_argument("--noise", choices=("radial", "gaussian"), default=None, help="measurement noise on the policy input")
    q.add_argument("--noise-scale", type=float_flag(minimum=0.0, min_exclusive=True), default=1e-3, help="noise size in normalised units (default 1e-3)")
    q.add_argument("--seed", type=seed_flag(), default=0, help="seed of the measurement noise (default 0)")
    q.add_argument("--chunk-size", type=int_flag(minimum=1), default=None,
                   help="runs per batch (default: at most 2048, about three chunks per worker)")
    q.add_argument("--workers", type=int_flag(minimum=1, maximum=1024), default=1, help="worker processes (default 1; 2 uses both cores)")
    add_scheduler_args(q, "run the chunks on a Dask cluster (e.g. tcp://host:8786) instead of --workers")
    q.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_disturbance_args(q)
    q.set_defaults(func=run_policy)

    register_proxy(esub, orbit_args)
    register_robustness(esub, orbit_args)
    register_envelope(esub)

    q = esub.add_parser("report", help="figures and the comparison table from saved results")
    q.add_argument("--eval", dest="evals", action="append", default=[], metavar="NAME=RESULT.npz", required=True,
                   help="an evaluation result per method (repeat), e.g. COIL=runs/coil_eval.npz")
    q.add_argument("--policy-file", dest="policy_files", action="append", default=[], metavar="NAME=POLICY.pt",
                   help="the method's checkpoint: times, ||f(0)||, MSE, N for the table (repeat)")
    q.add_argument("--noise-result", dest="noise_results", action="append", default=[], metavar="NAME=RESULT.npz",
                   help="the method's noise-test result for the box plot (repeat)")
    q.add_argument("--trajectory", default=None, metavar="NAME[:RUN]",
                   help="plot one closed-loop run of NAME's policy from evaluation run RUN "
                        "(default: the run of base draw 0 at scale 0.1)")
    q.add_argument("--orbit", default=None,
                   help="orbit file for --trajectory (default: the shipped orbit the --policy-file checkpoints were trained on)")
    q.add_argument("--variant", choices=("reference", "consistent"), default=None)
    q.add_argument("--robustness", default=None, metavar="RESULT.json",
                   help="add the robustness table of 'fwuav evaluate robustness --out RESULT.json'")
    q.add_argument("--out", required=True, help="report folder")
    q.set_defaults(func=run_report)

    q = esub.add_parser("summary", help="metrics of a saved evaluation result")
    q.add_argument("result", help="result file written by 'fwuav evaluate policy'")
    q.set_defaults(func=run_summary)



def _pairs(items: list[str], flag: str) -> dict[str, str]:
    out = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"{flag} expects NAME=PATH, got {item!r}")
        out[name] = path
    return out


def run_report(args: argparse.Namespace) -> int:
    from learn.evaluation.initial_conditions import DEFAULT_TRAJECTORY_RUN
    from learn.report import build_report

    trajectory, orbit = None, None
    if args.trajectory:
        name, _, run = args.trajectory.partition(":")
        if not name or (run and not run.isdigit()):
            raise ValueError(f"--trajectory expects NAME or NAME:RUN with RUN a run index >= 0, got {args.trajectory!r}")
        trajectory = (name, int(run) if run else DEFAULT_TRAJECTORY_RUN)
        orbit = command_orbit(args, _pairs(args.policy_files, "--policy-file").values())
    paths = build_report(args.out, evaluations=_pairs(args.evals, "--eval"),
                         policies=_pairs(args.policy_files, "--policy-file"),
                         noise=_pairs(args.noise_results, "--noise-result"), trajectory=trajectory, orbit=orbit,
                         robustness=args.robustness)
    print(strict_json({k: str(v) for k, v in paths.items()}))
    return 0


def run_ics(args: argparse.Namespace) -> int:
    from learn.evaluation import evaluation_initial_conditions

    orbit = command_orbit(args)
    ics = evaluation_initial_conditions(orbit, n_base=args.n_base, seed=args.ic_seed)
    print(strict_json({
        "n_total": len(ics),
        "n_kept": int(ics.kept.sum()),
        "per_scale": ics.per_scale_counts(),
        "scales": ics.info["scales"],
        "keep_below": ics.info["keep_below"],
        "orbit": orbit_label(args, orbit),
        "variant": orbit.variant,
    }))  # fmt: skip
    return 0


def resolve_policy(spec: str, orbit: Any) -> tuple[Any, dict[str, Any]]:
    """The policy callable and its identity (spec, file hash) for ``spec``."""
    from learn.checkpoints import load_any_policy

    if spec == "lqr":  # the period map's discrete LQR, designed on this orbit
        from expert.period_map_lqr import period_map_lqr

        policy = period_map_lqr(orbit)
        return policy, {"spec": "period-map-lqr", **{k: policy.design[k] for k in ("state_weight", "slope_effort",
                                                                                    "zero_sum")}}
    p = Path(spec)
    ident: dict[str, Any] = {"spec": spec}
    if spec != "zero" and p.exists():
        ident["sha256"] = hashlib.sha256(p.read_bytes()).hexdigest()
    if p.suffix == ".pt" and p.exists():
        policy = load_any_policy(p, orbit=orbit)  # refuses another orbit or variant by name
        ident["algorithm"] = getattr(policy, "algorithm", None)
        return policy, ident
    return load_any_policy(spec), ident


def run_policy(args: argparse.Namespace) -> int:
    from learn.evaluation import (
        ClosedLoopConfig, MeasurementNoise, error_distribution, evaluation_initial_conditions,
        run_evaluation, summarise_errors,
    )  # fmt: skip

    out = npz_out_path(args.out)  # as simulate's: EvaluationResult.save writes a .npz
    config = ClosedLoopConfig(  # first: refuses e.g. steps per period that are not a multiple of 10
        periods=args.periods, steps_per_period=args.steps_per_period, zero_sum_projection=not args.no_projection,
        clip=not args.no_clip, divergence_threshold=args.divergence_threshold if args.divergence_threshold > 0 else None,
        noise=None if args.noise is None else MeasurementNoise(kind=args.noise, scale=args.noise_scale),
    )  # fmt: skip
    disturbance = disturbance_from_args(args)
    orbit = command_orbit(args, [args.policy])
    policy, ident = resolve_policy(args.policy, orbit)
    ics = evaluation_initial_conditions(orbit, n_base=args.n_base, seed=args.ic_seed).kept_only()
    if args.n_ics is not None:
        if args.n_ics > len(ics):
            raise ValueError(f"--n-ics {args.n_ics} is more than the {len(ics)} kept initial conditions of the "
                             f"evaluation set (--n-base {args.n_base}); give at most {len(ics)}")
        ics = ics.subsample(args.n_ics)
    parts = out.with_name(out.name + ".parts")
    check_scheduler_args(args)
    _terminate_as_interrupt()
    result = run_evaluation(policy, orbit, ics, config, policy_id=ident, chunk_size=args.chunk_size,
                            workers=args.workers, scheduler=args.scheduler, parts_dir=parts, disturbance=disturbance,
                            rng=np.random.default_rng(args.seed), progress=not args.no_progress)  # fmt: skip
    result.metadata["seed"] = args.seed
    result.metadata["orbit_path"] = orbit_label(args, orbit)
    result.save(out)
    shutil.rmtree(parts, ignore_errors=True)  # the result file now holds every chunk
    summary = summarise_errors(result.errors, frequency=orbit.frequency,
                               divergence_threshold=config.divergence_threshold)  # fmt: skip
    meta = result.metadata
    n_period = int(result.errors.shape[0]) * config.periods
    print(strict_json({
        "out": str(out), "policy": ident, "variant": meta["variant"], "n_runs": meta["n_runs"],
        "periods": config.periods, "wall_s": round(meta["wall_s"], 3), "workers": meta["workers"],
        "chunks_reused": meta["chunks_reused"],
        "trajectory_periods_per_s_upper": round(n_period / meta["wall_s"], 2) if meta["wall_s"] > 0 else None,
        "status_counts": _status_counts(result.status),
        "noise": config.to_dict()["noise"],
        "disturbance": meta.get("disturbance"), "disturbance_label": disturbance.describe(),
        "metrics": summary,
        # the noise test's box plot: every e_i(k), k >= 10 (or the last period of a shorter run)
        "error_distribution_after_10": error_distribution(result.errors, start_period=min(10, config.periods),
                                                          divergence_threshold=config.divergence_threshold),
    }))  # fmt: skip
    return 0


def run_summary(args: argparse.Namespace) -> int:
    from learn.evaluation import EvaluationResult, summarise_errors

    res = EvaluationResult.load(args.result)
    meta = res.metadata
    freq = meta.get("orbit", {}).get("frequency")
    thr = meta.get("config", {}).get("divergence_threshold")
    print(strict_json({
        "result": args.result, "policy": meta.get("policy"), "variant": meta.get("variant"),
        "n_runs": meta.get("n_runs"), "wall_s": meta.get("wall_s"),
        "status_counts": _status_counts(res.status),
        "metrics": summarise_errors(res.errors, frequency=freq, divergence_threshold=thr),
    }))  # fmt: skip
    return 0


def _status_counts(status: np.ndarray) -> dict[str, int]:
    from learn.evaluation import STATUS_NAMES

    return {STATUS_NAMES.get(int(k), str(k)): int(v) for k, v in zip(*np.unique(status, return_counts=True))}


def _terminate_as_interrupt() -> None:
    """Treat SIGTERM like Ctrl-C, so a killed run stops its worker processes and keeps its finished chunks."""
    import signal

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    try:
        signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not in the main thread (e.g. called from a library thread): leave it
        pass
