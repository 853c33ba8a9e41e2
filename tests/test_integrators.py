"""Integrators: the reference orbit, convergence order, SO(3), batches, deviations."""
from __future__ import annotations

import numpy as np
import pytest

from fwuav_drake.integrators import (
    crouch_grossman_step,
    deviation_from_slopes,
    integrate,
    rk4_step,
    simulate_model,
)
from fwuav_drake.so3 import orthogonality_error
from fwuav_drake.state import unpack_state


def test_three_periods_follow_the_stored_trajectory(reference_model, reference_traj, reference_json):
    t = reference_traj["t"]
    traj = integrate(reference_model, np.array(reference_json["X0"]), h=t[1] - t[0], n_steps=len(t) - 1)
    np.testing.assert_allclose(traj.t, t, rtol=0, atol=1e-15)
    assert np.max(np.abs(traj.X - reference_traj["X"])) < 1e-2


def test_one_period_closes_under_reference(reference_orbit):
    traj = simulate_model(reference_orbit.model(), reference_orbit.X0, periods=1, steps_per_period=200)
    assert np.linalg.norm(traj.X[-1, 0:3] - reference_orbit.X0[0:3]) < 1e-6
    assert traj.X.shape == (201, 18) and traj.t[-1] == pytest.approx(reference_orbit.period)


def test_trajectory_metadata(reference_orbit):
    traj = simulate_model(reference_orbit.model(), reference_orbit.X0, periods=1, steps_per_period=10)
    assert traj.variant == "reference"
    assert traj.parameters["method"] == "cg4" and traj.parameters["steps_per_period"] == 10
    with pytest.raises(Exception):
        traj.t = None  # frozen


def _smooth_stretch_errors(model, X0, t0, span, steps):
    """Errors of CG4 with ``steps`` steps over ``span`` against a 64x finer CG4 solution."""
    fine = integrate(model, X0, h=span / (64 * steps[-1]), n_steps=64 * steps[-1], t0=t0, record_every=64 * steps[-1])
    ref = fine.X[-1]
    errs = []
    for n in steps:
        out = integrate(model, X0, h=span / n, n_steps=n, t0=t0, record_every=n).X[-1]
        errs.append(np.max(np.abs(out - ref) / np.maximum(np.abs(ref), 1.0)))
    return np.array(errs)


def test_cg4_is_fourth_order_on_a_smooth_stretch(reference_orbit):
    """Between stroke reversals (no aerodynamic kinks) the observed order is ~4."""
    model = reference_orbit.model()
    T = reference_orbit.period
    # mid-downstroke: flapping angle phi ~ cos(w t) has its reversals at t = 0 and T/2
    t0 = 0.15 * T
    X0 = simulate_model(model, reference_orbit.X0, periods=1, steps_per_period=200).X[30]
    errs = _smooth_stretch_errors(model, X0, t0, 0.2 * T, [4, 8, 16])
    order = np.log2(errs[:-1] / errs[1:])
    assert np.all(order > 3.5), f"observed orders {order}, errors {errs}"


def test_rotation_stays_orthogonal_cg4_vs_rk4(reference_orbit):
    model = reference_orbit.model()
    X0 = reference_orbit.X0
    cg = simulate_model(model, X0, periods=5, steps_per_period=100)
    rk = simulate_model(model, X0, periods=5, steps_per_period=100, method="rk4")
    e_cg = orthogonality_error(unpack_state(cg.X).R)
    e_rk = orthogonality_error(unpack_state(rk.X).R)
    assert e_cg.max() <= 1e-13
    assert e_rk[-1] > 10 * e_cg.max()  # RK4 leaves SO(3)


@pytest.mark.slow
def test_cg4_orthogonality_over_1000_periods():
    """1000 periods at 100 steps with CG4 keep ``||R^T R - I|| <= 1e-12``.

    The open-loop hover is unstable (it leaves the orbit within tens of periods), so the hover is
    held by an LQR feedback on the linearised period map (``learn.experts``); the attitude still
    sweeps the flapping-induced pitch oscillation every period."""
    from fwuav_drake.orbit import default_orbit
    from learn.experts import lqr_expert
    from learn.rollout import rollout

    orbit = default_orbit("consistent")
    expert = lqr_expert(orbit)
    X0 = orbit.X0 + np.concatenate([np.zeros(12), 0.5 * orbit.scales[6:12]])  # a kick in the velocities
    res = rollout(model=orbit.model(), orbit=orbit, controller=lambda X, e, p: expert(e), X0=X0[None], periods=1000)
    assert res.alive.all()
    assert orthogonality_error(unpack_state(res.states[0]).R).max() <= 1e-12


