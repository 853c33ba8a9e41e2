"""The batched evaluator and the Drake Diagram (plant + schedule + PeriodicPolicyController) give
the same closed-loop error curves."""
from __future__ import annotations

import numpy as np
import pytest

from fwuav_drake.tracking import weighted_error_norm
from learn.evaluation import ClosedLoopConfig, LinearPolicy, MeasurementNoise, evaluate_batch, evaluation_initial_conditions
from fwuav_drake.measurement_noise import run_noise_seed

systems = pytest.importorskip("fwuav_drake.systems")


@pytest.fixture(scope="module")
def few(reference_orbit):
    return evaluation_initial_conditions(reference_orbit).kept_only().subsample(3)


def diagram_errors(orbit, policy, X0, periods, **options):
    cl = systems.build_closed_loop(orbit=orbit, policy=policy, **options)
    traj = systems.simulate_diagram(cl, X0, periods=periods, record_every=cl.steps_per_period)
    return weighted_error_norm(traj.X, orbit.X0, orbit.scales), traj


def test_batched_evaluator_equals_diagram_with_measurement_noise(reference_orbit, few):
    policy = LinearPolicy(gain=np.random.default_rng(2).normal(0, 0.3, (60, 12)))
    cfg = ClosedLoopConfig(periods=2, noise=MeasurementNoise(kind="radial", scale=1e-3))
    batched = evaluate_batch(policy, reference_orbit, few.X0, cfg, run_index=few.run_index, noise_seed=11)
    for i in range(len(few)):
        e, _ = diagram_errors(reference_orbit, policy, few.X0[i], 2, noise="radial", noise_scale=1e-3,
                              rng=run_noise_seed(11, few.run_index[i]))
        np.testing.assert_allclose(batched.errors[i], e, rtol=1e-9, atol=1e-12)


def test_batched_evaluator_equals_diagram_clipped_and_unprojected(reference_orbit, few):
    # a strong gain saturates the bound on the large perturbation; no projection: Delta carries over
    policy = LinearPolicy(gain=np.random.default_rng(3).normal(0, 4.0, (60, 12)))
    cfg = ClosedLoopConfig(periods=2, zero_sum_projection=False)
    X0 = few.X0[1:]
    batched = evaluate_batch(policy, reference_orbit, X0, cfg)
    assert batched.clipped_periods[0] > 0 and np.all(np.isfinite(batched.errors))
    for i in range(2):
        e, traj = diagram_errors(reference_orbit, policy, X0[i], 2, zero_sum_projection=False)
        np.testing.assert_allclose(batched.errors[i], e, rtol=1e-9, atol=1e-12)
    assert np.max(np.abs(traj.delta[-1])) > 1e-6  # the deviation did drift
