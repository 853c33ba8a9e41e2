"""Policy loading hook and the learned-policy checkpoint in the Drake closed loop."""
from __future__ import annotations

import json

import numpy as np
import pytest

from fwuav_drake.slope_policies import ConstantSchedulePolicy, ZeroPolicy, load_slope_policy, postprocess_slopes
from fwuav_drake.systems import build_closed_loop, simulate_diagram
from fwuav_drake.tracking import normalised_error

K = 20


def test_load_slope_policy_specs(tmp_path):
    assert isinstance(load_slope_policy("zero"), ZeroPolicy)
    s = np.linspace(-1, 1, 60)
    np.save(tmp_path / "s.npy", s)
    (tmp_path / "s.json").write_text(json.dumps({"slopes": s.tolist()}))
    for name in ("s.npy", "s.json"):
        pol = load_slope_policy(tmp_path / name)
        assert isinstance(pol, ConstantSchedulePolicy)
        np.testing.assert_array_equal(pol(np.zeros((3, 12))), np.tile(s, (3, 1)))
    (tmp_path / "short.json").write_text("[1, 2, 3]")
    with pytest.raises(ValueError, match="must hold 60 slopes"):
        load_slope_policy(tmp_path / "short.json")
    with pytest.raises(FileNotFoundError):
        load_slope_policy(tmp_path / "missing.npy")
    with pytest.raises(ValueError, match="learned-policy checkpoint"):
        load_slope_policy(tmp_path / "missing.pt")
    (tmp_path / "p.txt").write_text("x")
    with pytest.raises(ValueError, match="unknown policy file type"):
        load_slope_policy(tmp_path / "p.txt")


def test_corrupt_checkpoint_is_refused_clearly(tmp_path):
    checkpoints = pytest.importorskip("learn.checkpoints")
    bad = tmp_path / "broken.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises((ValueError, RuntimeError), match="broken.pt"):
        checkpoints.load_any_policy(bad)


def test_learned_checkpoint_plugs_into_the_closed_loop(tmp_path, reference_orbit):
    """A saved network (learn.checkpoints) drives the diagram through ``policy=PATH.pt`` unchanged."""
    torch = pytest.importorskip("torch")
    policy_io = pytest.importorskip("learn.checkpoints")
    from learn.network import CascadeForwardNet
    from learn.learned_policy import LearnedPolicy

    rng = np.random.default_rng(0)
    inputs = rng.uniform(-1, 1, (40, 12))
    targets = rng.uniform(-0.3, 0.3, (40, 60))
    net = CascadeForwardNet(hidden=4).configure(inputs, targets).initialise(torch.Generator().manual_seed(0))
    pol = LearnedPolicy(net, scales=reference_orbit.scales, variant="reference", orbit=reference_orbit.fingerprint(),
                 algorithm="test")
    path = policy_io.save_policy(pol, tmp_path / "net.pt")
    cl = build_closed_loop(orbit=reference_orbit, policy=policy_io.load_policy(path, orbit=reference_orbit),
                           steps_per_period=K)
    X0 = reference_orbit.X0.copy()
    X0[0] += 1e-4
    traj = simulate_diagram(cl, X0, periods=1)
    e0 = normalised_error(X0, reference_orbit.X0, reference_orbit.scales)
    raw = pol(e0[None])
    np.testing.assert_allclose(np.array(traj.parameters["raw_slopes"][0]), raw[0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.array(traj.parameters["applied_slopes"][0]),
                               postprocess_slopes(raw[0], bound=0.5 * reference_orbit.frequency), atol=1e-12)
    assert traj.parameters["policy"] == pol.name
    # a checkpoint made for another variant is refused by the loader, and by the diagram builder
    with pytest.raises(ValueError, match="variant"):
        policy_io.load_policy(path, variant="consistent")
    with pytest.raises(ValueError, match="variant"):
        build_closed_loop(orbit=reference_orbit, variant="consistent", policy=pol, steps_per_period=K)
    with pytest.raises(ValueError, match="learned-policy checkpoint"):
        build_closed_loop(orbit=reference_orbit, policy=str(path), steps_per_period=K)
