"""Orthogonality error of the attitude: Crouch-Grossman (CG4) versus classical RK4.

The paper's orthogonality-error figure: the open-loop reference hover is simulated with the
geometric CG4 method (``R`` updated by exponentials, so it stays on SO(3)) and with RK4 on the
flattened 18-vector (``R`` drifts off SO(3)), and ``||R^T R - I||_F`` is plotted against time on a
log scale.

The packaged ``consistent`` orbit (the default, as everywhere in the project) stays finite for the
full 1000 periods. The open-loop reference hover (the paper's model, ``--variant reference``: its
CG4-periodic orbit ``reference-cg4``) is unstable: from its ``X0`` the state overflows to NaN in
period 18 (at 100 steps per period; in period 14 from the verbatim orbit,
``--orbit fwuav_drake/data/orbits/reference.json``, which leaves the orbit after about 11 periods). The script integrates period by period, stops a trajectory
at its first non-finite state, plots up to that point and records where it diverged.

The computation is :func:`fwuav_drake.orthogonality.compare_orthogonality` and the drawing
:func:`learn.report.plot_orthogonality` (the pipeline's report draws the same figure); this script
is their command-line front end.

Outputs: the PNG at ``--out`` and a JSON summary next to it (same name, ``.json``).

    python examples/orthogonality_error.py --out runs/orthogonality_consistent.png
    python examples/orthogonality_error.py --variant reference --out runs/orthogonality_reference.png
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from fwuav_drake.fileio import atomic_write_bytes
from fwuav_drake.orbit import default_orbit, load_orbit
from fwuav_drake.orthogonality import METHODS, compare_orthogonality
from learn.report import plot_orthogonality


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--orbit", type=Path, default=None,
                   help="orbit file (our format or the reference hover_orbit.json); default: the packaged orbit of --variant")
    p.add_argument("--variant", choices=("reference", "consistent"), default="consistent",
                   help="default orbit to use when --orbit is not given (default: consistent; reference: reference-cg4, the "
                        "paper's model on its CG4-periodic orbit; the verbatim one is fwuav_drake/data/orbits/reference.json)")
    p.add_argument("--periods", type=int, default=1000, help="flapping periods to simulate (default 1000)")
    p.add_argument("--steps-per-period", type=int, default=100, help="fixed steps per period (default 100)")
    p.add_argument("--samples-per-period", type=int, default=10,
                   help="recorded states per period (must divide --steps-per-period; default 10)")
    p.add_argument("--batch", type=int, default=1,
                   help="trajectories: the orbit's X0 plus batch-1 perturbed copies (default 1)")
    p.add_argument("--perturb-scale", type=float, default=1e-3,
                   help="size of the perturbations in units of the orbit's scales PV (default 1e-3)")
    p.add_argument("--seed", type=int, default=0, help="seed of the perturbations (default 0)")
    p.add_argument("--out", type=Path, default=Path("runs/orthogonality.png"), help="PNG path (JSON alongside)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the comparison, write the PNG and JSON, and return the JSON summary."""
    args = build_parser().parse_args(argv)
    if args.batch < 1:
        raise ValueError(f"--batch must be at least 1, got {args.batch}")
    orbit = load_orbit(args.orbit) if args.orbit is not None else default_orbit(args.variant)
    histories, summary = compare_orthogonality(
        orbit, periods=args.periods, steps_per_period=args.steps_per_period, samples_per_period=args.samples_per_period,
        batch=args.batch, perturb_scale=args.perturb_scale, rng=np.random.default_rng(args.seed),
        progress=not args.quiet)  # fmt: skip
    summary = {"orbit": str(args.orbit) if args.orbit is not None else f"packaged {args.variant} orbit", **summary,
               "seed": args.seed}  # fmt: skip
    title = (f"Orthogonality error, open-loop hover\n{summary['variant']} variant, {args.steps_per_period} steps per "
             f"period, {args.batch} {'trajectory' if args.batch == 1 else 'trajectories'}")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    plot_orthogonality(histories, args.out, period=summary["period_s"], title=title)
    json_path = args.out.with_suffix(".json")
    atomic_write_bytes(json_path, (json.dumps(summary, indent=2) + "\n").encode())
    if not args.quiet:
        for m in METHODS:
            s = summary["methods"][m]
            n = s["nominal"]
            print(f"{m}: X0 run: last finite period {n['last_finite_period']:.1f}, final ||R^T R - I|| = "
                  f"{n['final_error']:.3e} (max {n['max_error']:.3e}); all finite: {s['all_finite']}",
                  file=sys.stderr)  # fmt: skip
        print(f"wrote {args.out} and {json_path}", file=sys.stderr)
    return summary


if __name__ == "__main__":
    main()
