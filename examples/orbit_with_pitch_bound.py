"""Forward flight at 0.5 m/s with the body pitched at most 30 deg: the finder's MathematicalProgram
with one constraint of our own.

``prepare_orbit_program`` does what ``solve_orbit`` does before the optimiser (continuation from the
hover orbit to 0.5 m/s, Gauss-Newton warm start, the program with its scaling and independent defect
rows); we add a linear constraint on the phase-0 body pitch ``theta_B0`` and ``setup.solve()`` runs
SNOPT, the projection, the Newton polish (which keeps linear constraints on the orbit variables)
and the verification, which also checks the added constraint.

    python examples/orbit_with_pitch_bound.py [--out orbit.json]
"""
from __future__ import annotations

import argparse

import numpy as np

from expert.orbit_finder import OrbitSolveOptions, prepare_orbit_program
from fwuav_drake.orbit import default_orbit, save_orbit

PITCH_LIMIT_DEG = 30.0


def solve_pitch_bounded(limit_deg: float = PITCH_LIMIT_DEG, *, verbose: int = 0):
    """The consistent variant's orbit at 0.5 m/s forward with ``theta_B0 <= limit_deg``."""
    opts = OrbitSolveOptions(objective="power", verbose=verbose)
    setup = prepare_orbit_program(default_orbit("consistent"), options=opts, velocity=(0.5, 0.0, 0.0))
    theta = setup.orbit_variable("theta_B0")  # an expression in rad, whatever the program's scaling
    setup.prog.AddLinearConstraint(theta <= np.radians(limit_deg)).evaluator().set_description("body pitch bound")
    return setup.solve()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="write the orbit file here")
    args = ap.parse_args()
    sol = solve_pitch_bounded(verbose=1)
    print(f"theta_B0 = {np.degrees(sol.z[18]):.3f} deg, f = {sol.orbit.frequency:.4f} Hz, "
          f"mean aerodynamic power {sol.objective * 1e3:.3f} mW, closure {sol.orbit.closure():.1e}; {sol.status}")
    if args.out:
        save_orbit(sol.orbit, args.out)


if __name__ == "__main__":
    main()
