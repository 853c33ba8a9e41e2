"""The compiled backend's whole-run CG4 integration against its own step (bit for bit) and the NumPy backend."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("numba")

from fwuav_drake import compiled_integration  # noqa: E402
from fwuav_drake.backends import use_backend  # noqa: E402
from fwuav_drake.integrators import CG4_A, CG4_B, CG4_C, crouch_grossman_step, integrate  # noqa: E402
from fwuav_drake.orbit import default_orbit  # noqa: E402

TABLEAU = (CG4_A, CG4_B, CG4_C)


def _stepwise(model, t0, X, h, n, delta, rate, every):
    """The records of ``n`` single compiled steps, as ``integrate`` took them before the whole-run call."""
    B, recs = X.shape[0], []
    for k in range(n):
        d = None if delta is None else np.broadcast_to(delta[k], (B, 6))
        r = None if rate is None else np.broadcast_to(rate[k], (B, 6))
        X = compiled_integration.cg4_step(model, t0 + k * h, X, h, d, r, TABLEAU)
        if (k + 1) % every == 0 or k + 1 == n:
            recs.append(X)
    return np.stack(recs, 1)


def _inputs(orbit, B, n, seed=5):
    rng = np.random.default_rng(seed)
    X = np.repeat(orbit.X0[None], B, 0)
    X[:, 12:18] += rng.normal(0.0, 0.05, (B, 6))
    return X, rng.uniform(-0.05, 0.05, (n, B, 6)), rng.normal(0.0, 0.5, (n, B, 6))


@pytest.mark.parametrize("variant", ["reference", "consistent"])
@pytest.mark.parametrize("B", [1, 300])  # 300: the threaded path
def test_whole_run_equals_step_by_step_bit_for_bit(variant, B):
    orbit = default_orbit(variant)
    model = orbit.model()
    n, every = 13, 5  # the last record is a partial stride
    h = orbit.period / 100
    X, d, r = _inputs(orbit, B, n)
    for delta, rate in ((None, None), (d, r), (d[:, 0], r[:, 0])):
        want = _stepwise(model, 0.37, X, h, n, delta, rate, every)
        got = compiled_integration.cg4_trajectory(model, 0.37, X, h, n, delta, rate, TABLEAU, every)
        np.testing.assert_array_equal(got, want)
        traj = integrate(model, X, h=h, n_steps=n, t0=0.37, delta=delta, delta_rate=rate, record_every=every,
                         validate=False)
        np.testing.assert_array_equal(traj.X[:, 1:], want)
        np.testing.assert_array_equal(traj.X[:, 0], X)
        assert np.allclose(traj.t, 0.37 + h * np.array([0, 5, 10, 13]), rtol=0, atol=1e-15)


def test_per_state_kinematics_and_numpy_backend():
    """Per-state kinematics (no shared time table) and the NumPy backend's integrate, to round-off."""
    orbit = default_orbit("reference")
    B, n = 6, 10
    X, d, r = _inputs(orbit, B, n)
    model = orbit.model().replace(kinematics=orbit.kinematics.replace(f=orbit.kinematics.f * np.linspace(0.97, 1.03, B)))
    h = orbit.period / 100
    got = compiled_integration.cg4_trajectory(model, 0.1, X, h, n, d, r, TABLEAU, n)
    np.testing.assert_array_equal(got, _stepwise(model, 0.1, X, h, n, d, r, n))
    ref = X
    with use_backend("numpy"):
        for k in range(n):
            ref = crouch_grossman_step(model, 0.1 + k * h, ref, h, d[k], r[k])
    for g in (slice(0, 3), slice(3, 12), slice(12, 15), slice(15, 18)):
        assert np.abs(got[:, 0, g] - ref[:, g]).max() <= 1e-12 * np.abs(ref[:, g]).max()


def test_callable_wind_steps_one_call_per_step():
    orbit = default_orbit("reference")
    model = orbit.model(wind=lambda t: np.stack([0.2 * np.sin(30 * t), 0 * t, 0 * t], -1))
    assert not compiled_integration.trajectory_supported(model)
    with pytest.raises(ValueError, match="callable"):
        compiled_integration.cg4_trajectory(model, 0.0, orbit.X0[None], 1e-4, 2, None, None, TABLEAU, 1)
    X, _, _ = _inputs(orbit, 3, 4)
    with use_backend("numpy"):
        ref = integrate(model, X, h=1e-4, n_steps=4, validate=False).X
    got = integrate(model, X, h=1e-4, n_steps=4, validate=False).X
    assert np.abs(got - ref).max() <= 1e-12 * np.abs(ref).max()


def test_bad_per_step_shapes_are_one_clear_error():
    orbit = default_orbit("reference")
    X = np.repeat(orbit.X0[None], 2, 0)
    with pytest.raises(ValueError, match=r"delta must have shape \(3, 6\) or \(3, 2, 6\)"):
        compiled_integration.cg4_trajectory(orbit.model(), 0.0, X, 1e-4, 3, np.zeros((2, 6)), None, TABLEAU, 1)
    with pytest.raises(ValueError, match="must be positive"):
        compiled_integration.cg4_trajectory(orbit.model(), 0.0, X, 1e-4, 3, None, None, TABLEAU, 0)
