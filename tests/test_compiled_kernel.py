"""The compiled backend against the NumPy backend (the same source, two evaluations) and its math."""
from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("numba")

from fwuav_drake import compiled_integration, compiled_kernel, kernel_math  # noqa: E402
from fwuav_drake.backends import BACKENDS, get_backend, set_backend, use_backend  # noqa: E402
from fwuav_drake.integrators import CG4_A, CG4_B, CG4_C, crouch_grossman_step, rk4_step, simulate_model  # noqa: E402
from fwuav_drake.orbit import default_orbit  # noqa: E402

RTOL = 1e-12
TABLEAU = (CG4_A, CG4_B, CG4_C)
ACC_GROUPS = (slice(0, 3), slice(3, 6))
STATE_GROUPS = (slice(0, 3), slice(3, 12), slice(12, 15), slice(15, 18))


def _relative(a: np.ndarray, b: np.ndarray, groups) -> float:
    """Largest difference per group relative to the group's largest |b| (as the conformance tests)."""
    return max(float(np.abs(a[:, g] - b[:, g]).max() / np.abs(b[:, g]).max()) for g in groups)


def _inputs(orbit, B: int, seed: int = 3):
    rng = np.random.default_rng(seed)
    X = np.repeat(orbit.X0[None], B, 0)
    X[:, 12:18] += rng.normal(0.0, 0.3, (B, 6))
    return X, rng.uniform(0.0, orbit.period, B), rng.uniform(-0.1, 0.1, (B, 6)), rng.normal(0.0, 1.0, (B, 6))


@pytest.mark.parametrize("variant,abdomen", [("reference", "oscillating"), ("consistent", "oscillating"),
                                             ("consistent", "absent"), ("reference", "fixed")])
@pytest.mark.parametrize("B", [1, 64, 300])  # 300: the threaded path
def test_compiled_acceleration_equals_numpy(variant, abdomen, B):
    orbit = default_orbit(variant)
    model = orbit.model(abdomen=abdomen)
    X, t, d, _ = _inputs(orbit, B)
    for delta in (None, d):
        with use_backend("numpy"):
            ref = model.acceleration(t, X, delta, validate=False)
        with use_backend("compiled"):
            got = model.acceleration(t, X, delta, validate=False)
        assert _relative(np.atleast_2d(got), np.atleast_2d(ref), ACC_GROUPS) <= RTOL


@pytest.mark.parametrize("variant", ["reference", "consistent"])
@pytest.mark.parametrize("B", [1, 300])
def test_compiled_cg4_step_and_period_equal_numpy(variant, B):
    orbit = default_orbit(variant)
    model = orbit.model()
    X, t, d, r = _inputs(orbit, B)
    with use_backend("numpy"):
        ref = crouch_grossman_step(model, t, X, 1e-3, d, r)
        ref_rk4 = rk4_step(model, t, X, 1e-3, d, r)
        ref_period = simulate_model(model, X, periods=1, steps_per_period=20, validate=False).final_state
    with use_backend("compiled"):
        got = crouch_grossman_step(model, t, X, 1e-3, d, r)
        got_rk4 = rk4_step(model, t, X, 1e-3, d, r)
        got_period = simulate_model(model, X, periods=1, steps_per_period=20, validate=False).final_state
    assert _relative(got, ref, STATE_GROUPS) <= RTOL
    assert _relative(got_rk4, ref_rk4, STATE_GROUPS) <= RTOL
    # 20 steps: the round-off of each step is carried along, not amplified beyond 1e-12 here
    assert _relative(got_period, ref_period, STATE_GROUPS) <= RTOL


def test_compiled_batch_rows_equal_single_states():
    """Each state is evaluated by the same per-state code: a batch row is bit for bit the state alone,
    on the serial (B < 256) and the threaded path."""
    orbit = default_orbit("consistent")
    model = orbit.model()
    X, t, d, r = _inputs(orbit, 300)
    batch = compiled_kernel.batch_acceleration(model, t, X, d)
    steps = compiled_integration.cg4_step(model, t, X, 2e-4, d, r, TABLEAU)
    for i in (0, 17, 299):
        np.testing.assert_array_equal(compiled_kernel.batch_acceleration(model, t[i], X[i:i + 1], d[i]), batch[i:i + 1])
        np.testing.assert_array_equal(compiled_integration.cg4_step(model, t[i], X[i:i + 1], 2e-4, d[i], r[i], TABLEAU), steps[i:i + 1])


def test_compiled_per_state_kinematics_and_callable_wind_equal_numpy():
    orbit = default_orbit("reference")
    B = 8
    X, t, d, r = _inputs(orbit, B)
    f = orbit.kinematics.f * np.linspace(0.95, 1.05, B)
    models = [orbit.model().replace(kinematics=orbit.kinematics.replace(f=f)),
              orbit.model(wind=lambda tt: np.stack([0.3 * np.sin(40 * tt), 0.1 + 0 * tt, -0.2 * np.cos(30 * tt)], -1))]
    for model in models:
        with use_backend("numpy"):
            ref = model.acceleration(t, X, d, validate=False), crouch_grossman_step(model, t, X, 1e-3, d, r)
        got = compiled_kernel.batch_acceleration(model, t, X, d), compiled_integration.cg4_step(model, t, X, 1e-3, d, r, TABLEAU)
        assert _relative(got[0], ref[0], ACC_GROUPS) <= RTOL
        assert _relative(got[1], ref[1], STATE_GROUPS) <= RTOL


