"""Drake's own tools on the systems (issue 32, items 1 and 2): the plant, the schedule and the
controller convert to ``AutoDiffXd`` from the one source of the equations; their derivatives
against independent estimates (Richardson-extrapolated central differences of the compiled double
path) and the project's supplied tangents; ``Linearize``, ``FirstOrderTaylorApproximation``,
``DirectTranscription``; the period map as a discrete ``AffineSystem`` for LQR."""
from __future__ import annotations

import numpy as np
import pytest
from pydrake.autodiffutils import AutoDiffXd, ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.planning import DirectTranscription
from pydrake.solvers import SnoptSolver, SolverOptions
from pydrake.systems.analysis import Simulator_
from pydrake.systems.controllers import DiscreteTimeLinearQuadraticRegulator
from pydrake.systems.primitives import FirstOrderTaylorApproximation, Linearize

from fwuav_drake.backends import compiled_enabled
from fwuav_drake.integrators import crouch_grossman_step, simulate_model
from fwuav_drake.orbit import default_orbit
from fwuav_drake.slope_policies import project_zero_sum
from fwuav_drake.so3 import expm_so3_components, so3_log
from fwuav_drake.state import unpack_state
from fwuav_drake.systems import FlappingWingPlant, PeriodicPolicyController, WingDeviationSchedule, build_closed_loop
from fwuav_drake.systems.period_map import period_map_jacobians, period_map_system
from fwuav_drake.tracking import normalised_error, perturb_states, state_from_normalised_error

D0 = np.array([0.01, -0.02, 0.005, 0.0, 0.01, -0.01])  # a deviation [rad] and its slopes [rad/s]
R0 = np.array([0.2, -0.1, 0.3, 0.05, -0.2, 0.1])


@pytest.fixture(scope="module")
def orbit():
    return default_orbit("consistent")


@pytest.fixture(scope="module")
def jacobians(orbit):
    return period_map_jacobians(orbit, cache=False)  # computed here, whatever another test cached


def _chart(X0: np.ndarray, z: np.ndarray) -> np.ndarray:
    """``X0 (+) z``: ``x + dx``, ``R exp(hat(dtheta))``, ``xdot + dv``, ``Omega + dw`` on any scalars."""
    s = unpack_state(X0)
    E = np.array(expm_so3_components(z[3], z[4], z[5]), dtype=z.dtype).reshape(3, 3)
    X = np.empty(18, dtype=z.dtype)
    X[0:3], X[3:12] = s.x + z[0:3], (s.R @ E).T.reshape(9)
    X[12:15], X[15:18] = s.xdot + z[6:9], s.Omega + z[9:12]
    return X


def _step_tangent(X1: np.ndarray, X1_ref: np.ndarray) -> np.ndarray:
    """The 12 chart coordinates of ``X1`` about ``X1_ref`` (attitude ``log(R_ref^T R)``)."""
    a, b = unpack_state(X1_ref), unpack_state(X1)
    return np.concatenate([b.x - a.x, so3_log(a.R.T @ b.R), b.xdot - a.xdot, b.Omega - a.Omega])


def _richardson(f, n: int, steps: np.ndarray) -> np.ndarray:
    """Columns ``(4 D(h/2) - D(h)) / 3`` of central differences ``D`` of ``f`` at 0."""
    cols = []
    for j in range(n):
        e = np.zeros(n)
        e[j] = 1.0
        d = [(f(e * h) - f(-e * h)) / (2 * h) for h in (steps[j], steps[j] / 2)]
        cols.append((4 * d[1] - d[0]) / 3)
    return np.array(cols).T


