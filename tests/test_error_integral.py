"""The integral-of-error controller state (issue 19, ``lab.error_integral``): the update rule, the
core's closed-loop period carrying it through its one hook for a stateful policy, the Drake controller holding it as discrete state (pinned against the period), the
evaluator and the roll-outs."""
from __future__ import annotations

import numpy as np
import pytest

from fwuav_drake.closed_loop_period import PeriodSettings, advance_period
from fwuav_drake.slope_policies import policy_state
from lab.error_integral import ErrorIntegral
from fwuav_drake.measurement_noise import MeasurementNoise
from fwuav_drake.tracking import normalised_error, perturb_states, sample_unit_blocks
from test_closed_loop_period import GainPolicy  # the recording gain policy of the period's own tests

K = 20  # steps per period: small, so the tests stay quick


class IntegralGainPolicy(GainPolicy):
    """``slopes = [e, z] @ gain.T`` with an error integral (records every input it sees)."""

    def __init__(self, gain, spec):
        super().__init__(gain)
        self.controller_state = spec  # the core's hook for a stateful policy


@pytest.fixture(scope="module")
def starts(reference_orbit):
    return perturb_states(reference_orbit.X0, 0.1 * sample_unit_blocks(np.random.default_rng(0), 3) * reference_orbit.scales)


def test_the_update_rule_and_its_checks():
    spec = ErrorIntegral()
    assert spec.channels == (0, 1, 2) and spec.size == 3 and spec.n_inputs == 15
    e = np.random.default_rng(1).normal(size=(5, 12))
    z = spec.along(e)
    np.testing.assert_allclose(z, np.cumsum(e[:, :3], axis=0), rtol=1e-15, atol=0)  # the plain sum
    leaky = ErrorIntegral(channels=(5, 0), leak=0.25)
    zl = leaky.along(e)
    np.testing.assert_allclose(zl[2], e[2, [5, 0]] + 0.75 * e[1, [5, 0]] + 0.75 ** 2 * e[0, [5, 0]], rtol=1e-14)
    assert ErrorIntegral.from_dict(leaky.to_dict()) == leaky
    for bad, words in [({"channels": ()}, "must not be empty"), ({"channels": (0, 12)}, "entries 0..11"),
                       ({"channels": (1, 1)}, "distinct"), ({"leak": 1.0}, r"in \[0, 1\)"),
                       ({"channels": (True,)}, "entries 0..11")]:
        with pytest.raises(ValueError, match=words):
            ErrorIntegral(**bad)
    with pytest.raises(ValueError, match=r"shape \(5, 3\)"):
        spec.update(np.zeros((5, 2)), e)

    class Both:
        wants_state, controller_state = True, spec

    with pytest.raises(TypeError, match="wants_state"):
        policy_state(Both())


def test_the_period_sums_the_measured_error_and_the_policy_sees_it(reference_orbit, starts):
    """Three periods: the policy's inputs are ``[e_k, z_k]`` with ``z_k`` the running sum of the
    measured position errors, computed here from the noisy states themselves."""
    spec = ErrorIntegral()
    gain = np.random.default_rng(2).normal(0, 0.2, (60, 15))
    pol = IntegralGainPolicy(gain, spec)
    noise = MeasurementNoise(kind="radial", scale=1e-2)
    settings = PeriodSettings(steps_per_period=K, noise=noise)
    model = reference_orbit.model()
    X, delta, z = starts, np.zeros((3, 6)), spec.initial(3)
    seeds = [5, 6, 7]
    measured = []
    for k in range(3):
        from fwuav_drake.measurement_noise import measured_states

        measured.append(normalised_error(measured_states(X, noise, seeds, k, reference_orbit.scales),
                                         reference_orbit.X0, reference_orbit.scales))
        out = advance_period(model, X, delta, period_index=k, settings=settings, policy=pol, noise_seeds=seeds,
                             state=z, reference_state=reference_orbit.X0, scales=reference_orbit.scales)
        X, delta, z = out.X, out.deviation, out.state
    seen = np.stack(pol.inputs)  # (periods, B, 15)
    np.testing.assert_array_equal(seen[:, :, :12], np.stack(measured))
    np.testing.assert_allclose(seen[:, :, 12:], np.cumsum(np.stack(measured)[:, :, :3], axis=0), rtol=1e-14, atol=1e-15)
    np.testing.assert_array_equal(z, seen[-1, :, 12:])
    loop = {"reference_state": reference_orbit.X0, "scales": reference_orbit.scales}
    with pytest.raises(ValueError, match="has a controller state: give it"):
        advance_period(model, starts, np.zeros((3, 6)), period_index=0, settings=PeriodSettings(steps_per_period=K),
                       policy=pol, **loop)
    with pytest.raises(ValueError, match="has no controller state"):
        advance_period(model, starts, np.zeros((3, 6)), period_index=0, settings=PeriodSettings(steps_per_period=K),
                       policy=lambda e: np.zeros((len(e), 60)), state=np.zeros((3, 3)), **loop)
    with pytest.raises(ValueError, match="belongs to a policy"):
        advance_period(model, starts, np.zeros((3, 6)), period_index=0, settings=PeriodSettings(steps_per_period=K),
                       slopes=np.zeros((3, 60)), state=np.zeros((3, 3)), **loop)


