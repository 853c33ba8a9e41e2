"""Drake systems: plant vs plain integrator, schedule semantics, policy controller, builders."""
from __future__ import annotations

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, TriggerType
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

from fwuav_drake.integrators import simulate_model as integrate_periods
from fwuav_drake.slope_policies import ConstantSchedulePolicy, ZeroPolicy, postprocess_slopes, slope_bound
from fwuav_drake.systems import (
    FlappingWingPlant,
    PeriodicPolicyController,
    SlopeSequenceSource,
    WingDeviationSchedule,
    appendage_poses,
    build_closed_loop,
    simulate_diagram,
)
from fwuav_drake.tracking import normalised_error

K = 20  # steps per period: enough for the semantics, keeps the default run fast


def zero_sum_slopes(rng: np.random.Generator, periods: int, scale: float) -> np.ndarray:
    s = rng.uniform(-scale, scale, (periods, 10, 6))
    return (s - s.mean(axis=1, keepdims=True)).reshape(periods, 60)


class RecordingPolicy:
    """Returns fixed slopes and records every input it is called with."""

    def __init__(self, slopes: np.ndarray | None = None, *, wants_state: bool = False) -> None:
        self.slopes = np.zeros(60) if slopes is None else np.asarray(slopes, float)
        self.wants_state = wants_state
        self.inputs: list[np.ndarray] = []
        self.name = "recorder"

    def __call__(self, inp: np.ndarray) -> np.ndarray:
        self.inputs.append(np.array(inp))
        return np.tile(self.slopes, (inp.shape[0], 1))


# ---------------------------------------------------------------------------------- equivalence
@pytest.mark.parametrize("variant", ["reference", "consistent"])
def test_open_loop_diagram_equals_plain_integrator(reference_orbit, variant):
    # Small deviations: the hover is open-loop unstable (the reference variant at 20 steps per
    # period diverges within 3 periods under 1 rad/s slopes); the comparison needs finite runs.
    P = 2
    slopes = zero_sum_slopes(np.random.default_rng(3), P, 0.3)
    slopes[0, 0:6] += 0.2  # period 0 is not zero-sum: Delta carries over into period 1
    delta0 = np.array([0.002, -0.001, 0.001, 0.0, 0.001, -0.002])
    cl = build_closed_loop(orbit=reference_orbit, variant=variant, policy=None, open_loop_slopes=slopes,
                           steps_per_period=K, delta0=delta0)
    assert cl.model.variant == variant
    diagram = simulate_diagram(cl, periods=P)
    plain = integrate_periods(cl.model, reference_orbit.X0, periods=P, steps_per_period=K,
                              slopes=slopes, delta0=delta0)
    assert diagram.X.shape == plain.X.shape == (P * K + 1, 18)
    assert np.all(np.isfinite(plain.X))
    np.testing.assert_array_equal(diagram.t, plain.t)
    np.testing.assert_allclose(diagram.X, plain.X, rtol=0, atol=1e-12)
    np.testing.assert_allclose(diagram.delta, plain.delta, rtol=0, atol=1e-14)
    # the deviation really acted: the nominal run is far away
    nominal = integrate_periods(cl.model, reference_orbit.X0, periods=P, steps_per_period=K)
    assert np.max(np.abs(nominal.X[-1] - plain.X[-1])) > 1e-3
    assert np.max(np.abs(plain.delta[K])) > 1e-3  # Delta(T) != 0 after the non-zero-sum period


@pytest.mark.parametrize("variant", ["reference", "consistent"])
def test_closed_loop_constant_policy_equals_plain_integrator(reference_orbit, variant):
    """The controller's decision at t_pK drives the step from t_pK (no one-period delay)."""
    P = 2
    s = zero_sum_slopes(np.random.default_rng(5), 1, 0.5)[0]
    cl = build_closed_loop(orbit=reference_orbit, variant=variant, policy=ConstantSchedulePolicy(s),
                           steps_per_period=K)
    diagram = simulate_diagram(cl, periods=P)
    plain = integrate_periods(cl.model, reference_orbit.X0, periods=P, steps_per_period=K, slopes=np.tile(s, (P, 1)))
    np.testing.assert_allclose(diagram.X, plain.X, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.array(diagram.parameters["applied_slopes"]), np.tile(s, (P, 1)), atol=1e-15)


