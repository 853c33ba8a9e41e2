"""``fwuav pipeline`` (orbit -> expert data -> BC, DAgger, DART, COIL -> evaluation -> report, resumable)
and ``fwuav report --workdir DIR`` (rebuild the reports from the finished stages).

Progress goes to standard error, one line per stage plus the library's progress bars; the last
line of standard output is a JSON summary (stages run/skipped with wall times, report paths,
warnings). See ``docs/pipeline.md``.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Any

from fwuav_drake.executors import add_scheduler_args, check_scheduler_args
from fwuav_drake.fileio import strict_json
from fwuav_drake.machine import available_cpus
from fwuav_drake.validation import int_flag, seed_flag


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("pipeline", help="run (or resume) the whole pipeline: data, training, evaluation, report",
                       description="orbit -> expert data -> BC, DAgger, DART, COIL -> evaluation -> report. "
                                   "Finished stages are skipped; re-run the same command to resume.")
    p.add_argument("--variant", choices=("consistent", "reference", "both"), default="consistent",
                   help="model variant (default consistent)")
    p.add_argument("--workdir", default="runs/pipeline", help="work directory (default runs/pipeline)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true",
                      help="reduced budgets (reduced MPC, 300 ICs x 40 periods): about 1.5 minutes on 2 idle cores "
                           "of a Xeon with AVX-512 (plus a one-off kernel compile of about 30 s), longer on a busy "
                           "or slower machine; it prints its wall and CPU time at the end")
    mode.add_argument("--tiny", action="store_true",
                      help="smoke test: stand-in LQR expert, a few pairs, runs and periods (about a minute)")
    p.add_argument("--seed", type=seed_flag(), default=0, help="seed of every random choice (default 0)")
    p.add_argument("--workers", type=int_flag(minimum=1, maximum=1024), default=None,
                   help="processes for the evaluation and the MPC labels (default: the CPUs this process may "
                        f"use, os.sched_getaffinity or os.cpu_count: {available_cpus()} here; 1 with --tiny)")
    add_scheduler_args(p, "run the evaluations and the MPC labels on a Dask cluster (e.g. tcp://host:8786)")
    p.add_argument("--solve-orbit", action="store_true", help="re-solve the orbit instead of using the shipped one")
    p.add_argument("--orbit", default=None, metavar="NAME",
                   help="fly the shipped orbit NAME instead of the variant's default (e.g. reference-verbatim, with "
                        "--variant reference and its data set: --data-dir data/expert/reference-verbatim-orbit)")
    p.add_argument("--data-dir", default=None, help="expert data-set directory (default data/expert/<variant>)")
    p.add_argument("--data-source", choices=("auto", "lqr"), default=None,
                   help="auto: the committed MPC data set; lqr: a set labelled by the stand-in LQR expert")
    p.add_argument("--expert", choices=("mpc", "lqr", "auto"), default=None,
                   help="DAgger/DART expert: mpc, lqr (stand-in) or auto (the one that labelled the data; quick default)")
    p.add_argument("--methods", default=None, help="comma-separated subset of bc,dagger,dart,coil")
    p.add_argument("--recipe", action="append", default=None, metavar="NAME",
                   help="recipe(s) to run and report, repeatable or comma-separated, in the report's order: "
                        f"{', '.join(_recipe_names())} (default paper; docs/pipeline.md, 'Recipes')")
    budgets = p.add_argument_group("budgets (override the preset of the mode)")
    for flag, help_ in (("--epochs", "trainbr epochs per fit"), ("--coil-iterations", "COIL iterations"),
                        ("--dagger-iterations", "DAgger iterations"), ("--dart-iterations", "DART iterations"),
                        ("--rollout-directions", "DAgger/DART initial directions"),
                        ("--rollout-periods", "DAgger/DART roll-out periods"),
                        ("--mpc-steps-per-period", "MPC expert: CG4 steps per period"),
                        ("--mpc-iterations", "MPC expert: iteration limit (SQP iterations of the default solver)"),
                        ("--eval-ics", "evaluation runs (spread over the 12291)"), ("--eval-periods", "evaluation periods"),
                        ("--noise-ics", "noise-test runs"), ("--noise-periods", "noise-test periods"),
                        ("--standin-ics", "initial conditions of the stand-in LQR data set"),
                        ("--min-partial-pairs", "fewest usable pairs of a partial data set before the stand-in is used"),
                        ("--orthogonality-periods", "open-loop periods of the CG4/RK4 orthogonality figure")):
        budgets.add_argument(flag, type=int_flag(minimum=1), default=None, help=help_)
    p.add_argument("--no-trajectory", action="store_true", help="skip the closed-loop trajectory figure")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (stage lines are still printed)")
    p.set_defaults(func=run_pipeline_command)

    r = sub.add_parser("report", help="rebuild the pipeline's report from its finished stages, or a published "
                                      "report from its report data",
                       description="Regenerate <workdir>/report/<variant>/ (figures, report.md, results.json) from "
                                   "the finished stages, or with --results a published report folder (e.g. "
                                   "docs/results/consistent) from its report_data/ and pipeline_stages.json alone.")
    source = r.add_mutually_exclusive_group()
    source.add_argument("--workdir", default=None, help="work directory of a pipeline run (default runs/pipeline)")
    source.add_argument("--results", default=None, metavar="DIR",
                        help="a published report folder: rewrite its report.md, results.json and figures from its "
                             "report_data/ and pipeline_stages.json (no stage cache needed)")
    r.add_argument("--add-run", default=None, metavar="REPORT_DIR",
                   help="with --results: add the rows of another run's report folder (<workdir>/report/<variant>, "
                        "the same configuration but for its recipes) to the published one, then rewrite it")
    r.add_argument("--out", default=None, metavar="DIR",
                   help="with --results: write the regenerated files here instead (default: the folder itself)")
    r.add_argument("--no-progress", action="store_true")
    r.set_defaults(func=run_report_command)


def _recipe_names() -> list[str]:
    from learn.recipes import RECIPES

    return list(RECIPES)


def config_from_args(args: argparse.Namespace) -> Any:
    """The :class:`learn.pipeline.PipelineConfig` of the command-line arguments (preset + overrides)."""
    from learn.pipeline import PRESETS, PipelineConfig

    mode = "tiny" if args.tiny else "quick" if args.quick else "full"
    kw: dict[str, Any] = dict(PRESETS[mode])
    kw["variants"] = ("consistent", "reference") if args.variant == "both" else (args.variant,)
    # every core by default; --tiny's runs are too small to pay for starting worker processes
    workers = args.workers if args.workers is not None else 1 if args.tiny else available_cpus()
    kw.update(seed=args.seed, workers=workers, solve_orbit=args.solve_orbit, orbit=args.orbit, data_dir=args.data_dir)
    if args.data_source is not None:
        kw["data_source"] = args.data_source
    if args.expert is not None:
        kw["expert"] = args.expert
    if args.methods is not None:
        kw["methods"] = tuple(m.strip().lower() for m in args.methods.split(",") if m.strip())
    if args.recipe is not None:
        from learn.recipes import parse_recipe_names

        kw["recipes"] = parse_recipe_names(args.recipe)
    for name in ("epochs", "coil_iterations", "dagger_iterations", "dart_iterations", "rollout_directions",
                 "rollout_periods", "mpc_steps_per_period", "mpc_iterations", "eval_ics", "eval_periods", "noise_ics",
                 "noise_periods", "standin_ics", "min_partial_pairs", "orthogonality_periods"):
        v = getattr(args, name)
        if v is not None:
            kw[name] = v
    if args.no_trajectory:
        kw["trajectory"] = False
    return PipelineConfig(**kw)


def _terminate_as_interrupt() -> Any:
    """SIGTERM behaves like Ctrl-C: the running stage stops, finished stages stay. Returns the
    previous handler (None when it could not be set)."""
    import signal

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    try:
        return signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not in the main thread
        return None


def _restore(previous: Any) -> None:
    import signal

    if previous is not None:
        signal.signal(signal.SIGTERM, previous)


def run_pipeline_command(args: argparse.Namespace) -> int:
    from learn.pipeline import run_pipeline

    config = config_from_args(args)
    wall0, cpu0 = time.perf_counter(), _cpu_seconds()
    check_scheduler_args(args)  # before any stage: the evaluations need it hours later
    previous = _terminate_as_interrupt()
    try:
        summary = run_pipeline(config, args.workdir, progress=not args.no_progress, scheduler=args.scheduler)
    finally:
        _restore(previous)
    wall, cpu = time.perf_counter() - wall0, _cpu_seconds() - cpu0
    summary["wall_s"], summary["cpu_s"] = wall, cpu
    print(f"fwuav pipeline: {_minutes(wall)} wall, {cpu:.0f} s CPU (this process and its workers), "
          f"{config.workers} worker(s)", file=sys.stderr, flush=True)
    print(strict_json(summary))
    return 0


def _cpu_seconds() -> float:
    """User + system CPU time [s] of this process and of its finished children (the worker processes)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _minutes(seconds: float) -> str:
    m, s = divmod(int(round(seconds)), 60)
    return f"{m} min {s:02d} s" if m else f"{s} s"


def run_report_command(args: argparse.Namespace) -> int:
    if args.add_run is not None and args.results is None:
        raise ValueError("--add-run goes with --results (the published report the rows are added to)")
    if args.add_run is not None:
        from learn.pipeline.merge_reports import merge_published_reports

        paths = merge_published_reports(args.results, args.add_run, args.out)
        print(strict_json({"results": args.results, "added": args.add_run,
                           "written": {k: str(v) for k, v in paths.items()}}))
        return 0
    if args.results is not None:
        from learn.pipeline.published_report import render_published_report

        paths = render_published_report(args.results, args.out)
        print(strict_json({"results": args.results, "written": {k: str(v) for k, v in paths.items()}}))
        return 0
    if args.out is not None:
        raise ValueError("--out goes with --results (the work directory's report is written in <workdir>/report)")
    from learn.pipeline import regenerate_report

    summary = regenerate_report(args.workdir or "runs/pipeline", progress=not args.no_progress)
    print(strict_json(summary))
    return 0
