"""Wing kinematics: analytic derivatives against finite differences; deviations; bad input."""
from __future__ import annotations

import numpy as np
import pytest

from fwuav_drake.kinematics import WingKinematics, abdomen_motion, wing_angles, wing_motion
from fwuav_drake.so3 import vee


@pytest.fixture(scope="module")
def kin(reference_orbit) -> WingKinematics:
    return reference_orbit.kinematics


def central(f, t, h):
    return (f(t + h) - f(t - h)) / (2 * h)


def test_angle_derivatives_match_finite_differences(kin):
    t = np.linspace(0, kin.period, 37)
    h = 1e-6 * kin.period
    a = wing_angles(kin, t)
    d1 = central(lambda s: wing_angles(kin, s).E, t, h)
    d2 = central(lambda s: wing_angles(kin, s).E_dot, t, h)
    np.testing.assert_allclose(a.E_dot, d1, atol=1e-6 * np.abs(a.E_dot).max())
    np.testing.assert_allclose(a.E_ddot, d2, atol=1e-6 * np.abs(a.E_ddot).max())


@pytest.mark.parametrize("side", ["right", "left"])
def test_angular_velocity_is_the_attitude_rate(kin, side):
    """``Q^T dQ/dt = hat(W)`` and ``dW/dt = W_dot``, checked by central differences."""
    t = np.linspace(0.01, 0.99, 23) * kin.period
    h = 1e-6 * kin.period
    m = wing_motion(kin, t, side)
    Qdot = central(lambda s: wing_motion(kin, s, side).Q, t, h)
    W_fd = vee(np.swapaxes(m.Q, -1, -2) @ Qdot)
    np.testing.assert_allclose(m.W, W_fd, atol=1e-7 * np.abs(m.W).max())
    Wd_fd = central(lambda s: wing_motion(kin, s, side).W, t, h)
    np.testing.assert_allclose(m.W_dot, Wd_fd, atol=1e-6 * np.abs(m.W_dot).max())


def test_abdomen_rates(kin):
    t = np.linspace(0, kin.period, 11)
    h = 1e-6 * kin.period
    a = abdomen_motion(kin, t)
    np.testing.assert_allclose(a.W[:, 1], central(lambda s: abdomen_motion(kin, s).theta, t, h), rtol=1e-6, atol=1e-6)
    fixed = abdomen_motion(kin, t, fixed=True)
    np.testing.assert_allclose(fixed.theta, kin.theta_A_0)
    assert not np.any(fixed.W)


def test_deviation_mapping(kin):
    d = np.array([0.01, 0.02, 0.003, -0.04, 0.005, 0.006])
    r, l = kin.deviated(d)
    assert r.phi_m == pytest.approx(kin.phi_m + 0.013) and l.phi_m == pytest.approx(kin.phi_m + 0.007)
    assert r.theta_0 == pytest.approx(kin.theta_0 + 0.025) and l.theta_0 == pytest.approx(kin.theta_0 + 0.015)
    assert r.phi_0 == pytest.approx(kin.phi_0 - 0.04) and l.phi_0 == pytest.approx(kin.phi_0 - 0.04)
    assert r.psi_m == pytest.approx(kin.psi_m + 0.006) and l.psi_m == pytest.approx(kin.psi_m - 0.006)
    assert r.psi_0 == kin.psi_0 and r.beta == kin.beta


def test_wings_are_mirror_images_without_deviation(kin):
    t = np.linspace(0, kin.period, 9)
    R, L = wing_motion(kin, t, "right"), wing_motion(kin, t, "left")
    M = np.diag([1.0, -1.0, 1.0])  # reflection through the body x-z plane
    np.testing.assert_allclose(M @ R.Q @ M, L.Q, atol=1e-15)


@pytest.mark.parametrize(
    "change,match",
    [({"phi_K": 1.0}, "phi_K must lie in"), ({"phi_K": 0.0}, "phi_K must lie in"),
     ({"theta_C": -1.0}, "theta_C must be positive"), ({"f": 0.0}, "frequency"),
     ({"beta": np.nan}, "beta is not finite")],
)  # fmt: skip
def test_impossible_parameters_are_refused(kin, change, match):
    with pytest.raises(ValueError, match=match):
        kin.replace(**change)


def test_wrong_deviation_shape(kin):
    with pytest.raises(ValueError, match="6 channels"):
        kin.deviated(np.zeros(5))
