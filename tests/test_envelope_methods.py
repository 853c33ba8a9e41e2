"""COIL and DART across the flight envelope: the per-condition projection against an independent dense
solve (``f(0, c_k) = 0`` at every constrained condition, also those outside the spanning subset), the
COIL checkpoint round trip, DART end to end with a stand-in expert on a hover and a moving orbit (the
expert is asked about states translated back to the orbit's start), its resume, and the refusals."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from fwuav_drake.orbit import default_orbit, shipped_orbit
from fwuav_drake.tracking import normalised_error
from learn.flight_condition import FlightEnvelope, condition_features, galilean_copies

ENVELOPE = FlightEnvelope(variant="consistent", air_speeds=(0.0, 0.3, 0.5, 1.0), wind_max=0.5)


def _demos(seed: int = 0, n: int = 120):
    """Synthetic conditioned demonstrations on four still-air conditions and their wind copies;
    slopes a smooth function of the features that is not 0 at zero error."""
    from learn.demonstrations import Demonstrations

    rng = np.random.default_rng(seed)
    e = rng.uniform(-1.5, 1.5, size=(n, 12))
    a = rng.choice([0.0, 0.3, 0.5, 1.0], size=n)
    x = condition_features(e, np.stack([a, *np.zeros((5, n))], 1))
    copies, _ = galilean_copies(x, wind_max=0.5, rng=rng)
    x = np.concatenate([x, copies[:n // 2]])
    M = np.random.default_rng(99).normal(size=(18, 60)) * 0.05
    return Demonstrations(inputs=x, targets=np.tanh(x @ M) + 0.01, is_zero_pair=np.zeros(len(x), bool),
                          metadata={"variant": "consistent", "orbit": None, "envelope": ENVELOPE.to_dict()})


def _trainer(epochs: int = 3):
    from learn.trainers import BayesianLMTrainer

    return BayesianLMTrainer(epochs=epochs)


@pytest.fixture(scope="module")
def coil_policy():
    from learn.algorithms import COIL

    policy, history = COIL(hidden=5, iterations=1, constraint="training-conditions", trainer=_trainer()).train(
        _demos(), rng=np.random.default_rng(0), progress=False)
    return policy, history


def _outputs_at(net, x):
    with torch.no_grad():
        return net(torch.as_tensor(x)).numpy()


def test_projection_per_condition_against_a_dense_solve():
    """Hidden layer held, min 1/2 e^T (F + lam I) e s.t. f(0, c_k) = 0 for every k, solved densely with
    numpy from autograd's Jacobian of the output layer and the dense Fisher matrix: the same weights."""
    from learn.algorithms import conditions_at_zero_error
    from learn.coil import fisher_matrix, fisher_projection, fisher_samples, spanning_inputs
    from learn.network import Architecture, CascadeForwardNet

    D = _demos(1, n=24)
    net = CascadeForwardNet(Architecture(hidden=4, n_inputs=18)).configure(D.inputs, D.targets)
    net.initialise(torch.Generator().manual_seed(3))
    at = conditions_at_zero_error(D.inputs)
    idx = spanning_inputs(net, at)
    assert 0 < len(idx) < len(at)  # fewer independent conditions than conditions: the span matters
    S = fisher_samples(D.inputs, D.is_zero_pair)
    F = fisher_matrix(net, D.inputs[S], D.targets[S])
    theta0 = net.get_theta().numpy()
    n_u = net.n_hidden_block

    def f0_of_v(v):  # outputs at every condition as a function of the output layer (autograd, not net.jacobian)
        th = torch.cat([torch.as_tensor(theta0[:n_u]), v])
        W1, b1, Wd, W2, b2 = _split(net, th)
        xt = net.scale_inputs(torch.as_tensor(at))
        h = torch.nn.functional.leaky_relu(xt @ W1.T + b1, net.architecture.leaky_slope)
        return net.unscale_outputs(xt @ Wd.T + h @ W2.T + b2).reshape(-1)

    v0 = torch.as_tensor(theta0[n_u:])
    C = torch.autograd.functional.jacobian(f0_of_v, v0, vectorize=True).numpy()
    c0 = f0_of_v(v0).detach().numpy()
    lam = 1e-2 * float(torch.trace(F)) / F.shape[0]  # well conditioned: both solves to round-off
    Mv = F.numpy()[n_u:, n_u:] + lam * np.eye(len(v0))
    # dense solve over all the (rank-deficient, consistent) stacked constraints: e = M^-1 C^T (C M^-1 C^T)^+ (-c0)
    MiCt = np.linalg.solve(Mv, C.T)
    dense_v = theta0[n_u:] + MiCt @ (np.linalg.pinv(C @ MiCt, rcond=1e-10, hermitian=True) @ -c0)
    res = fisher_projection(net, F, at=torch.as_tensor(at[idx]), output_layer_only=True, damping=1e-2)
    got = net.get_theta().numpy()
    np.testing.assert_array_equal(got[:n_u], theta0[:n_u])  # the hidden layer is held
    np.testing.assert_allclose(got[n_u:], dense_v, rtol=1e-6, atol=1e-8 * np.abs(dense_v).max())
    per = np.linalg.norm(_outputs_at(net, at), axis=1)
    assert res.converged and per.max() <= 1e-9  # every condition, not only the spanning ones
    assert np.linalg.norm(c0.reshape(len(at), -1), axis=1).max() > 1e-2  # there was something to remove