def test_unconnected_plant_input_is_the_nominal_kinematics(reference_orbit, reference_model):
    builder = DiagramBuilder()
    plant = builder.AddSystem(FlappingWingPlant(reference_model, steps_per_period=K, initial_state=reference_orbit.X0))
    logger = LogVectorOutput(plant.state_output, builder, publish_triggers={TriggerType.kPerStep})
    diagram = builder.Build()
    sim = Simulator(diagram)
    sim.Initialize()
    sim.AdvanceTo(K * plant.time_step)
    X = logger.FindLog(sim.get_context()).data().T
    plain = integrate_periods(reference_model, reference_orbit.X0, periods=1, steps_per_period=K)
    np.testing.assert_allclose(X, plain.X, rtol=0, atol=1e-12)


def test_plant_outputs_match_the_core(reference_orbit, reference_model):
    plant = FlappingWingPlant(reference_model, steps_per_period=K, initial_state=reference_orbit.X0)
    ctx = plant.CreateDefaultContext()
    u = np.r_[0.02, -0.01, 0.03, 0.01, -0.02, 0.015, np.zeros(6)]
    plant.wing_deviation_input.FixValue(ctx, u)
    t = 3 * plant.time_step
    ctx.SetTime(t)
    X = reference_orbit.X0.copy()
    X[0:3] = [0.01, -0.02, 0.03]
    plant.SetState(ctx, X)
    np.testing.assert_array_equal(plant.state_output.Eval(ctx), X)
    body = plant.body_pose_output.Eval(ctx)
    np.testing.assert_allclose(body.rotation().matrix(), X[3:12].reshape(3, 3).T, atol=1e-15)
    np.testing.assert_allclose(body.translation(), X[0:3], atol=1e-15)
    terms = reference_model.terms(t, X, u[:6])
    np.testing.assert_allclose(plant.aerodynamic_forces_output.Eval(ctx),
                               np.concatenate([terms.F_R[0], terms.F_L[0], terms.M_R[0], terms.M_L[0]]), rtol=1e-14)
    np.testing.assert_allclose(plant.generalised_aerodynamic_forces_output.Eval(ctx), terms.f_a[0], rtol=1e-14)
    # The right-wing pose is R Q_R at the root x + R mu_R, with Q_R the core's (deviated) wing attitude.
    R = X[3:12].reshape(3, 3).T
    right = plant.right_wing_pose_output.Eval(ctx)
    np.testing.assert_allclose(right.rotation().matrix(), R @ terms.Q[0, 0], atol=1e-14)
    np.testing.assert_allclose(right.translation(), X[0:3] + R @ reference_model.morphology.mu_R, atol=1e-15)
    left = plant.left_wing_pose_output.Eval(ctx)
    np.testing.assert_allclose(left.rotation().matrix(), R @ terms.Q[1, 0], atol=1e-14)
    abd = plant.abdomen_pose_output.Eval(ctx)
    np.testing.assert_allclose(abd.rotation().matrix(), R @ terms.Q[2, 0], atol=1e-14)
    poses = appendage_poses(reference_model, t, X[None], u[None, :6])
    np.testing.assert_allclose(poses.left_p[0], left.translation(), atol=1e-15)


def test_plant_force_outputs_share_one_terms_evaluation(reference_orbit, reference_model, monkeypatch):
    plant = FlappingWingPlant(reference_model, steps_per_period=K, initial_state=reference_orbit.X0)
    ctx = plant.CreateDefaultContext()
    calls = []
    original = type(reference_model).terms
    monkeypatch.setattr(type(reference_model), "terms", lambda self, *a, **k: calls.append(1) or original(self, *a, **k))
    forces = plant.aerodynamic_forces_output.Eval(ctx)
    plant.generalised_aerodynamic_forces_output.Eval(ctx)
    plant.aerodynamic_forces_output.Eval(ctx)
    assert len(calls) == 1  # one cache entry feeds both ports
    ctx.SetTime(plant.time_step)  # a new time invalidates the cache
    assert not np.array_equal(plant.aerodynamic_forces_output.Eval(ctx), forces)
    assert len(calls) == 2