@pytest.mark.parametrize("step", [crouch_grossman_step, rk4_step])
def test_batch_step_equals_single_steps(reference_orbit, step):
    model = reference_orbit.model()
    rng = np.random.default_rng(3)
    from fwuav_drake.tracking import perturb_states, sample_unit_blocks

    X = perturb_states(reference_orbit.X0, reference_orbit.scales * sample_unit_blocks(rng, 6))
    d, r = rng.normal(0, 0.01, (6, 6)), rng.normal(0, 1.0, (6, 6))
    h = reference_orbit.period / 100
    batch = step(model, 0.01, X, h, d, r)
    single = np.concatenate([step(model, 0.01, X[i : i + 1], h, d[i : i + 1], r[i : i + 1]) for i in range(6)])
    np.testing.assert_allclose(batch, single, rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("step", [crouch_grossman_step, rk4_step])
def test_per_state_times_and_step_lengths_equal_separate_steps(reference_orbit, step):
    """A batch whose states have their own time and step length (copies of another flapping
    frequency) steps each state exactly as a batch of one with that time and length, including
    past the core's slicing size."""
    from fwuav_drake.integrators import STEP_CHUNK
    from fwuav_drake.tracking import perturb_states, sample_unit_blocks

    model = reference_orbit.model()
    rng = np.random.default_rng(4)
    n = STEP_CHUNK + 3
    X = perturb_states(reference_orbit.X0, reference_orbit.scales * sample_unit_blocks(rng, n))
    h = reference_orbit.period / 100 * rng.uniform(0.8, 1.2, n)
    t = rng.uniform(0.0, reference_orbit.period, n)
    d, r = rng.normal(0, 0.01, (n, 6)), rng.normal(0, 1.0, (n, 6))
    batch = step(model, t, X, h, d, r)
    pick = [0, 1, STEP_CHUNK - 1, STEP_CHUNK, n - 1]
    single = np.concatenate([step(model, t[i], X[i : i + 1], h[i], d[i : i + 1], r[i : i + 1]) for i in pick])
    np.testing.assert_allclose(batch[pick], single, rtol=1e-13, atol=1e-13)
    # One shared length given as an array equals the scalar form.
    np.testing.assert_array_equal(step(model, t[:4], X[:4], np.full(4, h[0])), step(model, t[:4], X[:4], h[0]))
    with pytest.raises(ValueError, match="step lengths h"):
        step(model, t[:4], X[:4], h[:3])


def test_piecewise_linear_deviation(reference_orbit):
    T = reference_orbit.period
    rng = np.random.default_rng(0)
    s = rng.uniform(-1, 1, (2, 60))
    delta, rate, end = deviation_from_slopes(s, 100, T)
    assert delta.shape == (200, 1, 6) and rate.shape == (200, 1, 6)
    # continuity: delta[k+1] = delta[k] + rate[k] dt
    dt = T / 100
    np.testing.assert_allclose(delta[1:], delta[:-1] + rate[:-1] * dt, atol=1e-15)
    # knots: Delta(t_s) = h_seg * cumulative sum of slopes
    knots = (T / 10) * np.cumsum(s.reshape(20, 6), 0)
    np.testing.assert_allclose(delta[10::10, 0], knots[:-1], atol=1e-15)
    np.testing.assert_allclose(end[0], knots[-1], atol=1e-15)


def test_zero_sum_slopes_return_deviation_to_zero(reference_orbit):
    T = reference_orbit.period
    s = np.random.default_rng(1).uniform(-2, 2, (3, 10, 6))
    s -= s.mean(1, keepdims=True)
    _, _, end = deviation_from_slopes(s.reshape(3, 60), 100, T)
    assert np.abs(end).max() < 1e-15


def test_divergence_gives_nan_not_an_exception(reference_orbit):
    X0 = reference_orbit.X0.copy()
    X0[15:18] = [0.0, 1e9, 0.0]
    traj = simulate_model(reference_orbit.model(), X0, periods=1, steps_per_period=10)
    assert not np.all(np.isfinite(traj.X[-1]))


def test_bad_integrator_input(reference_orbit):
    m = reference_orbit.model()
    with pytest.raises(ValueError, match="unknown integration method"):
        integrate(m, reference_orbit.X0, h=1e-3, n_steps=1, method="euler")
    with pytest.raises(ValueError, match="step h"):
        integrate(m, reference_orbit.X0, h=-1.0, n_steps=1)
    with pytest.raises(ValueError, match="multiple of 10"):
        simulate_model(m, reference_orbit.X0, periods=1, steps_per_period=25, slopes=np.zeros((1, 60)))
    bad = reference_orbit.X0.copy()
    bad[0] = np.inf
    with pytest.raises(ValueError, match="initial state 0 is not finite"):
        simulate_model(m, bad, periods=1)