@pytest.mark.parametrize("noisy", [False, True])
def test_the_drake_controller_holds_z_as_discrete_state_like_the_period(reference_orbit, starts, noisy):
    """The Diagram's ``z`` follows the update rule bit for bit on the errors it measured, and the
    period function's ``z`` and states equal the Diagram's (to the equivalence tests' 1e-9)."""
    systems = pytest.importorskip("fwuav_drake.systems")
    spec = ErrorIntegral(channels=(0, 1, 2, 5))
    gain = np.random.default_rng(4).normal(0, 0.3, (60, 16))
    periods, seed = 3, 21
    options = {"noise": "radial", "noise_scale": 1e-2, "rng": seed} if noisy else {}
    settings = PeriodSettings(steps_per_period=K, noise=MeasurementNoise(kind="radial", scale=1e-2) if noisy else None)
    cl = systems.build_closed_loop(orbit=reference_orbit, policy=IntegralGainPolicy(gain, spec), steps_per_period=K,
                                   **options)
    assert cl.controller.policy_state_output.size() == 4
    traj = systems.simulate_diagram(cl, starts[0], periods=periods, record_every=K)
    e_diagram = np.array(traj.parameters["policy_errors"])
    z_diagram = np.array(traj.parameters["policy_states"])
    np.testing.assert_array_equal(z_diagram, spec.along(e_diagram))  # the one rule, bit for bit
    pol = IntegralGainPolicy(gain, spec)
    X, delta, z = starts[0][None], np.zeros((1, 6)), spec.initial(1)
    states, zs = [X[0]], []
    for k in range(periods):
        out = advance_period(reference_orbit.model(), X, delta, period_index=k, settings=settings, policy=pol,
                             noise_seeds=[seed] if noisy else None, state=z, reference_state=reference_orbit.X0,
                             scales=reference_orbit.scales)
        X, delta, z = out.X, out.deviation, out.state
        states.append(X[0])
        zs.append(z[0])
    np.testing.assert_array_equal(np.array(zs), spec.along(np.vstack(pol.inputs)[:, :12]))
    np.testing.assert_allclose(np.array(states), traj.X, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.array(zs), z_diagram, rtol=1e-9, atol=1e-12)


def test_the_evaluator_trajectory_and_rollout_carry_z_per_run(reference_orbit, starts, tmp_path):
    from learn.evaluation import ClosedLoopConfig, evaluate_batch, simulate_closed_loop
    from learn.rollout import rollout

    spec = ErrorIntegral()
    gain = np.random.default_rng(5).normal(0, 0.2, (60, 15))
    cfg = ClosedLoopConfig(periods=3, steps_per_period=K)
    full = evaluate_batch(IntegralGainPolicy(gain, spec), reference_orbit, starts, cfg)
    # one run at a time gives the same errors: z is per run, not shared across the batch
    for i in range(len(starts)):
        one = evaluate_batch(IntegralGainPolicy(gain, spec), reference_orbit, starts[i:i + 1], cfg)
        np.testing.assert_allclose(one.errors[0], full.errors[i], rtol=1e-12)
    # resume from a checkpoint written mid-run (the integral is part of it)
    ck = tmp_path / "ck.npz"
    part = evaluate_batch(IntegralGainPolicy(gain, spec), reference_orbit, starts, ClosedLoopConfig(periods=3, steps_per_period=K),
                          checkpoint=ck, checkpoint_every=2)
    again = evaluate_batch(IntegralGainPolicy(gain, spec), reference_orbit, starts, cfg, checkpoint=ck, checkpoint_every=2)
    np.testing.assert_array_equal(again.errors, part.errors)
    np.testing.assert_array_equal(again.errors, full.errors)
    with pytest.raises(ValueError, match="no controller state of this policy's size"):
        evaluate_batch(IntegralGainPolicy(np.zeros((60, 16)), ErrorIntegral(channels=(0, 1, 2, 5))), reference_orbit,
                       starts, cfg, checkpoint=ck)
    tr = simulate_closed_loop(IntegralGainPolicy(gain, spec), reference_orbit, starts[1], cfg)
    np.testing.assert_allclose(tr.period_errors, full.errors[1], rtol=1e-12)
    pol = IntegralGainPolicy(gain, spec)
    ro = rollout(model=reference_orbit.model(), orbit=reference_orbit, policy=pol, X0=starts, periods=3,
                 steps_per_period=K)
    for i in range(len(starts)):
        np.testing.assert_array_equal(ro.controller_states[i], spec.along(ro.errors[i]))
    with pytest.raises(ValueError, match="exactly one of controller and policy"):
        rollout(model=reference_orbit.model(), orbit=reference_orbit, X0=starts, periods=1)