def test_plant_rejects_bad_configuration(reference_model):
    with pytest.raises(ValueError, match="multiple of 10"):
        FlappingWingPlant(reference_model, steps_per_period=25)
    plant = FlappingWingPlant(reference_model, steps_per_period=K)
    bad = np.zeros(18)  # R = 0 is not a rotation
    with pytest.raises(ValueError, match="rotation"):
        plant.SetState(plant.CreateDefaultContext(), bad)


# ---------------------------------------------------------------------------------- schedule
def run_schedule(slopes: np.ndarray, *, period: float, steps: int, delta0=None):
    """Schedule fed by open-loop slopes; returns the per-step log (t, [Delta, slope])."""
    builder = DiagramBuilder()
    P = len(slopes)
    source = builder.AddSystem(SlopeSequenceSource(slopes, period=period, steps_per_period=steps))
    schedule = builder.AddSystem(WingDeviationSchedule(period=period, steps_per_period=steps, delta0=delta0))
    builder.Connect(source.slopes_output, schedule.slopes_input)
    logger = LogVectorOutput(schedule.wing_deviation_output, builder, publish_triggers={TriggerType.kPerStep})
    sim = Simulator(builder.Build())
    sim.Initialize()
    sim.AdvanceTo(P * steps * schedule.time_step)
    log = logger.FindLog(sim.get_context())
    return log.sample_times(), log.data().T


