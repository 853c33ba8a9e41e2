"""``fwuav evaluate envelope``: the envelope study (every test on every forward orbit for every
controller, :mod:`learn.pipeline.envelope_study`), and ``fwuav evaluate envelope-report DIR``, which
rewrites ``DIR/report.md`` from the committed ``DIR/envelope_data/`` alone."""
from __future__ import annotations

import argparse
import sys


def _speeds(text: str) -> tuple[float, ...]:
    import math

    try:
        values = tuple(float(p) for p in text.split(","))
    except ValueError:
        values = ()
    if not values or not all(math.isfinite(v) and v >= 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected non-negative speeds V1,V2,... [m/s], got {text!r}")
    return values


def register_envelope(esub: argparse._SubParsersAction) -> None:
    from fwuav_drake.validation import float_flag, int_flag, seed_flag
    from learn.pipeline.envelope_study import EnvelopeStudySettings

    d = EnvelopeStudySettings(variant="consistent")
    q = esub.add_parser("envelope", help="Table 1, noise, wind and gust on the orbits of the forward family",
                        description="The envelope study: every test on every forward orbit for every controller, "
                                    "one resumable, content-hashed stage per cell under --workdir; then the compact "
                                    "data (OUT/envelope_data/) and OUT/report.md.")
    q.add_argument("--variant", choices=("reference", "consistent"), required=True)
    q.add_argument("--controller", dest="controllers", action="append", required=True, metavar="zero|lqr|NAME=PATH.pt",
                   help="a controller (repeat): zero, lqr (the period map's discrete LQR, per orbit) or a checkpoint "
                        "(refused, and recorded so, on an orbit it was not made for)")
    q.add_argument("--speeds", type=_speeds, default=d.speeds, metavar="V1,V2,...",
                   help="forward speeds [m/s], members of the shipped family (default 0,0.2,0.3,0.5,1)")
    q.add_argument("--n-ics", type=int_flag(minimum=1), default=d.n_ics,
                   help=f"kept initial conditions per orbit, spread evenly (default {d.n_ics})")
    q.add_argument("--all-ics", action="store_true", help="every kept initial condition (the paper's 12291)")
    q.add_argument("--periods", type=int_flag(minimum=1, maximum=100_000), default=d.periods,
                   help=f"periods of the still-air test (default {d.periods})")
    q.add_argument("--noise-periods", type=int_flag(minimum=1, maximum=100_000), default=d.noise_periods,
                   help=f"periods of the noise test (default {d.noise_periods})")
    q.add_argument("--wind-periods", type=int_flag(minimum=1, maximum=100_000), default=d.wind_periods,
                   help=f"periods of the wind and gust tests (default {d.wind_periods})")
    q.add_argument("--wind-speeds", type=_speeds, default=d.wind_speeds, metavar="W1,W2,...",
                   help="steady-wind speeds [m/s], each along +x and +y (default 0.5)")
    q.add_argument("--gust-peak", type=float_flag(minimum=0.0), default=d.gust_peak,
                   help="peak of the 1-cosine gust along +x [m/s] (default 0.5; 0: no gust test)")
    q.add_argument("--test", dest="tests", action="append", default=None, metavar="NAME",
                   help="run only this test (repeat): table1, noise, wind-x-0.5, wind-y-0.5, gust-x-0.5, ...")
    q.add_argument("--ic-seed", type=seed_flag(), default=d.ic_seed, help="seed of the evaluation set (default 1)")
    q.add_argument("--seed", type=seed_flag(), default=d.noise_seed, help="seed of the noise test (default 0)")
    q.add_argument("--workers", type=int_flag(minimum=1, maximum=1024), default=1, help="worker processes (default 1)")
    q.add_argument("--workdir", required=True, help="stage folder (results and their records; resumable)")
    q.add_argument("--out", required=True, help="report folder: envelope_data/ and report.md")
    q.add_argument("--no-progress", action="store_true", help="no progress bar")
    q.set_defaults(func=run_envelope_command)

    r = esub.add_parser("envelope-report", help="rewrite an envelope report from its committed data",
                        description="Rewrite DIR/report.md from DIR/envelope_data/ alone (no evaluation).")
    r.add_argument("directory", help="report folder written by 'fwuav evaluate envelope --out'")
    r.set_defaults(func=run_envelope_report_command)


def run_envelope_command(args: argparse.Namespace) -> int:
    from fwuav_drake.fileio import strict_json
    from learn.pipeline.envelope_study import EnvelopeStudySettings, run_envelope_study

    settings = EnvelopeStudySettings(
        variant=args.variant, speeds=tuple(args.speeds), n_ics=None if args.all_ics else args.n_ics,
        periods=args.periods, noise_periods=args.noise_periods, wind_periods=args.wind_periods,
        wind_speeds=tuple(args.wind_speeds), gust_peak=args.gust_peak, ic_seed=args.ic_seed, noise_seed=args.seed,
        tests=None if args.tests is None else tuple(args.tests))  # fmt: skip
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    result = run_envelope_study(settings, list(args.controllers), workdir=args.workdir, out=args.out,
                                workers=args.workers, progress=not args.no_progress, log=log)
    print(strict_json(result))
    return 0


def run_envelope_report_command(args: argparse.Namespace) -> int:
    from fwuav_drake.fileio import strict_json
    from learn.evaluation.envelope import write_envelope_report

    print(strict_json({"report": write_envelope_report(args.directory).as_posix()}))
    return 0
