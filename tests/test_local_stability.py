"""The closed loop's period map at X_d: against the open-loop Floquet analysis and, for a linear
policy, against the chain rule with an independently computed input Jacobian."""
from __future__ import annotations

import numpy as np
import pytest

from expert.floquet import floquet_analysis
from fwuav_drake.integrators import simulate_model
from fwuav_drake.orbit import default_orbit
from fwuav_drake.slope_policies import ZeroPolicy, project_zero_sum
from fwuav_drake.systems.period_map import differenced_period_map
from fwuav_drake.tracking import tracking_error
from learn.evaluation import ClosedLoopConfig
from learn.evaluation.control import LinearPolicy
from learn.evaluation.local_stability import closed_loop_stability

K = 20


@pytest.fixture(scope="module")
def orbit():
    return default_orbit("consistent")


def test_zero_policy_gives_the_open_loop_multipliers(orbit):
    """The closed loop is differenced by the one routine (``differenced_period_map``): with the zero
    policy it is that routine on the integrator's period, and it approaches the exact Jacobian."""
    cl = closed_loop_stability(ZeroPolicy(), orbit, config=ClosedLoopConfig(steps_per_period=K))
    ol = floquet_analysis(orbit, steps_per_period=K)
    pv = np.asarray(orbit.scales)
    period = lambda X: simulate_model(orbit.model(), X, periods=1, steps_per_period=K).X[:, -1]  # noqa: E731
    d = differenced_period_map(orbit, period, rel_step=cl["rel_step_of_PV"])
    np.testing.assert_allclose(cl["monodromy"], pv[:, None] * d.A / pv[None, :], rtol=0, atol=1e-12)
    assert np.max(np.abs(np.asarray(cl["monodromy"]) - ol.monodromy)) < 1e-4 * np.max(np.abs(ol.monodromy))
    assert cl["spectral_radius"] == pytest.approx(ol.spectral_radius, rel=1e-4)


def test_linear_policy_matches_the_chain_rule(orbit):
    """M_cl = A + B G diag(1/PV): A the open-loop monodromy, B = dE_end/du from open-loop runs with
    perturbed slopes (integrators.simulate_model, not the closed-loop code), G the policy's gain."""
    rng = np.random.default_rng(4)
    G = project_zero_sum(rng.normal(size=(12, 60)) * 0.02).T  # (60,12), zero-sum per channel
    pol = LinearPolicy(gain=G)
    cfg = ClosedLoopConfig(steps_per_period=K, clip=False)
    cl = np.asarray(closed_loop_stability(pol, orbit, config=cfg, rel_step=1e-3)["monodromy"])
    A = floquet_analysis(orbit, steps_per_period=K, rel_step=1e-3).monodromy
    h = 1e-4
    U = np.concatenate([np.eye(60) * h, -np.eye(60) * h])[:, None, :]  # (120, 1 period, 60)
    X_end = simulate_model(orbit.model(), np.tile(orbit.X0, (120, 1)), periods=1, steps_per_period=K, slopes=U).X[:, -1]
    E = tracking_error(X_end, orbit.X0)
    B = ((E[:60] - E[60:]) / (2 * h)).T  # (12, 60)
    expected = A + B @ G @ np.diag(1.0 / np.asarray(orbit.scales))
    assert np.max(np.abs(cl - expected)) <= 1e-4 * np.max(np.abs(expected))
