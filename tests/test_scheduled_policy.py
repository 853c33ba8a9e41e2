"""A conditioned policy in the offset-free loop (learn/scheduled_policy.py) and in a Drake Diagram with
the wind estimator (expert/wind_estimator_system.py, fwuav_drake/systems/planned_controller.py):
against the told-the-wind binding, the heading symmetry, the NumPy loop and the NumPy estimator."""
from __future__ import annotations

import runpy
from pathlib import Path

import numpy as np
import pytest

from expert.offset_free import fly_scheduled, wind_correction
from expert.wind_estimator_system import PlanSchedule, WindEstimator, build_planned_flight, simulate_planned_flight
from fwuav_drake.closed_loop_period import PeriodSettings, advance_period
from fwuav_drake.disturbances import Disturbance
from fwuav_drake.orbit import default_orbit, shipped_orbit
from fwuav_drake.periodic_orbit import turned_orbit
from fwuav_drake.state import pack_state, unpack_state
from fwuav_drake.systems.flight_plan import FlightPlan
from fwuav_drake.systems.planned_controller import PlannedPolicyController
from learn.checkpoints import load_policy
from learn.scheduled_policy import PolicyDecider, policy_offset_free_config, run_scheduled_policy

ROOT = Path(__file__).resolve().parents[1]
DAGGER = ROOT / "data" / "policies" / "consistent" / "envelope" / "train-dagger" / "policy.pt"
WIND = np.array([0.3, 0.0, 0.0])


@pytest.fixture(scope="module")
def policy():
    return load_policy(DAGGER)


@pytest.fixture(scope="module")
def wind_orbit():
    return shipped_orbit("consistent", velocity=(0, 0, 0), wind=tuple(WIND))


def _kicked(orbit):
    x0 = np.array(orbit.X0)
    x0[12:15] += [0.02, 0.01, -0.01]
    return x0


def test_converged_loop_is_the_told_the_wind_binding(policy, wind_orbit):
    """Started with the estimate at the plant's wind and the wind orbit's heading (kept), the loop flies
    the wind's orbit with the policy bound to it, as the evaluator's period does (to round-off)."""
    assert np.array_equal(wind_orbit.X0[0:3], shipped_orbit("consistent").X0[0:3])  # the same reference point
    x0, P = _kicked(wind_orbit), 3
    run = run_scheduled_policy(policy, x0, np.zeros((P, 3)), start="consistent", disturbance=Disturbance(wind=tuple(WIND)),
                               offset_free=policy_offset_free_config(0.0), initial_estimate=WIND, initial_heading=np.pi)
    assert np.allclose(run.scheduled_winds, WIND, atol=1e-12) and np.max(np.abs(run.wind_estimates - WIND)) < 1e-4
    bound = policy.bound(orbit=wind_orbit)
    X, D = x0[None], np.zeros((1, 6))
    for k in range(P):
        out = advance_period(wind_orbit.model(), X, D, period_index=k, settings=PeriodSettings(), orbit=wind_orbit, policy=bound)
        X, D = out.X, out.deviation
        assert np.max(np.abs(X[0] - run.period_start_states[k + 1])) < 1e-10
        assert abs(out.error[0] - run.period_errors[k + 1]) < 1e-9


def test_orbit_condition_is_invariant_under_heading(policy):
    """``condition="orbit"``: a state and orbit turned together about the vertical give the policy the
    same input (the heading symmetry), also for a turned hover (no air velocity to take a heading from)."""
    decider = PolicyDecider(policy, condition="orbit")
    rng = np.random.default_rng(3)
    for o in (shipped_orbit("consistent"), shipped_orbit("consistent", velocity=(0.3, 0, 0))):
        s = unpack_state(o.X0)
        X = pack_state(s.x + rng.normal(0, 1e-3, 3), s.R, s.xdot + rng.normal(0, 0.05, 3), s.Omega + rng.normal(0, 1, 3))
        want = decider.inputs(X, o, o.velocity, o.wind)
        for psi in (0.7, -2.0, np.pi):
            turned = turned_orbit(o, psi)
            c, sn = np.cos(psi), np.sin(psi)
            Rz = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])
            u = unpack_state(X)
            got = decider.inputs(pack_state(Rz @ u.x, Rz @ u.R, Rz @ u.xdot, u.Omega), turned, turned.velocity, turned.wind)
            assert np.max(np.abs(got - want)) < 1e-12


