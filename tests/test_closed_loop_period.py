"""The core's one closed-loop period (fwuav_drake.closed_loop_period): against integrating by hand,
the deviation carried across periods, divergence detection, reproducible measurement noise, and
against the Drake Diagram (plant + schedule + PeriodicPolicyController)."""
from __future__ import annotations

import numpy as np
import pytest

from fwuav_drake.closed_loop_period import (
    DIVERGED_NONFINITE,
    DIVERGED_THRESHOLD,
    OK,
    POLICY_NONFINITE,
    PeriodSettings,
    advance_period,
    divergence_status,
)
from fwuav_drake.integrators import crouch_grossman_step
from fwuav_drake.measurement_noise import MeasurementNoise, period_noise
from fwuav_drake.slope_policies import ZeroPolicy
from fwuav_drake.tracking import normalised_error, perturb_states, sample_unit_blocks, weighted_error_norm

K = 20  # steps per period: small, so the tests stay quick
RAW = PeriodSettings(steps_per_period=K, zero_sum_projection=False, clip=False)


class GainPolicy:
    """``slopes = errors @ gain.T`` (records every input it sees)."""

    def __init__(self, gain):
        self.gain, self.inputs = gain, []

    def __call__(self, errors):
        self.inputs.append(np.array(errors))
        return errors @ self.gain.T


@pytest.fixture(scope="module")
def starts(reference_orbit):
    """Four period-start states near the orbit."""
    u = sample_unit_blocks(np.random.default_rng(0), 4)
    return perturb_states(reference_orbit.X0, 0.1 * u * reference_orbit.scales)


def _loop(orbit):
    return {"reference_state": orbit.X0, "scales": orbit.scales}


def _by_hand(model, X, delta0, slopes, t0):
    """K Crouch-Grossman steps with the deviation written out: segment s (K/10 steps) has slope
    u_s, and Delta at a step start is delta0 + (T/10) sum_{s'<s} u_s' + u_s (steps into the segment) h."""
    T = model.period
    h, per_seg = T / K, K // 10
    u = slopes.reshape(-1, 10, 6)
    for j in range(K):
        s, i = divmod(j, per_seg)
        d = delta0 + (T / 10) * u[:, :s].sum(1) + u[:, s] * (i * h)
        X = crouch_grossman_step(model, t0 + j * h, X, h, d, u[:, s])
    return X, delta0 + (T / 10) * u.sum(1)