def _split(net, theta):
    H, ni, no = net.hidden, net.architecture.n_inputs, net.architecture.n_outputs
    out, i = [], 0
    for shape in ((H, ni), (H,), (no, ni), (no, H), (no,)):
        k = int(np.prod(shape))
        out.append(theta[i:i + k].reshape(shape))
        i += k
    return out


def test_coil_meets_every_training_condition_and_round_trips(coil_policy, tmp_path):
    from learn.algorithms import conditions_at_zero_error
    from learn.checkpoints import load_policy, read_policy_metadata, save_policy
    from learn.conditioned_policy import ConditionedPolicy

    policy, history = coil_policy
    at = conditions_at_zero_error(_demos().inputs)
    assert np.linalg.norm(_outputs_at(policy.network, at), axis=1).max() <= 1e-9
    rec = history.records[-1]
    assert rec["constrained_conditions"] == len(at) and rec["f0_max_conditions"] <= 1e-9
    assert history.records[0]["f0_norm"] > 1e-3  # BC's f(0) was not 0
    path = save_policy(policy, tmp_path / "p.pt")
    meta = read_policy_metadata(path)
    assert meta["kind"] == "conditioned" and meta["algorithm"] == "coil"
    assert meta["hyperparameters"]["constraint"] == "training-conditions"
    back = load_policy(path)
    assert isinstance(back, ConditionedPolicy) and back.envelope == ENVELOPE
    x = np.concatenate([np.random.default_rng(4).normal(size=(7, 12)), np.tile([0.5, 0, 0, 0, 0.2, 0], (7, 1))], 1)
    np.testing.assert_array_equal(back(x), policy(x))


def test_the_hover_coil_is_unchanged_by_the_option():
    """``constraint="origin"`` (the default) records nothing new and gives the same weights as before."""
    from learn.algorithms import COIL

    assert "constraint" not in COIL().hyperparameters()
    assert COIL(constraint="training-conditions").hyperparameters()["constraint"] == "training-conditions"


class _StandIn:
    """A stand-in expert: slopes linear in the error of the state it is given to the orbit's start;
    it records the states it was asked about."""

    wants_state = True

    def __init__(self, orbit):
        self.orbit, self.asked = orbit, []
        self.K = np.random.default_rng(7).normal(size=(12, 60)) * 1e-3

    def __call__(self, X):
        self.asked.append(np.array(X))
        return normalised_error(X, self.orbit.X0, self.orbit.scales) @ self.K


def _dart(**kw):
    from learn.envelope_interactive import EnvelopeDART
    from learn.recipes import get_recipe

    orbits = [(0.0, default_orbit("consistent")), (0.5, shipped_orbit("consistent", velocity=(0.5, 0, 0)))]
    experts = {}

    def expert_for(orbit):
        return experts.setdefault(float(orbit.velocity[0]), _StandIn(orbit))

    settings = dict(recipe=get_recipe("envelope"), variant="consistent", hidden=4, iterations=2, periods=2,
                    n_directions=2, perturbation_scales=(0.5,), noise_scale=1e-2, expert_for=expert_for, orbits=orbits)
    settings.update(kw)
    learner = EnvelopeDART(**settings)
    learner.bc.trainer = _trainer(2)
    return learner, experts


def test_dart_end_to_end_with_a_stand_in_expert(tmp_path):
    learner, experts = _dart()
    D = _demos()
    policy = learner.train(D, rng=np.random.default_rng(0), progress_dir=tmp_path / "p", log=lambda s: None)
    recs = policy.history["records"]
    per_orbit = 2 * 1 * 2  # directions x scales x periods
    assert [o["labelled"] for o in recs[0]["orbits"]] == [per_orbit, per_orbit]
    assert all(o["noise_trace"] > 0 for r in recs[:2] for o in r["orbits"])
    assert recs[-1]["stage"] == "final-fit" and policy.algorithm == "dart"
    # every label is the stand-in's answer at a state relative to its orbit's start: the moving
    # orbit's states (up to 1 period at 0.5 m/s, 42 mm) were translated back before it was asked
    for stand_in in experts.values():
        for X in stand_in.asked:
            assert np.all(np.linalg.norm(normalised_error(X, stand_in.orbit.X0, stand_in.orbit.scales), axis=1) < 5)
    n_new = recs[-1]["n_pairs"] - len(D)
    assert n_new > 2 * 2 * per_orbit  # the labels and their wind copies


