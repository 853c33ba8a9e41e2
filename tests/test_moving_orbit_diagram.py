"""``build_closed_loop`` on a moving orbit (a shipped forward-flight member): the plant flies the
orbit's kinematics at its frequency; the open loop equals the core period to round-off; the
controllers compare against ``orbit.desired_state(k T)``, so the Diagram with a policy equals
``advance_period(orbit=...)``, and the MPC expert holds the advancing desired state."""
from __future__ import annotations

import numpy as np
import pytest

from fwuav_drake.closed_loop_period import PeriodSettings, advance_period, state_in_orbit_frame
from fwuav_drake.orbit import shipped_orbit
from fwuav_drake.systems import build_closed_loop, simulate_diagram

PERIODS = 3


@pytest.fixture(scope="module")
def forward():
    return shipped_orbit("consistent", velocity=(0.5, 0.0, 0.0))


def _start(orbit):
    X = np.array(orbit.X0)
    X[0] += 2e-3  # 2 mm ahead and 2 cm/s faster
    X[12] += 0.02
    return X


class _LinearGain:
    """A fixed linear policy of the normalised error (its slopes change with the reference)."""

    name = "linear-gain"

    def __init__(self, rng: np.random.Generator) -> None:
        self.G = 0.5 * rng.standard_normal((60, 12))

    def __call__(self, e: np.ndarray) -> np.ndarray:
        return e @ self.G.T


def test_the_plant_flies_the_orbits_kinematics_and_the_open_loop_is_the_core_period(forward):
    cl = build_closed_loop(orbit=forward, open_loop_slopes=np.zeros((PERIODS, 60)))
    assert cl.plant.period == forward.period and cl.model.kinematics == forward.kinematics
    assert abs(forward.frequency - shipped_orbit("consistent").frequency) > 0.5  # not the hover's wing beat
    traj = simulate_diagram(cl, periods=PERIODS)
    X, d = forward.X0[None], np.zeros((1, 6))
    for k in range(PERIODS):
        out = advance_period(cl.model, X, d, period_index=k, settings=PeriodSettings(), orbit=forward,
                             slopes=np.zeros((1, 60)))
        np.testing.assert_allclose(traj.X[(k + 1) * 100], out.X[0], rtol=0, atol=1e-12)
        X, d = out.X, out.deviation
    # periodic up to the translation v T: the error against the advancing desired state stays at the closure's
    assert np.max(cl.weighted_errors(traj)) < 1e-10
    assert traj.X[-1, 0] - forward.X0[0] == pytest.approx(0.5 * PERIODS * forward.period, abs=1e-9)


def test_a_policy_in_the_diagram_sees_the_advancing_reference_as_advance_period_does(forward):
    policy = _LinearGain(np.random.default_rng(3))
    cl = build_closed_loop(orbit=forward, policy=policy)
    X1 = _start(forward)
    traj = simulate_diagram(cl, X1, periods=PERIODS)
    X, d = X1[None], np.zeros((1, 6))
    for k in range(PERIODS):
        out = advance_period(cl.model, X, d, period_index=k, settings=PeriodSettings(), orbit=forward, policy=policy)
        np.testing.assert_allclose(traj.parameters["applied_slopes"][k], out.applied_slopes[0], rtol=0, atol=1e-11)
        np.testing.assert_allclose(traj.X[(k + 1) * 100], out.X[0], rtol=0, atol=1e-11)
        expected = forward.normalised_error(k * forward.period, X[0])
        np.testing.assert_allclose(traj.parameters["policy_errors"][k], expected, rtol=0, atol=1e-12)
        X, d = out.X, out.deviation
    # the reference moved: against the fixed X0 the last decision would have seen another error
    last_fixed = forward.normalised_error(0.0, traj.X[(PERIODS - 1) * 100])
    assert np.max(np.abs(last_fixed - np.asarray(traj.parameters["policy_errors"][-1]))) > 1.0


def test_state_in_orbit_frame_removes_the_translation_and_leaves_a_hover_alone(forward):
    hover = shipped_orbit("consistent")
    X = forward.desired_state(2 * forward.period)
    np.testing.assert_allclose(state_in_orbit_frame(X, forward, 2 * forward.period), forward.X0, atol=1e-15)
    assert state_in_orbit_frame(hover.X0, hover, 3 * hover.period) is hover.X0


def test_the_mpc_expert_in_the_diagram_holds_the_advancing_desired_state(forward):
    from expert.expert_policy import ExpertPolicy

    cl = build_closed_loop(orbit=forward, policy=ExpertPolicy(orbit=forward))
    traj = simulate_diagram(cl, _start(forward), periods=2)
    at_start, largest = cl.period_errors(traj)
    assert at_start[0] > 1.0  # the start is off the orbit ...
    assert at_start[-1] < 0.2 * at_start[0] and np.all(largest < 3.0 * at_start[0])  # ... and the MPC brings it back
    x_end = traj.X[-1, 0:3]
    assert np.linalg.norm(x_end - forward.desired_state(2 * forward.period)[0:3]) < 1e-3  # [m]