def test_the_systems_convert_to_autodiff_and_the_double_plant_stays_compiled(orbit):
    plant = FlappingWingPlant.from_orbit(orbit)
    ad = plant.ToAutoDiffXd()
    assert ad.model is plant.model and ad.num_input_ports() == plant.num_input_ports() == 2
    assert WingDeviationSchedule(period=orbit.period).ToAutoDiffXd().steps_per_period == 100
    assert PeriodicPolicyController.from_orbit(orbit, policy=lambda e: e @ np.zeros((12, 60))).ToAutoDiffXd()
    cl = build_closed_loop(orbit=orbit, policy="zero")
    assert len(cl.diagram.ToAutoDiffXd().GetSystems()) == len(cl.diagram.GetSystems())
    # the double plant's update is the compiled kernel's step, bit for bit
    assert compiled_enabled()
    ctx = plant.CreateDefaultContext()
    plant.wing_deviation_input.FixValue(ctx, np.concatenate([D0, R0]))
    stepped = plant.EvalUniquePeriodicDiscreteUpdate(ctx).get_vector(0).CopyToVector()
    expected = crouch_grossman_step(plant.model, 0.0, orbit.X0[None], plant.time_step, D0[None], R0[None])[0]
    np.testing.assert_array_equal(stepped, expected)


def test_the_gradient_of_one_cg4_step_equals_independent_and_supplied_derivatives(orbit, monkeypatch):
    """d (step) / d (state chart, deviation, slopes) of the AutoDiffXd plant, against Richardson
    differences of the compiled double step (1e-8 relative) and the MPC's tangent propagation
    (``expert.segment_tangents``): with its default acceleration Jacobian (forward differences at
    1e-8 of each scale: its own accuracy, ~5e-7 here), and with the exact one
    (``expert.exact_acceleration``): 1e-8 relative."""
    from expert.segment_tangents import ACCELERATION_STEP, propagate_segment_tangents

    plant = FlappingWingPlant.from_orbit(orbit)
    h, t0 = plant.time_step, 13 * plant.time_step
    ad = plant.ToAutoDiffXd()
    ctx = ad.CreateDefaultContext()
    ctx.SetTime(AutoDiffXd(t0))
    z = InitializeAutoDiff(np.zeros(24))[:, 0]
    ad.wing_deviation_input.FixValue(ctx, np.concatenate([D0 + z[12:18], R0 + z[18:24]]))
    with np.errstate(divide="ignore", invalid="ignore"):  # sqrt(0)'s derivative in an unused branch
        ctx.SetDiscreteState(0, _chart(orbit.X0, z[:12]))
        X1 = ad.EvalUniquePeriodicDiscreteUpdate(ctx).get_vector(0).CopyToVector()
    V, G = ExtractValue(X1)[:, 0], ExtractGradient(X1)
    R1 = unpack_state(V).R
    dR = G[3:12].reshape(3, 3, 24).transpose(1, 0, 2)  # column-major R
    M = np.einsum("ki,kjp->ijp", R1, dR)  # R1^T dR: a skew matrix per input
    J_ad = np.concatenate([G[0:3], np.stack([M[2, 1], M[0, 2], M[1, 0]]), G[12:15], G[15:18]])

    def step(w):
        X = _chart(orbit.X0, w[:12].astype(float))
        X1 = crouch_grossman_step(plant.model, t0, X[None], h, (D0 + w[12:18])[None], (R0 + w[18:24])[None])[0]
        return _step_tangent(X1, V)

    pv = orbit.scales
    J_r = _richardson(step, 24, np.concatenate([pv, np.full(6, 1e-2), np.full(6, 1e-1)]) * 1e-3)
    scale = np.max(np.abs(J_ad), axis=1, keepdims=True)
    assert np.max(np.abs(J_r - J_ad) / scale) < 1e-8  # 2.7e-11 measured

    s = unpack_state(orbit.X0[None])
    T = np.zeros((1, 12, 24))
    T[0, :, :12] = np.eye(12)
    Td, Tr = np.zeros((1, 6, 24)), np.zeros((1, 6, 24))
    Td[0, :, 12:18], Tr[0, :, 18:24] = np.eye(6), np.eye(6)
    acc_steps = ACCELERATION_STEP * np.concatenate([pv[3:12], np.ones(6)])

    def tangent_step():
        *_, J_t, _, _ = propagate_segment_tangents(
            plant.model, np.array([t0]), s.x, s.R, s.xdot, s.Omega, D0[None], R0[None], T, Td, Tr, dt=h, steps=1,
            ref_x=np.zeros((1, 1, 3)), acc_steps=acc_steps)
        return J_t[0]

    J_t = tangent_step()
    gap = np.max(np.abs(J_t - J_ad) / scale)
    assert gap < 2e-6  # the tangents' forward differences
    assert gap == pytest.approx(np.max(np.abs(J_t - J_r) / scale), rel=1e-3)  # the gap is the tangents'
    _use_exact_acceleration_jacobian(monkeypatch)
    assert np.max(np.abs(tangent_step() - J_ad) / scale) < 1e-8  # exact: the hand-written chain rule


