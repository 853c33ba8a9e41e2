"""Right-hand side: batching, variants, abdomen modes, wind and bad input."""
from __future__ import annotations

import os

import numpy as np
import pytest

from fwuav_drake import FlappingWingModel
from fwuav_drake.tracking import perturb_states, sample_unit_blocks


@pytest.fixture(scope="module")
def states(reference_orbit):
    rng = np.random.default_rng(7)
    X = perturb_states(reference_orbit.X0, 3 * reference_orbit.scales * sample_unit_blocks(rng, 16))
    t = rng.uniform(0, reference_orbit.period, 16)
    d = rng.uniform(-0.05, 0.05, (16, 6))
    return X, t, d


@pytest.mark.parametrize("variant", ["reference", "consistent"])
@pytest.mark.parametrize("abdomen", ["oscillating", "fixed", "absent"])
def test_batch_equals_single_evaluations(reference_orbit, states, variant, abdomen):
    model = reference_orbit.model(variant=variant, morphology=None, abdomen=abdomen)
    X, t, d = states
    batch = model.acceleration(t, X, d)
    single = np.stack([model.acceleration(t[i], X[i], d[i]) for i in range(len(X))])
    scale = np.abs(single).max(0)
    assert np.all(np.abs(batch - single) <= 1e-14 * scale)


def test_per_element_kinematics_parameters(reference_orbit, states):
    """Parameters may differ per batch element: same as evaluating each with its own model."""
    X, t, _ = states
    f = reference_orbit.frequency * np.linspace(0.95, 1.05, len(X))
    kin = reference_orbit.kinematics.replace(f=f)
    batch = reference_orbit.model(kinematics=kin).acceleration(t, X)
    for i in (0, 7, 15):
        one = reference_orbit.model(kinematics=reference_orbit.kinematics.replace(f=f[i])).acceleration(t[i], X[i])
        np.testing.assert_allclose(batch[i], one, rtol=1e-13, atol=1e-12)


def test_variants_differ(reference_orbit, states):
    X, t, _ = states
    a = reference_orbit.model().acceleration(t, X)
    b = reference_orbit.model(variant="consistent", morphology=reference_orbit.morphology).acceleration(t, X)
    assert np.max(np.abs(a - b)) > 1e-3 * np.max(np.abs(a))


def test_uniform_wind_equals_moving_body(reference_orbit, states):
    """A constant wind w is the same as the body moving with xdot - w in still air."""
    X, t, _ = states
    w = np.array([0.3, -0.1, 0.2])
    windy = reference_orbit.model(wind=w).acceleration(t, X)
    X2 = X.copy()
    X2[:, 12:15] -= w
    still = reference_orbit.model().acceleration(t, X2)
    np.testing.assert_allclose(windy, still, rtol=1e-13, atol=1e-12 * np.abs(still).max())
    gusty = reference_orbit.model(wind=lambda tt: np.outer(np.ones_like(tt), w)).acceleration(t, X)
    np.testing.assert_allclose(gusty, windy, rtol=0, atol=0)


def test_zero_velocity_state_is_finite(reference_orbit):
    X = reference_orbit.X0.copy()
    X[12:] = 0
    assert np.all(np.isfinite(reference_orbit.model().acceleration(0.0, X)))


def test_free_fall_without_wings_motion_is_gravity(reference_orbit):
    """Frozen wings (zero amplitudes, at rest) and no air velocity: pure free fall g e3."""
    kin = reference_orbit.kinematics.replace(phi_m=0.0, theta_m=0.0, psi_m=0.0, theta_A_m=0.0)
    model = reference_orbit.model(kinematics=kin)
    X = reference_orbit.X0.copy()
    X[12:] = 0
    acc = model.acceleration(0.3, X)
    np.testing.assert_allclose(acc[0:3], [0, 0, 9.81], atol=1e-12)
    np.testing.assert_allclose(acc[3:6], 0, atol=1e-9)


class TestBadInput:
    def test_nan_state(self, reference_model, reference_orbit):
        X = reference_orbit.X0.copy()
        X[13] = np.nan
        with pytest.raises(ValueError, match="not finite"):
            reference_model.acceleration(0.0, X)

    def test_not_a_rotation(self, reference_model, reference_orbit):
        X = reference_orbit.X0.copy()
        X[3] += 1e-4
        with pytest.raises(ValueError, match="not a rotation"):
            reference_model.acceleration(0.0, X)

    def test_reflection(self, reference_model, reference_orbit):
        X = reference_orbit.X0.copy()
        X[3:6] *= -1
        with pytest.raises(ValueError, match="reflection"):
            reference_model.acceleration(0.0, X)

    @pytest.mark.parametrize("shape", [(17,), (2, 19), (2, 3, 18)])
    def test_wrong_shapes(self, reference_model, shape):
        with pytest.raises(ValueError, match="shape"):
            reference_model.acceleration(0.0, np.zeros(shape))

    def test_wrong_deviation_shape(self, reference_model, reference_orbit):
        with pytest.raises(ValueError, match="wing deviation"):
            reference_model.acceleration(0.0, reference_orbit.X0, np.zeros(4))

    def test_unknown_variant_and_abdomen(self, reference_orbit):
        with pytest.raises(ValueError, match="unknown model variant"):
            FlappingWingModel(kinematics=reference_orbit.kinematics, variant="exact")
        with pytest.raises(ValueError, match="unknown abdomen mode"):
            FlappingWingModel(kinematics=reference_orbit.kinematics, abdomen="wagging")


def test_both_transcendental_backends_give_the_same_batched_dynamics():
    """FWUAV_TRANSCENDENTALS=torch (default) and =numpy differ only in the last bit of sin/cos:
    one CG4 period of a batch of perturbed hover states agrees to 1e-12 relative."""
    import json
    import subprocess
    import sys

    code = (
        "import json, numpy as np; from fwuav_drake import _fast_ops; from fwuav_drake.orbit import default_orbit; "
        "from fwuav_drake.integrators import simulate_model; o = default_orbit('reference'); "
        "rng = np.random.default_rng(4); X = np.repeat(o.X0[None], 300, 0); X[:, 12:18] += 0.05 * rng.standard_normal((300, 6)); "
        "t = simulate_model(o.model(), X, periods=1, steps_per_period=100); "
        "print(json.dumps({'backend': _fast_ops.TRANSCENDENTALS, 'X': t.X[:, -1].tolist()}))"
    )
    out = {}
    for backend in ("torch", "numpy"):
        env = dict(os.environ, FWUAV_TRANSCENDENTALS=backend, FWUAV_BACKEND="numpy")  # the NumPy backend's sin/cos
        res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stderr[-2000:]
        d = json.loads(res.stdout.strip().splitlines()[-1])
        assert d["backend"] == backend
        out[backend] = np.array(d["X"])
    scale = np.max(np.abs(out["numpy"]), axis=0)
    assert np.max(np.abs(out["torch"] - out["numpy"]) / scale) < 1e-12
    assert np.any(out["torch"] != out["numpy"])  # really two libraries, not one
