"""The shipped ``reference-cg4`` orbit: periodic under 100 CG4 steps, next to the verbatim one."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fwuav_drake.integrators import simulate_model
from fwuav_drake.orbit import DEFAULT_ORBITS, default_orbit, packaged_orbit_path, shipped_orbit, shipped_orbit_path
from fwuav_drake.tracking import weighted_error_norm


@pytest.fixture(scope="module")
def orbits():
    return shipped_orbit("reference-cg4"), shipped_orbit("reference-verbatim")


def test_it_is_the_reference_variants_default_and_the_verbatim_one_stays_shipped(orbits):
    periodic, verbatim = orbits
    assert DEFAULT_ORBITS["reference"] == "reference-cg4"
    assert default_orbit("reference").fingerprint() == periodic.fingerprint()
    assert packaged_orbit_path("reference") == shipped_orbit_path("reference-cg4")
    assert shipped_orbit_path("reference-verbatim").name == "reference.json"  # the file the docs and reports name
    assert verbatim.fingerprint() != periodic.fingerprint()
    with pytest.raises(ValueError, match="no shipped orbit is named 'reference'"):
        shipped_orbit("reference")  # ambiguous since the default changed: refused, not guessed


def test_one_free_period_closes(orbits):
    periodic, verbatim = orbits
    for orbit, at_most, at_least in ((periodic, 1e-9, 0.0), (verbatim, np.inf, 1e-3)):
        X = simulate_model(orbit.model(), orbit.X0, periods=1).X[-1]
        closure = weighted_error_norm(X, orbit.X0, orbit.scales)
        assert at_least <= closure <= at_most, closure  # the verbatim orbit drifts (ode45-periodic only)


def test_it_is_the_nearest_to_the_verbatim_orbit(orbits):
    periodic, verbatim = orbits
    assert periodic.variant == verbatim.variant == "reference"
    assert periodic.morphology == verbatim.morphology
    for f in dataclasses.fields(verbatim.kinematics):
        a, b = getattr(periodic.kinematics, f.name), getattr(verbatim.kinematics, f.name)
        assert abs(a - b) <= 1e-4, f.name
    assert abs(periodic.frequency - verbatim.frequency) <= 1e-4
    assert np.max(np.abs(periodic.X0 - verbatim.X0)) <= 1e-4


def test_mpc_expert_is_idle_on_it(orbits):
    """At zero error the MPC applies (almost) nothing: today's 2.9 rad/s on the verbatim orbit is
    the orbit's drift, not control."""
    from expert.mpc import MPCProblem

    periodic, _ = orbits
    sol = MPCProblem(periodic).solve(periodic.X0, rng=np.random.default_rng(0))
    assert np.max(np.abs(np.asarray(sol.slopes)[:60])) <= 1e-3