def _use_exact_acceleration_jacobian(monkeypatch) -> None:
    """The tangent propagation with the exact acceleration Jacobian (``expert.exact_acceleration``)
    in place of its forward differences, for this test only."""
    import expert.segment_tangents as tangents
    from expert.exact_acceleration import exact_acceleration_jacobian

    monkeypatch.setattr(tangents, "_acceleration_jacobian", exact_acceleration_jacobian)


def test_the_exact_acceleration_jacobian_equals_richardson_differences(orbit):
    from expert.exact_acceleration import exact_acceleration_jacobian
    from fwuav_drake.dynamics import evaluate_acceleration
    from fwuav_drake.so3 import expm_so3

    m, pv = orbit.model(), orbit.scales
    s = unpack_state(orbit.X0[None])
    t = np.array([13 * orbit.period / orbit.steps_per_period])
    a0, J = exact_acceleration_jacobian(m, t, s.R, s.xdot, s.Omega, D0[None])

    def acc(z):
        X = np.concatenate([s.x[0], (s.R[0] @ expm_so3(z[0:3])).T.reshape(9), s.xdot[0] + z[3:6], s.Omega[0] + z[6:9]])
        return evaluate_acceleration(m, t, X[None], (D0 + z[9:15])[None])[0]

    np.testing.assert_allclose(a0[0], acc(np.zeros(15)), rtol=0, atol=1e-10 * np.max(np.abs(a0)))
    J_r = _richardson(acc, 15, np.concatenate([pv[3:12], np.full(6, 1e-2)]) * 1e-3)
    scale = np.max(np.abs(J[0]), axis=1, keepdims=True)
    assert np.max(np.abs(J_r - J[0]) / scale) < 1e-8


def test_the_period_map_is_exact_and_its_multiplier_is_the_floquet_one(orbit, jacobians):
    """The AutoDiffXd period (plant + schedule) in the orbit's own coordinates against Richardson
    differences in the same coordinates (1e-8 relative), and the 1.772-or-1.6886 question."""
    J = jacobians
    K = orbit.steps_per_period

    def end_errors(E: np.ndarray, U: np.ndarray) -> np.ndarray:
        X = np.array([state_from_normalised_error(orbit.X0, e, orbit.scales) for e in E])
        X_end = simulate_model(orbit.model(), X, periods=1, steps_per_period=K, slopes=U[:, None, :]).X[:, -1]
        return normalised_error(X_end, orbit.X0, orbit.scales)

    # steps well below the stations' lift switches (a straddled switch is an O(1e-6) jump)
    h = np.concatenate([np.full(12, 3e-4), np.full(60, 3e-4)])
    rows = []
    for scale in (1.0, 0.5):
        for j in range(72):
            for sign in (1.0, -1.0):
                v = np.zeros(72)
                v[j] = sign * scale * h[j]
                rows.append(v)
    V = np.array(rows)
    Eo = end_errors(V[:, :12], V[:, 12:]).reshape(2, 72, 2, 12)
    D = [(Eo[i, :, 0] - Eo[i, :, 1]).T / (2 * (1.0, 0.5)[i] * h) for i in (0, 1)]
    R = (4 * D[1] - D[0]) / 3
    A, B = R[:, :12], R[:, 12:]
    assert np.max(np.abs(A - J.A)) < 1e-8 * np.max(np.abs(J.A))  # 4.6e-10 measured
    assert np.max(np.abs(B - J.B)) < 1e-8 * np.max(np.abs(J.B))  # 3.8e-10 measured
    assert np.max(np.abs(J.residual)) < 1e-9  # the shipped orbit closes
    rho = np.abs(J.multipliers[0])
    assert rho == pytest.approx(1.6886, abs=1e-4)
    # the other chart: perturb_states(X0, e PV) is not the inverse of normalised_error ...
    Din = np.array([normalised_error(perturb_states(orbit.X0, (1e-6 * e * orbit.scales)[None])[0], orbit.X0,
                                     orbit.scales) / 1e-6 for e in np.eye(12)]).T
    assert np.max(np.abs(Din - np.eye(12))) == pytest.approx(0.17, abs=0.01)
    # ... and D_out alone (= A Din) has the wrong eigenvalues: the former 1.772
    assert np.max(np.abs(np.linalg.eigvals(J.A @ Din))) == pytest.approx(1.772, abs=2e-3)


