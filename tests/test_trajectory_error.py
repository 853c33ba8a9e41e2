"""orbit.trajectory_error: the error against the orbit at the same phase, at every step."""
import numpy as np
import pytest

import re
from pathlib import Path

from fwuav_drake.integrators import simulate_model
from fwuav_drake.orbit import default_orbit
from fwuav_drake.tracking import weighted_error_norm


def test_trajectory_error_is_phase_aligned_and_zero_on_the_orbit():
    orbit = default_orbit("consistent")
    model, K = orbit.model(), orbit.steps_per_period  # the orbit closes on its own grid
    on_orbit = simulate_model(model, orbit.X0, periods=2, steps_per_period=K)
    assert np.max(orbit.trajectory_error(on_orbit.t, on_orbit.X, steps_per_period=K)) < 1e-8
    # the period-start error only is nonzero mid-period along the orbit itself: not what a user wants
    assert np.max(weighted_error_norm(on_orbit.X, orbit.X0, orbit.scales)) > 0.1
    X0 = orbit.X0.copy()
    X0[0] += 2e-3
    run = simulate_model(model, X0, periods=2, steps_per_period=K, record_every=5)
    err = orbit.trajectory_error(run.t, run.X, steps_per_period=K)
    assert err.shape == (len(run.t),)
    k = 27  # sample 27 = step 135 = phase 35 of 100 in the second period
    expected = weighted_error_norm(run.X[k], on_orbit.X[35], orbit.scales)
    np.testing.assert_allclose(err[k], expected, rtol=1e-9)
    np.testing.assert_allclose(err[0], weighted_error_norm(X0, orbit.X0, orbit.scales), rtol=1e-12)


def test_trajectory_error_refuses_times_off_the_grid_and_bad_shapes():
    orbit = default_orbit("consistent")
    t = np.array([0.0, 0.3 * orbit.period / 100])
    with pytest.raises(ValueError, match="on the grid of 100 steps per period"):
        orbit.trajectory_error(t, np.tile(orbit.X0, (2, 1)))
    with pytest.raises(ValueError, match="N = 1 times"):
        orbit.trajectory_error(np.zeros(1), np.tile(orbit.X0, (2, 1)))


ROOT = Path(__file__).resolve().parents[1]


def test_no_two_functions_are_called_simulate():
    """``simulate_model`` (the equations, batched) and ``simulate_diagram`` (a Drake closed loop) were
    both called ``simulate``: neither name exists any more, and nothing imports it."""
    from fwuav_drake import integrators, systems

    assert "simulate" not in integrators.__all__ and "simulate" not in systems.__all__
    assert not hasattr(systems, "simulate") and not hasattr(systems.builders, "simulate")
    assert not hasattr(integrators, "simulate")
    old = re.compile(r"(?:import[^\n]*\bsimulate\b(?!_)|\b(?:integrators|systems)\.simulate\b(?!_))")
    users = sorted(p.relative_to(ROOT).as_posix() for d in ("fwuav_drake", "expert", "learn", "lab", "examples", "tests", "docs")
                   for p in (ROOT / d).rglob("*") if p.suffix in (".py", ".md") and p.name != "test_trajectory_error.py"
                   and old.search(p.read_text()))
    users += ["README.md"] if old.search((ROOT / "README.md").read_text()) else []
    assert users == [], users