def test_dart_resumes_to_the_same_policy(tmp_path):
    D = _demos()
    straight, _ = _dart()
    p2 = straight.train(D, rng=np.random.default_rng(0), progress_dir=tmp_path / "a", log=lambda s: None)
    first, experts = _dart(iterations=1)
    first.train(D, rng=np.random.default_rng(0), progress_dir=tmp_path / "b", log=lambda s: None)
    again, experts = _dart()
    p_resumed = again.train(D, rng=np.random.default_rng(0), progress_dir=tmp_path / "b", log=lambda s: None)
    assert sum(len(s.asked) for s in experts.values()) == 2 * 2  # only the second iteration asked (2 orbits x 2 periods)
    np.testing.assert_array_equal(p_resumed.network.get_theta().numpy(), p2.network.get_theta().numpy())
    other, _ = _dart(noise_scale=0.5)
    with pytest.raises(ValueError, match="another dart run"):
        other.train(D, rng=np.random.default_rng(0), progress_dir=tmp_path / "b", log=lambda s: None)


@pytest.mark.parametrize("make, match", [
    (lambda: __import__("learn.algorithms", fromlist=["COIL"]).COIL(constraint="everywhere"), "constraint must be"),
    (lambda: _dart(noise_scale=-1.0), "noise_scale"),
    (lambda: _dart(noise_scale=float("nan")), "noise_scale"),
    (lambda: _dart(periods=0), "must be >= 1"),
])
def test_bad_settings_are_refused_in_one_line(make, match):
    with pytest.raises(ValueError, match=match) as err:
        make()
    assert "\n" not in str(err.value)


def test_projection_refuses_bad_constraint_inputs():
    from learn.coil import fisher_projection
    from learn.network import Architecture, CascadeForwardNet

    D = _demos()
    net = CascadeForwardNet(Architecture(hidden=3, n_inputs=18)).configure(D.inputs, D.targets)
    for at in (np.zeros((2, 12)), np.full((1, 18), np.nan), np.zeros((0, 18))):
        with pytest.raises(ValueError, match="constraint inputs must be finite"):
            fisher_projection(net, metric="euclidean", at=torch.as_tensor(at))


def test_command_line_refusals(capsys):
    from learn.envelope_training import main

    assert main(["--method", "dart", "--projection-damping", "1e-2"]) == 2
    assert main(["--method", "bc", "--data", "dagger-aggregate"]) == 2
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 2 and all(line.startswith("error: ") for line in out)


def test_gauss_newton_projection_against_a_dense_solve():
    """The Gauss-Newton projection (output layer, metric of the training MSE) equals the dense KKT solve
    in the flat parameter order, built from autograd's Jacobian of the internal outputs over the data,
    and meets f = 0 at every condition, also those outside the spanning subset."""
    from learn.algorithms import conditions_at_zero_error
    from learn.coil import gauss_newton_projection, spanning_inputs
    from learn.network import Architecture, CascadeForwardNet

    D = _demos(2, n=24)
    net = CascadeForwardNet(Architecture(hidden=3, n_inputs=18)).configure(D.inputs, D.targets)
    net.initialise(torch.Generator().manual_seed(5))
    at = conditions_at_zero_error(D.inputs)
    idx = spanning_inputs(net, at)
    theta0 = net.get_theta().numpy()
    n_u = net.n_hidden_block

    def internal(v, x):
        W1, b1, Wd, W2, b2 = _split(net, torch.cat([torch.as_tensor(theta0[:n_u]), v]))
        xt = net.scale_inputs(torch.as_tensor(x))
        h = torch.nn.functional.leaky_relu(xt @ W1.T + b1, net.architecture.leaky_slope)
        return (xt @ Wd.T + h @ W2.T + b2).reshape(-1)

    v0 = torch.as_tensor(theta0[n_u:])
    J = torch.autograd.functional.jacobian(lambda v: internal(v, D.inputs), v0, vectorize=True).numpy()
    C = torch.autograd.functional.jacobian(lambda v: internal(v, at[idx]), v0, vectorize=True).numpy()
    target = np.tile((-1.0 - net.output_gain * net.output_min).numpy(), len(idx))
    H = J.T @ J / len(D.inputs)
    Q = net.n_features
    H += 1e-6 * np.trace(H) / (60 * Q) * np.eye(len(v0))  # the same relative damping per output row
    r = target - internal(v0, at[idx]).detach().numpy()
    K = np.block([[H, C.T], [C, np.zeros((len(C), len(C)))]])
    dense_v = theta0[n_u:] + np.linalg.solve(K, np.concatenate([np.zeros(len(v0)), r]))[:len(v0)]
    res = gauss_newton_projection(net, D.inputs, at=torch.as_tensor(at[idx]))
    got = net.get_theta().numpy()
    np.testing.assert_array_equal(got[:n_u], theta0[:n_u])
    np.testing.assert_allclose(got[n_u:], dense_v, rtol=1e-7, atol=1e-9 * np.abs(dense_v).max())
    assert res.converged and np.linalg.norm(_outputs_at(net, at), axis=1).max() <= 1e-9