def test_every_caller_of_the_period_map_jacobian_uses_the_one_home(orbit, jacobians, monkeypatch):
    import fwuav_drake.systems.period_map as home
    from learn.experts import period_map_jacobians as learn_jacobians

    calls = []
    monkeypatch.setattr(home, "period_map_jacobians", lambda *a, **k: calls.append(1) or jacobians)
    A, B = learn_jacobians(orbit)
    assert calls and A is jacobians.A and B is jacobians.B


def test_the_period_map_system_is_a_discrete_affine_system_for_lqr(orbit, jacobians):
    sys = period_map_system(orbit, jacobians=jacobians)
    assert sys.num_states() == 12 and sys.get_input_port(0).size() == 60 and sys.time_period() == orbit.period
    np.testing.assert_array_equal(sys.A(), jacobians.A)
    np.testing.assert_array_equal(sys.B(), jacobians.B)
    P = project_zero_sum(np.eye(60))  # slopes the evaluator would apply
    K, S = DiscreteTimeLinearQuadraticRegulator(sys.A(), sys.B() @ P + 0.0, np.eye(12), np.eye(60))
    closed = sys.A() - sys.B() @ P @ K
    assert np.max(np.abs(np.linalg.eigvals(closed))) < 1.0 < np.max(np.abs(np.linalg.eigvals(sys.A())))