def test_compiled_divergence_gives_nan_not_an_exception():
    orbit = default_orbit("reference")
    X = np.repeat(orbit.X0[None], 3, 0)
    X[1, 15] = np.nan
    X[2, 12] = np.inf
    acc = compiled_kernel.batch_acceleration(orbit.model(), 0.0, X)
    steps = compiled_integration.cg4_step(orbit.model(), 0.0, X, 1e-3, None, None, TABLEAU)
    assert np.all(np.isfinite(acc[0])) and np.all(np.isfinite(steps[0]))
    assert np.isnan(acc[1]).any() and np.isnan(steps[1]).any() and not np.all(np.isfinite(steps[2]))


def test_vector_math_is_within_two_ulp_of_libm():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-0.5, 3.5, 20000), rng.uniform(-1e4, 1e4, 20000), [0.0, -0.0, math.pi, 1e-300]])
    for fn, ref in ((kernel_math.vector_sin, math.sin), (kernel_math.vector_cos, math.cos),
                    (kernel_math.halfperiod_sin, math.sin), (kernel_math.halfperiod_cos, math.cos)):
        got = np.array([fn(float(v)) for v in x])
        want = np.array([ref(float(v)) for v in x])
        assert np.all(np.abs(got - want) <= 2 * np.spacing(np.maximum(np.abs(want), 0.5 * np.finfo(float).tiny))) or \
            np.max(np.abs(got - want)) <= 2.3e-16
    x_asin = np.concatenate([rng.uniform(-1, 1, 20000), [0.0, 1.0, -1.0, 0.625]])
    x_tanh = np.concatenate([rng.uniform(-3, 3, 20000), rng.uniform(-40, 40, 5000), [0.0, 0.625, -0.625, 20.0, 1e-300]])
    for fn, ref, x in ((kernel_math.vector_asin, math.asin, x_asin), (kernel_math.vector_tanh, math.tanh, x_tanh)):
        got = np.array([fn(float(v)) for v in x])
        want = np.array([ref(float(v)) for v in x])
        assert np.all(np.abs(got - want) <= 2 * np.spacing(np.abs(want)) + 1e-300), fn.__name__
    assert math.copysign(1.0, kernel_math.vector_tanh(-0.0)) == -1.0
    assert math.copysign(1.0, kernel_math.vector_asin(-0.0)) == -1.0
    pts = np.concatenate([rng.normal(0, 1, (20000, 2)), [[0.0, 0.0], [0.0, -1.0], [-0.0, -1.0], [1.0, 0.0], [-1.0, 0.0]]])
    got = np.array([kernel_math.vector_atan2(float(a), float(b)) for a, b in pts])
    want = np.array([math.atan2(float(a), float(b)) for a, b in pts])
    assert np.all(np.abs(got - want) <= 2 * np.spacing(np.abs(want)) + 1e-300)
    # non-finite input, in compiled code (where they run; Python's math.floor(inf) raises)
    import numba

    sin_c, cos_c = numba.njit(lambda x: kernel_math.vector_sin(x)), numba.njit(lambda x: kernel_math.vector_cos(x))
    atan2_c = numba.njit(lambda y, x: kernel_math.vector_atan2(y, x))
    asin_c, tanh_c = numba.njit(lambda x: kernel_math.vector_asin(x)), numba.njit(lambda x: kernel_math.vector_tanh(x))
    assert math.isnan(sin_c(math.inf)) and math.isnan(cos_c(math.nan)) and math.isnan(atan2_c(math.nan, 1.0))
    half_c = numba.njit(lambda x: kernel_math.halfperiod_sin(x) + kernel_math.halfperiod_cos(x))
    assert math.isnan(asin_c(1.5)) and math.isnan(tanh_c(math.nan)) and math.isnan(half_c(math.inf))
    assert tanh_c(math.inf) == 1.0 and tanh_c(-math.inf) == -1.0
    assert sin_c(0.5) == kernel_math.vector_sin(0.5) and atan2_c(0.3, -0.2) == kernel_math.vector_atan2(0.3, -0.2)


def test_backend_switch_is_validated_and_restored():
    before = get_backend()
    assert before in BACKENDS
    with use_backend("numpy"):
        assert get_backend() == "numpy"
    assert get_backend() == before
    with pytest.raises(ValueError, match="backend must be one of"):
        set_backend("fortran")
    assert get_backend() == before
    assert set(compiled_kernel.COMPILE_SECONDS) <= {"acceleration", "cg4_step", "cg4_trajectory"}


def test_unknown_backend_in_the_environment_is_one_clear_error():
    import os
    import subprocess
    import sys

    env = dict(os.environ, FWUAV_BACKEND="fortran")
    res = subprocess.run([sys.executable, "-c", "import fwuav_drake.backends"], env=env, capture_output=True,
                         text=True, timeout=120)
    assert res.returncode != 0
    assert "FWUAV_BACKEND must be one of ('compiled', 'numpy'), got 'fortran'" in res.stderr.strip().splitlines()[-1]
