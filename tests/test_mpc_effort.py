"""The MPC's optional slope-effort term (``MPCConfig.slope_effort_weight``)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from expert.mpc import MPCConfig, MPCProblem
from expert.mpc_shooting import N_HORIZON_SLOPES
from fwuav_drake.orbit import default_orbit
from fwuav_drake.tracking import perturb_states, sample_unit_blocks


@pytest.fixture(scope="module")
def orbit():
    return default_orbit("consistent")


def test_default_keeps_the_papers_objective_and_serialisation(orbit):
    assert json.dumps(MPCConfig().to_dict()) == json.dumps(MPCConfig(slope_effort_weight=0.0).to_dict())
    assert "slope_effort_weight" not in MPCConfig().to_dict()
    assert MPCConfig(slope_effort_weight=1e-3).to_dict()["slope_effort_weight"] == 1e-3
    with pytest.raises(ValueError, match="slope_effort_weight"):
        MPCConfig(slope_effort_weight=-1.0)
    with pytest.raises(ValueError, match="slope_effort_weight"):
        MPCConfig(slope_effort_weight=float("nan"))


def test_effort_term_value_gradient_and_hessian(orbit):
    lam = 1e-3
    plain, effort = MPCProblem(orbit), MPCProblem(orbit, MPCConfig(slope_effort_weight=lam))
    rng = np.random.default_rng(0)
    X0 = perturb_states(orbit.X0, sample_unit_blocks(rng, 1)[0] * 0.3 * np.asarray(orbit.scales)).reshape(18)
    v = plain.rollout_guess(X0, rng.normal(size=N_HORIZON_SLOPES))
    J0, g0 = plain.objective(v)
    J1, g1 = effort.objective(v)
    u = v[:N_HORIZON_SLOPES]
    assert J1 - J0 == pytest.approx(0.5 * lam * float(u @ u), rel=1e-12)
    # the added gradient against central differences of the added value (an independent estimate)
    h = 1e-3
    for i in (0, 17, 119):
        e = np.zeros_like(v)
        e[i] = h
        fd = ((effort.objective(v + e)[0] - plain.objective(v + e)[0])
              - (effort.objective(v - e)[0] - plain.objective(v - e)[0])) / (2 * h)
        assert (g1 - g0)[i] == pytest.approx(fd, rel=1e-8)
    dH = effort.objective_hessian(v) - plain.objective_hessian(v)
    np.testing.assert_allclose(np.diag(dH)[:N_HORIZON_SLOPES], lam, rtol=0, atol=1e-15)
    assert np.count_nonzero(dH) == N_HORIZON_SLOPES


def _first_period_spread(orbit, weight: float) -> float:
    """Relative difference of the first-period slopes solved from a zero and a random guess."""
    p = MPCProblem(orbit, MPCConfig(slope_effort_weight=weight))
    rng = np.random.default_rng(5)
    X0 = perturb_states(orbit.X0, sample_unit_blocks(rng, 4)[0] * 0.1 * np.asarray(orbit.scales)).reshape(18)
    guess = rng.normal(size=N_HORIZON_SLOPES)
    a = p.solve(X0, rng=np.random.default_rng(0))
    b = p.solve(X0, rng=np.random.default_rng(0), guess_slopes=guess)
    assert a.accepted and b.accepted
    return float(np.linalg.norm(a.slopes[:60] - b.slopes[:60]) / np.linalg.norm(a.slopes[:60]))


def test_effort_term_makes_the_slopes_unique(orbit):
    """From two starting guesses the paper's objective gives first-period slopes that differ by
    more than their size; with the effort term they agree (docs/learning.md)."""
    assert _first_period_spread(orbit, 0.0) > 0.5
    assert _first_period_spread(orbit, 1e-3) < 0.05