def test_one_period_equals_integrating_by_hand(reference_orbit, reference_model, starts):
    rng = np.random.default_rng(1)
    slopes = rng.uniform(-1, 1, (len(starts), 60))
    delta0 = rng.uniform(-0.05, 0.05, (len(starts), 6))
    out = advance_period(reference_model, starts, delta0, period_index=3, settings=RAW, slopes=slopes,
                         **_loop(reference_orbit))
    X_hand, d_hand = _by_hand(reference_model, starts, delta0, slopes, 3 * reference_model.period)
    assert np.all(np.isfinite(X_hand))
    np.testing.assert_allclose(out.X, X_hand, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.deviation, d_hand, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(out.applied_slopes, slopes)  # nothing post-processed
    assert np.all(out.status == OK) and np.all(out.integrated)
    np.testing.assert_allclose(out.error, weighted_error_norm(X_hand, reference_orbit.X0, reference_orbit.scales),
                               rtol=1e-12)


def test_deviation_is_carried_from_period_to_period(reference_orbit, reference_model, starts):
    rng = np.random.default_rng(2)
    s1, s2 = rng.uniform(-0.5, 0.5, (2, len(starts), 60))
    zero = np.zeros((len(starts), 6))
    first = advance_period(reference_model, starts, zero, period_index=0, settings=RAW, slopes=s1, **_loop(reference_orbit))
    second = advance_period(reference_model, first.X, first.deviation, period_index=1, settings=RAW, slopes=s2,
                            **_loop(reference_orbit))
    T = reference_model.period
    expected = (T / 10) * (s1.reshape(-1, 10, 6).sum(1) + s2.reshape(-1, 10, 6).sum(1))
    np.testing.assert_allclose(second.deviation, expected, rtol=0, atol=1e-14)
    assert np.min(np.abs(expected)) > 1e-5  # not zero-sum: the deviation really drifts
    X_hand, _ = _by_hand(reference_model, *_by_hand(reference_model, starts, zero, s1, 0.0), s2, T)
    assert np.all(np.isfinite(X_hand))
    np.testing.assert_allclose(second.X, X_hand, rtol=0, atol=1e-12)
    # starting period 2 from zero instead of the carried deviation is a different flight
    forgot = advance_period(reference_model, first.X, zero, period_index=1, settings=RAW, slopes=s2,
                            **_loop(reference_orbit))
    assert np.max(np.abs(forgot.X - second.X)) > 1e-6
    # with the zero-sum projection the deviation comes back to where it started
    proj = advance_period(reference_model, starts, zero, period_index=0, slopes=s1, **_loop(reference_orbit),
                          settings=PeriodSettings(steps_per_period=K, clip=False))
    np.testing.assert_allclose(proj.deviation, 0.0, atol=1e-15)


def test_post_processing_and_the_clipped_flag(reference_orbit, reference_model, starts):
    bound = 0.5 * reference_model.frequency
    slopes = np.zeros((len(starts), 60))
    slopes[0, 0] = 3 * bound  # exceeds the bound even after the mean is removed
    slopes[1, 1] = 0.5 * bound
    out = advance_period(reference_model, starts, np.zeros((len(starts), 6)), period_index=0, slopes=slopes,
                         settings=PeriodSettings(steps_per_period=K), **_loop(reference_orbit))
    assert out.clipped.tolist() == [True, False, False, False]
    assert np.max(np.abs(out.applied_slopes)) <= bound
    seg = out.applied_slopes.reshape(-1, 10, 6)
    np.testing.assert_allclose(seg.sum(1), 0.0, atol=1e-12)
    np.testing.assert_allclose(out.applied_slopes[1].reshape(10, 6)[:, 1], 0.5 * bound * (np.eye(10)[0] - 0.1))


def test_divergence_detection(reference_orbit, reference_model, starts):
    Xd, pv = reference_orbit.X0, reference_orbit.scales
    far = starts.copy()
    far[1, 0] += 1.0  # 1 m off: many perturbation scales
    far[2, 12] = np.nan
    e, status = divergence_status(far, Xd, pv, 50.0)
    assert status.tolist() == [OK, DIVERGED_THRESHOLD, DIVERGED_NONFINITE, OK]
    assert np.isinf(e[2]) and e[1] == pytest.approx(weighted_error_norm(far[1], Xd, pv))
    assert divergence_status(far, Xd, pv, None)[1].tolist() == [OK, OK, DIVERGED_NONFINITE, OK]
    # over a period: the threshold is applied to the error at the period end
    zero = np.zeros((len(starts), 6))
    free = advance_period(reference_model, starts, zero, period_index=0, settings=RAW, slopes=np.zeros((4, 60)),
                          **_loop(reference_orbit))
    thr = float(np.median(free.error))
    out = advance_period(reference_model, starts, zero, period_index=0, slopes=np.zeros((4, 60)), **_loop(reference_orbit),
                         settings=PeriodSettings(steps_per_period=K, zero_sum_projection=False, clip=False,
                                                 divergence_threshold=thr))
    np.testing.assert_array_equal(out.status == DIVERGED_THRESHOLD, free.error > thr)
    np.testing.assert_array_equal(out.X, free.X)  # flagged, not altered
    # a blow-up to NaN in the integration is non-finite, with an infinite error
    wild = starts.copy()
    wild[0, 15:18] = 1e200
    out = advance_period(reference_model, wild, zero, period_index=0, settings=RAW, slopes=np.zeros((4, 60)),
                         **_loop(reference_orbit))
    assert out.status[0] == DIVERGED_NONFINITE and np.isinf(out.error[0]) and np.all(out.status[1:] == OK)


def test_non_finite_slopes_are_not_integrated_and_leave_the_others_alone(reference_orbit, reference_model, starts):
    rng = np.random.default_rng(3)
    slopes = rng.uniform(-2, 2, (len(starts), 60))
    delta0 = rng.uniform(-0.01, 0.01, (len(starts), 6))
    bad = slopes.copy()
    bad[1, 7] = np.nan
    out = advance_period(reference_model, starts, delta0, period_index=0, settings=RAW, slopes=bad, **_loop(reference_orbit))
    assert out.status.tolist() == [OK, POLICY_NONFINITE, OK, OK] and out.integrated.tolist() == [True, False, True, True]
    np.testing.assert_array_equal(out.X[1], starts[1])
    np.testing.assert_array_equal(out.deviation[1], delta0[1])
    assert np.isinf(out.error[1])
    keep = [0, 2, 3]
    alone = advance_period(reference_model, starts[keep], delta0[keep], period_index=0, settings=RAW, slopes=slopes[keep],
                           **_loop(reference_orbit))
    np.testing.assert_array_equal(out.X[keep], alone.X)


def test_measurement_noise_is_reproducible_and_only_on_the_policy_input(reference_orbit, reference_model, starts):
    noisy = PeriodSettings(steps_per_period=K, noise=MeasurementNoise(kind="radial", scale=1e-2))
    zero = np.zeros((len(starts), 6))
    runs = []
    for seeds in ([11, 12, 13, 14], [11, 12, 13, 14], [21, 12, 13, 14]):
        pol = GainPolicy(np.random.default_rng(5).normal(0, 0.3, (60, 12)))
        out = advance_period(reference_model, starts, zero, period_index=4, settings=noisy, policy=pol,
                             noise_seeds=seeds, **_loop(reference_orbit))
        runs.append((pol.inputs[0], out))
    (a, A), (b, B), (c, C) = runs
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(A.X, B.X)
    assert np.max(np.abs(a[0] - c[0])) > 1e-4 and np.array_equal(a[1:], c[1:])  # only run 0's stream changed
    # the input is the error of X (+) noise * PV, with the noise of (seed, period)
    dn = np.stack([period_noise(noisy.noise, s, 4) for s in (11, 12, 13, 14)])
    measured = perturb_states(starts, dn * reference_orbit.scales)
    np.testing.assert_allclose(a, normalised_error(measured, reference_orbit.X0, reference_orbit.scales), atol=1e-13)
    # the true state is propagated unchanged: with the zero policy, noise makes no difference
    Z = advance_period(reference_model, starts, zero, period_index=4, settings=noisy, policy=ZeroPolicy(),
                       noise_seeds=[1, 2, 3, 4], **_loop(reference_orbit))
    Z0 = advance_period(reference_model, starts, zero, period_index=4, settings=PeriodSettings(steps_per_period=K),
                        policy=ZeroPolicy(), **_loop(reference_orbit))
    np.testing.assert_array_equal(Z.X, Z0.X)


def test_bad_arguments_are_refused_before_any_work(reference_orbit, reference_model, starts):
    zero = np.zeros((len(starts), 6))
    noisy = PeriodSettings(steps_per_period=K, noise=MeasurementNoise())
    loop = _loop(reference_orbit)
    with pytest.raises(ValueError, match="exactly one of slopes and policy"):
        advance_period(reference_model, starts, zero, period_index=0, settings=RAW, **loop)
    with pytest.raises(ValueError, match="noise_seeds"):
        advance_period(reference_model, starts, zero, period_index=0, settings=noisy, policy=ZeroPolicy(), **loop)
    with pytest.raises(ValueError, match="one noise seed per state"):
        advance_period(reference_model, starts, zero, period_index=0, settings=noisy, policy=ZeroPolicy(),
                       noise_seeds=[1], **loop)
    with pytest.raises(ValueError, match="needs a policy"):
        advance_period(reference_model, starts, zero, period_index=0, settings=noisy, slopes=np.zeros((4, 60)),
                       noise_seeds=[1, 2, 3, 4], **loop)
    with pytest.raises(ValueError, match=r"deviation must have shape \(4, 6\)"):
        advance_period(reference_model, starts, zero[:2], period_index=0, settings=RAW, slopes=np.zeros((4, 60)), **loop)
    with pytest.raises(ValueError, match=r"slopes must have shape \(4, 60\)"):
        advance_period(reference_model, starts, zero, period_index=0, settings=RAW, slopes=np.zeros((4, 59)), **loop)
    with pytest.raises(ValueError, match="returned shape"):
        advance_period(reference_model, starts, zero, period_index=0, settings=RAW, policy=lambda e: e, **loop)
    for bad, match in [({"steps_per_period": 15}, "multiple of 10"), ({"method": "euler"}, "integration method"),
                       ({"slope_bound": -1.0}, "slope_bound"), ({"divergence_threshold": 0.0}, "divergence_threshold")]:
        with pytest.raises(ValueError, match=match):
            PeriodSettings(**bad)


# --------------------------------------------------------------------------------------------
# Pinned against the Drake Diagram.

@pytest.mark.parametrize("case", ["noise-projected", "clipped-unprojected"])
def test_period_function_equals_the_drake_diagram(reference_orbit, starts, case):
    """The same slopes, states and policy inputs, period after period, as plant + schedule +
    PeriodicPolicyController (to 1e-9 relative, the tolerance of the other equivalence tests)."""
    systems = pytest.importorskip("fwuav_drake.systems")
    periods, seed = 2, 77
    if case == "noise-projected":
        gain = np.random.default_rng(2).normal(0, 0.3, (60, 12))
        options = {"noise": "radial", "noise_scale": 1e-2, "rng": seed}
        settings = PeriodSettings(steps_per_period=K, noise=MeasurementNoise(kind="radial", scale=1e-2))
        X0 = starts[0]
    else:  # a strong gain saturates the bound; no projection: the deviation carries over
        gain = np.random.default_rng(3).normal(0, 4.0, (60, 12))
        options = {"zero_sum_projection": False}
        settings = PeriodSettings(steps_per_period=K, zero_sum_projection=False)
        X0 = starts[1]
    model = reference_orbit.model()
    cl = systems.build_closed_loop(orbit=reference_orbit, policy=GainPolicy(gain), steps_per_period=K, **options)
    traj = systems.simulate_diagram(cl, X0, periods=periods, record_every=K)
    pol = GainPolicy(gain)
    X, delta = X0[None], np.zeros((1, 6))
    states, applied, clipped = [X[0]], [], []
    for k in range(periods):
        out = advance_period(model, X, delta, period_index=k, settings=settings, policy=pol,
                             noise_seeds=[seed] if settings.noise else None, **_loop(reference_orbit))
        assert out.status[0] == OK
        X, delta = out.X, out.deviation
        states.append(X[0])
        applied.append(out.applied_slopes[0])
        clipped.append(out.clipped[0])
    np.testing.assert_allclose(np.array(states), traj.X, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.array(applied), np.array(traj.parameters["applied_slopes"]), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.vstack(pol.inputs), np.array(traj.parameters["policy_errors"]), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(delta[0], traj.delta[-1], rtol=1e-9, atol=1e-12)
    if case == "clipped-unprojected":
        assert any(clipped) and np.max(np.abs(delta)) > 1e-6  # the bound was active and Delta drifted
