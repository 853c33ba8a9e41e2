"""Independent oracle: the thorax acceleration from a Drake ``MultibodyPlant``.

The plant (``tests/_multibody_oracle.py``) has a floating thorax and ball-jointed appendages with
the morphology's masses, offsets and inertias, the appendage motion prescribed by
``fwuav_drake.kinematics`` and the core's wing aerodynamic loads applied. Only the prescribed
kinematics and the aerodynamic loads are taken from the core; the mechanics are Drake's.

Findings (see ``docs/oracle_and_orthogonality.md``):

* The oracle reproduces an analytic composite rigid body (wings frozen) to round-off and, with
  moving appendages and no external loads, integrates to the prescribed joint attitudes while
  conserving momentum.
* The published reduced equations of ``model.md`` section 6 (the ``reference`` variant, which
  reproduces the reference data) do **not** agree with Newton-Euler multibody mechanics. They
  equal, to round-off, a multibody in which the reaction of each appendage's joint torque is
  applied to the thorax twice (the ``C`` matrix adds ``Q_i`` times each appendage's equation to
  the thorax's angular equation, which already contains it); the same defect shows as angular
  momentum that is not conserved in vacuum. Those tests pin what the ``reference`` variant computes.
* The ``consistent`` variant uses the free-part Euler-Lagrange rows (``mechanics ==
  "multibody"``) and must agree with the physical multibody to 1e-9 (the issue's "must show")
  and conserve angular momentum.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fwuav_drake.kinematics import abdomen_motion, wing_motion
from fwuav_drake.so3 import expm_so3, hat

from _multibody_oracle import AppendageMotion, MultibodyOracle

pytest.importorskip("pydrake")

N_STATES = 24
RTOL = 1e-9
REFERENCE_CASES = [("reference", "oscillating"), ("reference", "absent"), ("reference", "fixed")]
CONSISTENT_CASES = [("consistent", "oscillating"), ("consistent", "absent"), ("consistent", "fixed")]


def _model(reference_orbit, variant: str, abdomen: str):
    # morphology=None: the variant's own (stored for reference, derived for consistent)
    return reference_orbit.model().replace(variant=variant, abdomen=abdomen, morphology=None)


def _random_states(rng: np.random.Generator, model, n: int):
    """Random thorax states, times over one period and wing deviations (hover-sized magnitudes)."""
    t = rng.uniform(0.0, model.period, n)
    R = expm_so3(rng.uniform(-np.pi, np.pi, (n, 3)))
    x = rng.normal(0.0, 1e-2, (n, 3))
    xdot = rng.normal(0.0, 0.5, (n, 3))
    Omega = rng.normal(0.0, 5.0, (n, 3))
    delta = rng.uniform(-0.1, 0.1, (n, 6))
    X = np.concatenate([x, R.swapaxes(1, 2).reshape(n, 9), xdot, Omega], 1)  # vec(R) column-major
    return t, X, delta


def _prescribed_motion(model, t: float, delta: np.ndarray) -> list[AppendageMotion]:
    """Appendage motion straight from the kinematics module (not from the dynamics code path)."""
    k_right, k_left = model.kinematics.deviated(delta)
    out = [wing_motion(k_right, t, "right"), wing_motion(k_left, t, "left")]
    if model.abdomen != "absent":
        out.append(abdomen_motion(model.kinematics, t, fixed=model.abdomen == "fixed"))
    return [AppendageMotion(np.asarray(m.Q), np.asarray(m.W), np.asarray(m.W_dot)) for m in out]


def _compare(model, *, applied: str, reaction_factor: float, seed: int = 7) -> np.ndarray:
    """Per state: max over components of |a_core - a_drake| / (group's largest |a_core|)."""
    rng = np.random.default_rng(seed)
    t, X, delta = _random_states(rng, model, N_STATES)
    core = model.terms(t, X, delta)
    oracle = MultibodyOracle(morphology=model.morphology, with_abdomen=model.abdomen != "absent")
    errors = []
    for b in range(N_STATES):
        R = X[b, 3:12].reshape(3, 3).T
        motions = _prescribed_motion(model, t[b], delta[b])
        oracle.set_state(R, X[b, :3], X[b, 12:15], X[b, 15:18], motions)
        tau = oracle.wing_loads([core.F_R[b], core.F_L[b]], [core.M_R[b], core.M_L[b]], applied=applied)
        acc = oracle.solve(motions, tau, reaction_factor=reaction_factor).acceleration
        a = core.acceleration[b]
        scale = np.repeat([np.abs(a[:3]).max(), np.abs(a[3:]).max()], 3)
        errors.append(np.max(np.abs(acc - a) / scale))
    return np.array(errors)


def test_prescribed_kinematics_are_the_cores(reference_orbit):
    """The oracle's prescribed motion is the one the core uses (same module, same deviations)."""
    model = _model(reference_orbit, "consistent", "oscillating")
    t, X, delta = _random_states(np.random.default_rng(3), model, 4)
    core = model.terms(t, X, delta)
    for b in range(4):
        for i, mo in enumerate(_prescribed_motion(model, t[b], delta[b])):
            np.testing.assert_allclose(mo.Q, core.Q[i, b], rtol=0, atol=1e-15)
            np.testing.assert_allclose(mo.W_dot, core.W_dot[i, b], rtol=1e-14, atol=1e-12)


@pytest.mark.parametrize("abdomen", ["oscillating", "absent"])
def test_oracle_matches_composite_rigid_body(reference_orbit, abdomen):
    """Frozen appendages and no air loads: the plant is one rigid body; compare with Newton-Euler
    about the thorax origin for the composite body (mass, first moment, inertia summed by hand)."""
    model = _model(reference_orbit, "consistent", abdomen)
    morph = model.morphology
    kin = model.kinematics.replace(phi_m=0.0, theta_m=0.0, psi_m=0.0, theta_A_m=0.0,
                                   phi_0=0.3, theta_0=0.4, psi_0=0.2, theta_A_0=0.25)  # fmt: skip
    motions = _prescribed_motion(model.replace(kinematics=kin), 0.013, np.zeros(6))
    assert all(np.all(mo.W == 0) and np.all(mo.W_dot == 0) for mo in motions)
    rng = np.random.default_rng(11)
    R, xdot, Omega = expm_so3(rng.normal(size=3)), rng.normal(size=3), rng.normal(0, 5, 3)

    names = ["R", "L"] + (["A"] if abdomen != "absent" else [])
    m, first, I_O = morph.m_B, np.zeros(3), np.array(morph.J_B, dtype=float)
    for k, mo in zip(names, motions):
        m_i, mu, nu, J = (np.asarray(getattr(morph, f"{p}_{k}"), dtype=float) for p in ("m", "mu", "nu", "J"))
        q = mo.Q @ nu
        J_c = mo.Q @ J @ mo.Q.T - m_i * (q @ q * np.eye(3) - np.outer(q, q))  # about the appendage CoM
        p = mu + q
        m, first = m + m_i, first + m_i * p
        I_O = I_O + J_c + m_i * (p @ p * np.eye(3) - np.outer(p, p))
    g_B = R.T @ np.array([0.0, 0.0, morph.g])
    # body frame: m (a + alpha x c + w x (w x c)) = m g ;  I_O alpha + w x I_O w + m c x a = m c x g
    A = np.block([[m * np.eye(3), -hat(first)], [hat(first), I_O]])
    rhs = np.concatenate([m * g_B - np.cross(Omega, np.cross(Omega, first)),
                          np.cross(first, g_B) - np.cross(Omega, I_O @ Omega)])  # fmt: skip
    z = np.linalg.solve(A, rhs)
    expected = np.concatenate([R @ z[:3], z[3:]])

    oracle = MultibodyOracle(morphology=morph, with_abdomen=abdomen != "absent")
    oracle.set_state(R, np.zeros(3), xdot, Omega, motions)
    acc = oracle.solve(motions, np.zeros(oracle.nv)).acceleration
    np.testing.assert_allclose(acc, expected, rtol=1e-12, atol=1e-12 * np.abs(expected).max())


def _vacuum_model(reference_orbit, variant: str = "consistent"):
    """No air loads (the morphology needs rho > 0, so 1e-300) and no gravity: only internal forces."""
    model = _model(reference_orbit, variant, "oscillating")
    return model.replace(morphology=dataclasses.replace(model.morphology, rho=1e-300, g=0.0))


def _angular_momentum_about_com(oracle: MultibodyOracle) -> np.ndarray:
    plant, ctx = oracle.plant, oracle.context
    return plant.CalcSpatialMomentumInWorldAboutPoint(ctx, plant.CalcCenterOfMassPositionInWorld(ctx)).rotational()


def test_oracle_follows_the_prescribed_joints_and_conserves_momentum(reference_orbit):
    """Drake's full generalized state, integrated with vdot from the oracle (scipy DOP853), keeps
    each appendage on its prescribed attitude Q(t) and, with no external loads, conserves the
    system's linear and angular momentum. This checks the acceleration constraint with moving wings."""
    from scipy.integrate import solve_ivp

    model = _vacuum_model(reference_orbit)
    oracle = MultibodyOracle(morphology=model.morphology, with_abdomen=True)
    plant, ctx = oracle.plant, oracle.context
    X0 = np.asarray(reference_orbit.X0, dtype=float)
    oracle.set_state(X0[3:12].reshape(3, 3).T, X0[:3], X0[12:15], X0[15:18], _prescribed_motion(model, 0.0, np.zeros(6)))
    nq, quat = plant.num_positions(), slice(oracle.floating.position_start(), oracle.floating.position_start() + 4)
    zero = np.zeros(oracle.nv)

    def set_y(y):
        q = y[:nq].copy()
        q[quat] /= np.linalg.norm(q[quat])
        plant.SetPositions(ctx, q)
        plant.SetVelocities(ctx, y[nq:])

    def rhs(t, y):
        set_y(y)
        vdot = oracle.solve(_prescribed_motion(model, t, np.zeros(6)), zero).vdot
        return np.concatenate([plant.MapVelocityToQDot(ctx, y[nq:]), vdot])

    y0 = np.concatenate([plant.GetPositions(ctx), plant.GetVelocities(ctx)])
    L0 = _angular_momentum_about_com(oracle)
    p0 = plant.CalcSpatialMomentumInWorldAboutPoint(ctx, np.zeros(3)).translational()
    t_eval = np.linspace(0.0, 0.3 * model.period, 7)
    sol = solve_ivp(rhs, (0.0, t_eval[-1]), y0, method="DOP853", t_eval=t_eval, rtol=1e-11, atol=1e-13)
    assert sol.success, sol.message
    for t, y in zip(sol.t, sol.y.T):
        set_y(y)
        R_WB = plant.EvalBodyPoseInWorld(ctx, oracle.thorax).rotation().matrix()
        for body, mo in zip(oracle.bodies, _prescribed_motion(model, t, np.zeros(6))):
            Q = R_WB.T @ plant.EvalBodyPoseInWorld(ctx, body).rotation().matrix()
            assert np.abs(Q - mo.Q).max() < 1e-8
        assert np.abs(_angular_momentum_about_com(oracle) - L0).max() < 1e-8 * np.abs(L0).max()
        p = plant.CalcSpatialMomentumInWorldAboutPoint(ctx, np.zeros(3)).translational()
        assert np.abs(p - p0).max() < 1e-8 * np.abs(p0).max()


@pytest.mark.parametrize("variant", ["consistent", "reference"])
def test_core_conserves_angular_momentum_without_external_loads(reference_orbit, variant):
    """Conservation law on the core: no air, no gravity, the wings and abdomen flapping. The
    system's angular momentum about its centre of mass (computed by Drake from the core's states)
    must stay constant up to the CG4 error (about 1e-5 relative per period at 100 steps) with the
    multibody mechanics; the published equations (``reference``) change it by O(1)."""
    from fwuav_drake.integrators import simulate_model

    model = _vacuum_model(reference_orbit, variant)
    traj = simulate_model(model, reference_orbit.X0, periods=1, steps_per_period=100, record_every=10)
    oracle = MultibodyOracle(morphology=model.morphology, with_abdomen=True)
    L = []
    for t, X in zip(traj.t, traj.X):
        oracle.set_state(X[3:12].reshape(3, 3).T, X[:3], X[12:15], X[15:18], _prescribed_motion(model, t, np.zeros(6)))
        L.append(_angular_momentum_about_com(oracle))
    L = np.array(L)
    drift = np.abs(L - L[0]).max() / np.abs(L[0]).max()
    if variant == "consistent":
        assert drift <= 1e-3
    else:
        assert drift > 0.1, f"published equations unexpectedly conserve angular momentum ({drift:.2e})"


@pytest.mark.parametrize("variant,abdomen", CONSISTENT_CASES)
def test_reduced_equations_match_multibody_oracle(reference_orbit, variant, abdomen):
    """Issue 2 'must show': core (xddot, Omegadot) == Drake multibody with prescribed joints, 1e-9
    (the ``consistent`` variant, whose mechanics are the multibody's).

    Physical loading: the wing air loads are a spatial force on the wing about its joint, and the
    joint torques obey Newton's third law."""
    model = _model(reference_orbit, variant, abdomen)
    errors = _compare(model, applied="spatial", reaction_factor=1.0)
    assert errors.max() <= RTOL, f"max relative disagreement {errors.max():.3e}"


@pytest.mark.parametrize("variant,abdomen", REFERENCE_CASES)
def test_reduced_equations_equal_multibody_with_doubled_joint_reaction(reference_orbit, variant, abdomen):
    """What the ``reference`` variant computes, pinned by the oracle: the multibody in which the wing loads are the
    generalized force ``f_a`` of ``model.md`` (force at the wing joint, ``M_i`` as a joint moment)
    and each joint torque ``tau_i`` acts on its appendage with the reaction ``-2 Q_i tau_i`` on
    the thorax."""
    model = _model(reference_orbit, variant, abdomen)
    errors = _compare(model, applied="joint_moment", reaction_factor=2.0)
    assert errors.max() <= RTOL, f"max relative disagreement {errors.max():.3e}"


def test_physical_disagreement_is_not_round_off(reference_orbit):
    """Guards the finding: with Newton's third law the disagreement is large in both load models."""
    model = _model(reference_orbit, "reference", "oscillating")
    for applied in ("joint_moment", "spatial"):
        assert np.median(_compare(model, applied=applied, reaction_factor=1.0)) > 1e-2