def test_the_mpc_decider_is_run_offset_free(policy):
    """``fly_scheduled`` with a decider is the loop ``run_offset_free`` runs: a zero-slope decider's
    estimate is the estimator's correction from the same period (most of a steady wind in one)."""

    class Zero:
        steps_per_period, zero_sum_projection, clip = 100, True, True

        def decide(self, period, X, orbit, model_wind, velocity, wind_estimate, *, rng):
            from expert.offset_free import PeriodDecision
            return PeriodDecision(slopes=np.zeros(60), weights=np.ones(18))

    hover = shipped_orbit("consistent")
    w = np.array([0.0, 0.2, 0.0])
    run = fly_scheduled(hover.X0, np.zeros((1, 3)), start="consistent", disturbance=Disturbance(wind=tuple(w)),
                        decider=Zero(), rng=np.random.default_rng(0))
    dw, _ = wind_correction(hover.model(), hover.X0, np.zeros(60), run.period_start_states[1], np.zeros(3), hover.scales,
                            steps_per_period=100)
    assert np.array_equal(run.wind_estimates[1], dw) and np.max(np.abs(dw - w)) < 0.1 * 0.2


def test_diagram_estimator_feeds_the_condition_as_the_numpy_loop(policy, wind_orbit):
    """The Diagram's WindEstimator (discrete state, once per period) feeding the policy's condition,
    on a fixed plan: the NumPy loop with the plan's orbits gives the same states and estimates."""
    P, w0 = 3, np.array([0.25, 0.02, 0.0])
    plan = FlightPlan.of([wind_orbit] * P)
    x0 = _kicked(wind_orbit)
    traj = simulate_planned_flight(build_planned_flight(plan=plan, policy=policy, initial_estimate=w0), x0)
    run = fly_scheduled(x0, np.zeros((P, 3)), start="consistent", disturbance=Disturbance(wind=tuple(WIND)),
                        decider=PolicyDecider(policy, condition="estimate"), rng=np.random.default_rng(0),
                        newton=PlanSchedule(plan), initial_estimate=w0)
    par = traj.parameters
    assert np.max(np.abs(np.asarray(par["period_start_states"]) - run.period_start_states)) < 1e-10
    assert np.max(np.abs(np.asarray(par["wind_estimates"]) - run.wind_estimates)) < 1e-12
    assert np.max(np.abs(run.wind_estimates[-1] - WIND)) < 1e-3  # it estimated the plant's wind
    conds = np.asarray(par["conditions"])
    assert np.array_equal(conds[:, 3:5], np.asarray(par["wind_estimates"])[:P, 0:2]) and np.all(conds[:, 5] == 0)


def test_command_step_example_matches_the_numpy_loop(capsys):
    """The example's Diagram (hover, 0.5 m/s forward, hover; one period each) against ``fly_scheduled``."""
    main = runpy.run_path(str(ROOT / "examples" / "conditioned_command_step_in_drake.py"))["main"]
    out = main(["--before", "1", "--forward", "1", "--after", "1"])
    assert out["max_state_difference"] < 1e-10 and out["max_reference_difference"] == 0.0
    traj = out["trajectory"]
    assert np.asarray(traj.parameters["conditions"])[1, 0] == 0.5  # the command reached the condition port
    assert out["flight"].plan.orbit(1).frequency < out["flight"].plan.orbit(0).frequency  # two period lengths


def test_refusals(policy, wind_orbit):
    with pytest.raises(TypeError, match="ConditionedPolicy"):
        PolicyDecider(lambda e: np.zeros((len(e), 60)))
    with pytest.raises(ValueError, match="condition"):
        PolicyDecider(policy, condition="truth")
    with pytest.raises(ValueError, match="variant"):
        run_scheduled_policy(policy, default_orbit("reference").X0, np.zeros((1, 3)), start="reference",
                             disturbance=Disturbance())
    with pytest.raises(TypeError, match="condition_size"):
        PlannedPolicyController(plan=FlightPlan.of([wind_orbit]), policy=lambda e: np.zeros((1, 60)))
    with pytest.raises(TypeError, match="FlightPlan"):
        WindEstimator(plan=[wind_orbit])
    with pytest.raises(ValueError, match="initial wind estimate"):
        WindEstimator(plan=FlightPlan.of([wind_orbit]), initial_estimate=(np.nan, 0, 0))
    with pytest.raises(ValueError, match="initial wind estimate"):
        run_scheduled_policy(policy, wind_orbit.X0, np.zeros((1, 3)), start="consistent", disturbance=Disturbance(),
                             initial_estimate=(0.0, 1.0))


def test_docs_table_is_the_committed_runs():
    """The table in docs/evaluation.md is the example's ``--table`` of the committed runs."""
    table = runpy.run_path(str(ROOT / "examples" / "conditioned_policy_wind_table.py"))["table"](
        ROOT / "docs" / "data" / "conditioned_wind" / "runs.json")
    assert len(table.splitlines()) > 30
    assert table in (ROOT / "docs" / "evaluation.md").read_text()
