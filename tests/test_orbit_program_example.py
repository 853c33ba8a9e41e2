"""examples/orbit_with_pitch_bound.py: the finder's program with a constraint of our own still
converges, keeps the constraint through the polish, and is an orbit at 0.5 m/s."""
from __future__ import annotations

import runpy
from pathlib import Path

import numpy as np
import pytest

from expert.orbit_finder import OrbitSolveOptions, prepare_orbit_program
from fwuav_drake.orbit import default_orbit, shipped_orbit

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "orbit_with_pitch_bound.py"


def _example() -> dict:
    return runpy.run_path(str(EXAMPLE), run_name="orbit_with_pitch_bound")  # the example's names


def test_the_setup_is_warm_started_and_names_orbit_variables():
    opts = OrbitSolveOptions(formulation="single", max_iterations=2, objective="power", verbose=0)
    setup = prepare_orbit_program(default_orbit("consistent"), options=opts, velocity=(0.2, 0.0, 0.0))
    ev = setup.problem.evaluate(setup.x0, derivatives=False)
    assert np.max(np.abs(ev.residual)) < 1e-6  # the continuation and warm start already made it periodic
    assert setup.iterations["continuation_members"] == 2
    with pytest.raises(ValueError, match="no orbit variable is named"):
        setup.orbit_variable("pitch")
    newton = prepare_orbit_program(default_orbit("consistent"), velocity=(0.1, 0.0, 0.0),
                                   options=OrbitSolveOptions(solver="newton", formulation="single", verbose=0))
    with pytest.raises(ValueError, match="builds no program"):
        newton.orbit_variable("f")
    # an added bound the answer cannot meet is reported by name, never silently dropped
    setup.prog.AddLinearConstraint(setup.orbit_variable("f") >= 12.5).evaluator().set_description("too fast")
    from expert.orbit_finder import OrbitSolveError

    with pytest.raises(OrbitSolveError, match="too fast"):
        setup.solve()


@pytest.mark.slow
def test_forward_flight_with_a_body_pitch_bound():
    sol = _example()["solve_pitch_bounded"](30.0)
    free = shipped_orbit("consistent", velocity=(0.5, 0.0, 0.0))
    from expert.orbit_variables import VARIABLE_INDEX, variables_from_orbit

    pitch = VARIABLE_INDEX["theta_B0"]
    unbounded = np.degrees(variables_from_orbit(free.kinematics, free.X0)[pitch])
    assert np.degrees(sol.z[pitch]) <= 30.0 + 1e-7 < unbounded  # the bound is active: it did something
    assert sol.orbit.closure() <= 1e-9 and np.array_equal(sol.orbit.velocity, [0.5, 0.0, 0.0])