def test_schedule_is_continuous_piecewise_linear_with_the_right_knots():
    T, steps, P = 0.085, 40, 2
    rng = np.random.default_rng(11)
    slopes = rng.uniform(-5, 5, (P, 60))  # not zero-sum: knots accumulate across periods
    delta0 = rng.uniform(-0.1, 0.1, 6)
    t, out = run_schedule(slopes, period=T, steps=steps, delta0=delta0)
    h = T / steps
    assert len(t) == P * steps + 1
    np.testing.assert_allclose(t, h * np.arange(P * steps + 1), rtol=0, atol=1e-15)
    seg_rate = slopes.reshape(P * 10, 6)
    knot_t = np.arange(P * 10 + 1) * T / 10
    knot_v = delta0 + np.vstack([np.zeros(6), np.cumsum(seg_rate * T / 10, axis=0)])
    # Delta at every step equals the linear interpolation of the knot values (independent formula).
    for j in range(6):
        np.testing.assert_allclose(out[:, j], np.interp(t, knot_t, knot_v[:, j]), rtol=0, atol=1e-13)
    # the slope output is the slope of the segment containing t (the last sample is a period start)
    seg_of_step = np.minimum(np.arange(P * steps + 1) // (steps // 10), P * 10 - 1)
    np.testing.assert_array_equal(out[:-1, 6:], seg_rate[seg_of_step[:-1]])
    # continuity: Delta + slope * h at each step end is the next step's Delta
    np.testing.assert_allclose(out[:-1, :6] + out[:-1, 6:] * h, out[1:, :6], rtol=0, atol=1e-13)


def test_zero_sum_slopes_return_delta_to_zero_at_each_period_end():
    T, steps, P = 0.085, 20, 3
    slopes = zero_sum_slopes(np.random.default_rng(2), P, 5.0)
    t, out = run_schedule(slopes, period=T, steps=steps)
    ends = out[::steps, :6]
    assert len(ends) == P + 1
    np.testing.assert_allclose(ends, 0.0, atol=1e-15)
    assert np.max(np.abs(out[:, :6])) > 1e-3  # it did move in between


def test_unconnected_schedule_input_is_zero():
    sched = WingDeviationSchedule(period=0.1, steps_per_period=K)
    ctx = sched.CreateDefaultContext()
    np.testing.assert_array_equal(sched.wing_deviation_output.Eval(ctx), np.zeros(12))


# ---------------------------------------------------------------------------------- post-processing
def test_postprocess_projects_and_clips_when_asked_and_passes_through_otherwise():
    rng = np.random.default_rng(7)
    b = slope_bound(11.757539032132236)
    raw = rng.uniform(-3 * b, 3 * b, (50, 60)) + 2.0  # out of bound and non-zero-sum
    untouched = postprocess_slopes(raw, bound=b, zero_sum_projection=False, clip=False)
    np.testing.assert_array_equal(untouched, raw)
    clipped = postprocess_slopes(raw, bound=b, zero_sum_projection=False, clip=True)
    np.testing.assert_array_equal(clipped, np.clip(raw, -b, b))
    projected = postprocess_slopes(raw, bound=b, zero_sum_projection=True, clip=False)
    np.testing.assert_allclose(projected.reshape(50, 10, 6).sum(1), 0, atol=1e-12)
    shift = (projected - raw).reshape(50, 10, 6)  # one constant per channel: minus its mean slope
    np.testing.assert_allclose(shift, np.broadcast_to(-raw.reshape(50, 10, 6).mean(1, keepdims=True), shift.shape),
                               atol=1e-12)
    both = postprocess_slopes(raw, bound=b, zero_sum_projection=True, clip=True)
    assert np.all(np.abs(both) <= b + 1e-15)
    np.testing.assert_allclose(both.reshape(50, 10, 6).sum(1), 0, atol=1e-12)
    # feasible input (zero-sum, in bound) comes back unchanged up to the mean's round-off
    feasible = zero_sum_slopes(rng, 5, 0.5 * b)
    np.testing.assert_allclose(postprocess_slopes(feasible, bound=b), feasible, atol=1e-14)
    with pytest.raises(ValueError, match="non-finite"):
        postprocess_slopes(np.full(60, np.nan), bound=b)


def test_projection_onto_box_and_zero_sum_is_the_nearest_point():
    """Both switches on: the result is the Euclidean projection onto {|u| <= b, sum u = 0}
    (checked against a general-purpose constrained solver)."""
    from scipy.optimize import minimize

    rng = np.random.default_rng(8)
    b = 1.0
    for _ in range(3):
        s = rng.uniform(-3, 3, 10) + 1.5
        raw = np.zeros((10, 6))
        raw[:, 2] = s
        ours = postprocess_slopes(raw.reshape(60), bound=b).reshape(10, 6)[:, 2]
        res = minimize(lambda u: 0.5 * np.sum((u - s) ** 2), np.zeros(10), jac=lambda u: u - s,
                       bounds=[(-b, b)] * 10, constraints=[{"type": "eq", "fun": np.sum, "jac": np.ones_like}],
                       method="SLSQP", options={"ftol": 1e-14, "maxiter": 500})
        assert res.success
        np.testing.assert_allclose(ours, res.x, atol=1e-7)
        assert abs(ours.sum()) < 1e-12 and np.all(np.abs(ours) <= b)


@pytest.mark.parametrize("switches", [(True, True), (False, False)])
def test_controller_applies_post_processing_only_when_asked(reference_orbit, switches):
    zero_sum, clip = switches
    raw = np.linspace(-20.0, 30.0, 60)  # far out of bound and not zero-sum
    policy = RecordingPolicy(raw)
    cl = build_closed_loop(orbit=reference_orbit, policy=policy, steps_per_period=K,
                           zero_sum_projection=zero_sum, clip_slopes=clip)
    traj = simulate_diagram(cl, periods=1)
    applied = np.array(traj.parameters["applied_slopes"][0])
    np.testing.assert_array_equal(np.array(traj.parameters["raw_slopes"][0]), raw)
    if zero_sum:
        b = 0.5 * reference_orbit.frequency
        assert np.all(np.abs(applied) <= b + 1e-15)
        np.testing.assert_allclose(applied.reshape(10, 6).sum(0), 0, atol=1e-12)
    else:
        np.testing.assert_array_equal(applied, raw)


# ---------------------------------------------------------------------------------- controller
def test_controller_calls_policy_once_per_period_at_the_start_with_the_right_error(reference_orbit):
    o = reference_orbit
    P = 3
    X0 = o.X0.copy()
    dx, dw = 2.0e-4, 0.1  # position offset along e1 [m], body rate offset about b2 [rad/s]
    X0[0] += dx
    X0[16] += dw
    policy = RecordingPolicy(zero_sum_slopes(np.random.default_rng(1), 1, 1.0)[0])
    cl = build_closed_loop(orbit=o, policy=policy, steps_per_period=K)
    traj = simulate_diagram(cl, X0, periods=P)
    assert len(policy.inputs) == P
    assert all(inp.shape == (1, 12) for inp in policy.inputs)
    # period 0, by hand: only the x and Omega_y entries differ from zero, divided by PV
    expected0 = np.zeros(12)
    expected0[0] = dx / o.scales[0]
    expected0[10] = dw / o.scales[10]
    np.testing.assert_allclose(policy.inputs[0][0], expected0, rtol=0, atol=1e-12)
    # later periods: the error of the state at the period start t_pK (not one step later)
    for p in range(P):
        np.testing.assert_allclose(policy.inputs[p][0], normalised_error(traj.X[p * K], o.X0, o.scales),
                                   rtol=0, atol=1e-12)
        wrong = normalised_error(traj.X[p * K + 1], o.X0, o.scales)
        assert np.max(np.abs(policy.inputs[p][0] - wrong)) > 1e-3
    np.testing.assert_allclose(np.array(traj.parameters["policy_errors"]), np.vstack(policy.inputs)[:, :], atol=0)


def test_policy_wanting_the_state_receives_the_measured_state(reference_orbit):
    policy = RecordingPolicy(wants_state=True)
    cl = build_closed_loop(orbit=reference_orbit, policy=policy, steps_per_period=K)
    traj = simulate_diagram(cl, periods=2)
    assert [inp.shape for inp in policy.inputs] == [(1, 18), (1, 18)]
    np.testing.assert_array_equal(policy.inputs[1][0], traj.X[K])


class NaNPolicy:
    name = "nan-in-period-1"

    def __init__(self):
        self.calls = 0

    def __call__(self, e):
        self.calls += 1
        out = np.zeros((e.shape[0], 60))
        if self.calls == 2:
            out[0, 7] = np.nan
        return out


def test_policy_returning_nan_raises_naming_period_and_policy(reference_orbit):
    cl = build_closed_loop(orbit=reference_orbit, policy=NaNPolicy(), steps_per_period=K)
    with pytest.raises(ValueError, match=r"policy 'nan-in-period-1' returned non-finite slopes at period 1"):
        simulate_diagram(cl, periods=3)


@pytest.mark.parametrize("bad", [lambda e: np.zeros((1, 59)), lambda e: np.zeros((60, 1)), lambda e: "slopes"])
def test_policy_returning_wrong_shape_raises_naming_period_and_policy(reference_orbit, bad):
    bad.name = "malformed"
    cl = build_closed_loop(orbit=reference_orbit, policy=bad, steps_per_period=K)
    with pytest.raises(ValueError, match=r"policy 'malformed' returned .* at period 0"):
        simulate_diagram(cl, periods=1)


def test_measurement_noise_is_seeded_bounded_and_only_on_the_policy_input(reference_orbit):
    o = reference_orbit

    def run(seed, noise="radial"):
        policy = RecordingPolicy()
        cl = build_closed_loop(orbit=o, policy=policy, steps_per_period=K, noise=noise, rng=seed)
        traj = simulate_diagram(cl, periods=2)
        return np.vstack(policy.inputs), traj

    a, traj_a = run(4)
    b, _ = run(4)
    c, _ = run(5)
    np.testing.assert_array_equal(a, b)
    assert np.max(np.abs(a - c)) > 1e-6
    # the zero policy ignores the input, so the true state is the noise-free nominal run
    nominal = integrate_periods(o.model(), o.X0, periods=2, steps_per_period=K)
    np.testing.assert_allclose(traj_a.X, nominal.X, atol=1e-12)
    # period 0 starts on the orbit: the input is the noise alone, each 3-block inside 1e-3 (normalised)
    blocks = np.linalg.norm(a[0].reshape(4, 3), axis=1)
    assert np.all(blocks <= 1e-3 * (1 + 1e-6)) and np.all(blocks > 0)
    g, _ = run(np.random.default_rng(9), noise="gaussian")
    assert 1e-5 < np.std(g[0]) < 1e-2
    with pytest.raises(ValueError, match="explicit rng"):
        PeriodicPolicyController.from_orbit(o, policy=ZeroPolicy(), noise="radial")


def test_zero_policy_diagram_is_the_nominal_run(reference_orbit):
    cl = build_closed_loop(orbit=reference_orbit, policy="zero", steps_per_period=K)
    traj = simulate_diagram(cl, periods=1, record_every=5)
    plain = integrate_periods(cl.model, reference_orbit.X0, periods=1, steps_per_period=K, record_every=5)
    np.testing.assert_array_equal(traj.t, plain.t)
    np.testing.assert_allclose(traj.X, plain.X, atol=1e-12)
    assert traj.parameters["policy"] == "zero" and traj.parameters["engine"] == "drake-diagram"


def test_builder_argument_errors(reference_orbit, reference_model):
    with pytest.raises(ValueError, match="either a policy or open_loop_slopes"):
        build_closed_loop(orbit=reference_orbit, policy=ZeroPolicy(), open_loop_slopes=np.zeros((1, 60)))
    with pytest.raises(ValueError, match="needs the orbit"):
        build_closed_loop(model=reference_model, policy=ZeroPolicy())
    with pytest.raises(ValueError, match="need a policy"):
        build_closed_loop(model=reference_model, policy=None, open_loop_slopes=np.zeros((1, 60)), noise="radial")


def test_hand_composed_diagram_with_a_constant_source(reference_orbit, reference_model):
    """A ConstantVectorSource on the schedule is a fixed per-period schedule, as through the builder."""
    s = zero_sum_slopes(np.random.default_rng(12), 1, 1.0)[0]
    builder = DiagramBuilder()
    plant = builder.AddSystem(FlappingWingPlant(reference_model, steps_per_period=K, initial_state=reference_orbit.X0))
    sched = builder.AddSystem(WingDeviationSchedule(period=reference_model.period, steps_per_period=K))
    src = builder.AddSystem(ConstantVectorSource(s))
    builder.Connect(src.get_output_port(), sched.slopes_input)
    builder.Connect(sched.wing_deviation_output, plant.wing_deviation_input)
    diagram = builder.Build()
    sim = Simulator(diagram)
    sim.Initialize()
    sim.AdvanceTo(2 * K * plant.time_step)
    X = plant.GetState(plant.GetMyContextFromRoot(sim.get_context()))
    plain = integrate_periods(reference_model, reference_orbit.X0, periods=2, steps_per_period=K, slopes=np.tile(s, (2, 1)))
    np.testing.assert_allclose(X, plain.X[-1], atol=1e-12)


def test_model_configuration_passes_through_the_builder(reference_orbit):
    wind = np.array([0.2, 0.0, -0.1])
    cl = build_closed_loop(orbit=reference_orbit, policy="zero", steps_per_period=K, abdomen="absent", wind=wind)
    assert cl.model.abdomen == "absent" and np.array_equal(cl.model.wind, wind)
    traj = simulate_diagram(cl, periods=1)
    plain = integrate_periods(reference_orbit.model(abdomen="absent", wind=wind), reference_orbit.X0,
                              periods=1, steps_per_period=K)
    np.testing.assert_allclose(traj.X, plain.X, atol=1e-12)
    windless = integrate_periods(reference_orbit.model(abdomen="absent"), reference_orbit.X0, periods=1,
                                 steps_per_period=K)
    assert np.max(np.abs(windless.X[-1] - traj.X[-1])) > 1e-6
    plant = FlappingWingPlant.from_configuration(variant="reference", abdomen="fixed", steps_per_period=K)
    assert plant.model.abdomen == "fixed" and plant.steps_per_period == K


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["reference", "consistent"])
def test_open_loop_equivalence_at_the_default_100_steps(reference_orbit, variant):
    P = 2
    slopes = zero_sum_slopes(np.random.default_rng(21), P, 0.3)
    cl = build_closed_loop(orbit=reference_orbit, variant=variant, policy=None, open_loop_slopes=slopes,
                           steps_per_period=100)
    diagram = simulate_diagram(cl, periods=P)
    plain = integrate_periods(cl.model, reference_orbit.X0, periods=P, steps_per_period=100, slopes=slopes)
    assert np.all(np.isfinite(plain.X))
    np.testing.assert_allclose(diagram.X, plain.X, rtol=0, atol=1e-12)


def test_policy_raising_is_reported_with_period_and_policy(reference_orbit):
    def failing(errors):
        raise KeyError("no such gain")

    failing.name = "failing-policy"
    cl = build_closed_loop(orbit=reference_orbit, policy=failing, steps_per_period=K)
    with pytest.raises(RuntimeError, match=r"policy 'failing-policy' failed at period 0 .*no such gain"):
        simulate_diagram(cl, periods=1)