def test_the_autodiff_closed_loop_is_the_chain_rule_of_the_period_map(orbit, jacobians):
    """A linear policy ``u = G e`` in the AutoDiffXd closed loop (plant, schedule, controller):
    one period's Jacobian ``A + B P G`` (``P`` the zero-sum projection the controller applies)."""
    rng = np.random.default_rng(5)
    G = 0.02 * rng.normal(size=(60, 12))
    cl = build_closed_loop(orbit=orbit, policy=lambda e: e @ G.T, clip_slopes=False, log=False)
    ad = cl.diagram.ToAutoDiffXd()
    plant = ad.GetSubsystemByName("plant")
    sim = Simulator_[AutoDiffXd](ad)
    ctx = sim.get_mutable_context()
    z = InitializeAutoDiff(np.zeros(12))[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        plant.GetMyMutableContextFromRoot(ctx).SetDiscreteState(0, state_from_normalised_error(orbit.X0, z, orbit.scales))
        sim.Initialize()
        sim.AdvanceTo(orbit.period)
        X = plant.GetMyContextFromRoot(ctx).get_discrete_state(0).CopyToVector()
        e = normalised_error(X, orbit.X0, orbit.scales)
    expected = jacobians.A + jacobians.B @ project_zero_sum(np.eye(60)) @ G
    np.testing.assert_allclose(ExtractGradient(e), expected, rtol=0, atol=1e-9 * np.max(np.abs(expected)))


def test_linearize_taylor_and_direct_transcription_run_on_the_plant(orbit):
    plant = FlappingWingPlant.from_orbit(orbit, steps_per_period=10)
    ctx = plant.CreateDefaultContext()
    plant.wing_deviation_input.FixValue(ctx, np.concatenate([D0, R0]))
    ports = dict(input_port_index=plant.wing_deviation_input.get_index(),
                 output_port_index=plant.state_output.get_index())
    taylor = FirstOrderTaylorApproximation(plant, ctx, **ports)
    # the plant has no equilibrium (it flaps): Linearize about the context's point without the check
    lin = Linearize(plant, ctx, **ports, equilibrium_check_tolerance=np.inf)
    assert lin.time_period() == plant.time_step and taylor.A().shape == (18, 18) and taylor.B().shape == (18, 12)
    np.testing.assert_array_equal(lin.A(), taylor.A())
    # against central differences of the double step on the raw 18-vector
    u = np.concatenate([D0, R0])
    def f(X, v):
        return crouch_grossman_step(plant.model, 0.0, X[None], plant.time_step, v[None, :6], v[None, 6:])[0]
    eps = 1e-6
    A = np.array([(f(orbit.X0 + eps * e, u) - f(orbit.X0 - eps * e, u)) / (2 * eps) for e in np.eye(18)]).T
    B = np.array([(f(orbit.X0, u + eps * e) - f(orbit.X0, u - eps * e)) / (2 * eps) for e in np.eye(12)]).T
    assert np.max(np.abs(A - taylor.A())) < 1e-6 * np.max(np.abs(A))
    assert np.max(np.abs(B - taylor.B())) < 1e-6 * np.max(np.abs(B))
    np.testing.assert_allclose(taylor.f0() + taylor.A() @ orbit.X0 + taylor.B() @ u, f(orbit.X0, u), atol=1e-12)

    # DirectTranscription: inputs fixed to zero, so the transcription's only solution is the
    # plant's own motion; SNOPT finds it from a perturbed guess
    N = 3
    plant.wing_deviation_input.FixValue(ctx, np.zeros(12))
    dt = DirectTranscription(plant, ctx, N, input_port_index=plant.wing_deviation_input.get_index())
    prog = dt.prog()
    prog.AddBoundingBoxConstraint(orbit.X0, orbit.X0, dt.initial_state())
    for k in range(N):
        prog.AddBoundingBoxConstraint(np.zeros(12), np.zeros(12), dt.input(k))
    nominal = simulate_model(plant.model, orbit.X0, periods=1, steps_per_period=10).X[:N]
    for k in range(N):
        prog.SetInitialGuess(dt.state(k), nominal[k] + 1e-4 * np.cos(np.arange(18) + k))
    options = SolverOptions()
    options.SetOption(SnoptSolver.id(), "Major iterations limit", 50)
    options.SetOption(SnoptSolver.id(), "Major feasibility tolerance", 1e-12)
    result = SnoptSolver().Solve(prog, None, options)
    assert result.is_success()
    X = np.array([result.GetSolution(dt.state(k)) for k in range(N)])
    np.testing.assert_allclose(X, nominal, rtol=0, atol=1e-10)


def test_the_equations_take_symbolic_expressions(orbit):
    """``symbolic.Expression`` through the same component core (not a system scalar, see
    ``docs/drake_systems.md``): the acceleration with a symbolic body rate, and the SO(3)
    exponential's small-angle switch (``where`` on a ``Formula``), evaluate to the doubles."""
    from pydrake.symbolic import Expression, Variable

    from fwuav_drake.dynamics import evaluate_dynamics

    w = [Variable(f"w{i}") for i in range(3)]
    X = orbit.X0.astype(object)
    X[15:18] = [Expression(v) for v in w]
    with np.errstate(invalid="ignore"):  # NumPy's object loops read stale FP flags after Drake's symbolic ops
        acc = evaluate_dynamics(orbit.model(), 0.003, X[None]).acceleration[0]
    env = {w[i]: orbit.X0[15 + i] for i in range(3)}
    value = np.array([a.Evaluate(env) if isinstance(a, Expression) else a for a in acc], dtype=float)
    expected = orbit.model().acceleration(0.003, orbit.X0)
    np.testing.assert_allclose(value, expected, rtol=0, atol=1e-12 * np.max(np.abs(expected)))
    for point in ([0.3, -0.2, 0.1], [1e-6, 0.0, 2e-6]):  # both branches of the small-angle switch
        with np.errstate(invalid="ignore"):
            E = expm_so3_components(*[Expression(v) for v in w])
        at = {w[i]: point[i] for i in range(3)}
        got = np.array([e.Evaluate(at) if isinstance(e, Expression) else e for e in E], dtype=float)
        np.testing.assert_allclose(got, expm_so3_components(*map(float, point)), rtol=0, atol=1e-15)


@pytest.mark.parametrize("acceleration_jacobian", ["differences", "exact"])
def test_the_period_map_equals_the_supplied_tangents_chained_over_a_period(orbit, jacobians, acceleration_jacobian,
                                                                         monkeypatch):
    """The MPC's tangent propagation (``expert.segment_tangents``) carried through the ten segments
    of a period from the inverse chart's start tangent, and measured by the end's normalised error:
    the AutoDiffXd Jacobians to the tangents' own accuracy with their default difference Jacobian
    of the acceleration (2.2e-7 for A, 3.1e-7 for B measured), and to 1e-8 with the exact one."""
    if acceleration_jacobian == "exact":
        _use_exact_acceleration_jacobian(monkeypatch)
    from expert.segment_tangents import ACCELERATION_STEP, propagate_segment_tangents
    from fwuav_drake.so3 import hat
    from fwuav_drake.state import pack_state

    m, K, pv = orbit.model(), orbit.steps_per_period, orbit.scales
    h, per = orbit.period / K, K // 10
    s = unpack_state(orbit.X0[None])
    # d state / d e at e = 0 of state_from_normalised_error: PV, and Omega = E^T Omega0 + ... adds hat(Omega0)
    T = np.zeros((1, 12, 72))
    for b in range(4):
        T[0, 3 * b:3 * b + 3, 3 * b:3 * b + 3] = np.diag(pv[3 * b:3 * b + 3])
    T[0, 9:12, 3:6] = hat(s.Omega[0]) @ np.diag(pv[3:6])
    Td = np.zeros((1, 6, 72))
    x, R, v, w = s.x, s.R, s.xdot, s.Omega
    acc_steps = ACCELERATION_STEP * np.concatenate([pv[3:12], np.ones(6)])
    with np.errstate(all="ignore"):
        for seg in range(10):
            Tr = np.zeros((1, 6, 72))
            Tr[0, :, 12 + 6 * seg:18 + 6 * seg] = np.eye(6)
            x, R, v, w, T, _, _ = propagate_segment_tangents(
                m, np.array([seg * per * h]), x, R, v, w, np.zeros((1, 6)), np.zeros((1, 6)), T, Td, Tr, dt=h,
                steps=per, ref_x=np.zeros((1, per, 3)), acc_steps=acc_steps)
            Td = Td + per * h * Tr
        z = InitializeAutoDiff(np.zeros(12))[:, 0]  # d e_end / d (chart at the end state)
        e = normalised_error(_chart(pack_state(x, R, v, w)[0], z), orbit.X0, orbit.scales)
    J = ExtractGradient(e) @ T[0]
    tol = 1e-8 if acceleration_jacobian == "exact" else 2e-6
    assert np.max(np.abs(J[:, :12] - jacobians.A)) < tol * np.max(np.abs(jacobians.A))
    assert np.max(np.abs(J[:, 12:] - jacobians.B)) < tol * np.max(np.abs(jacobians.B))


def test_the_autodiff_controller_refuses_what_has_no_derivative_in_one_line(orbit):
    def decide(policy, **options):
        c = PeriodicPolicyController.from_orbit(orbit, policy=policy, **options).ToAutoDiffXd()
        ctx = c.CreateDefaultContext()
        c.state_input.FixValue(ctx, InitializeAutoDiff(orbit.X0)[:, 0])
        return c.DoCalcPolicyDecision(ctx, c.CreateDefaultContext().get_mutable_state())

    floats_only = lambda e: np.asarray(e, dtype=float) @ np.zeros((12, 60))  # noqa: E731 (like a torch network)
    with pytest.raises(ValueError, match="does not take AutoDiffXd inputs at period 0"):
        decide(floats_only)
    with pytest.raises(ValueError, match="without measurement noise"):
        decide(lambda e: e @ np.zeros((12, 60)), noise="radial", rng=1)
    with pytest.raises(ValueError, match="reach the bound"):
        decide(lambda e: e @ np.zeros((12, 60)) + np.tile(np.r_[np.full(6, 100.0), np.full(6, -100.0)], 5))
    decide(lambda e: e @ np.zeros((12, 60)))  # a NumPy policy of the errors converts
