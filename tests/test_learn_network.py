"""Network, trainers, Fisher matrix and COIL projection (learn/)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from learn.coil import (ProjectionError, constraint_value, fisher_factor, fisher_matrix, fisher_projection,
                        fisher_samples)
from learn.demonstrations import Demonstrations, synthetic_demonstrations
from learn.network import CascadeForwardNet, parameter_count
from lab.trainers import FirstOrderTrainer
from learn.trainers import BayesianLMTrainer, _GaussNewtonSystem, random_split

D64 = torch.float64


@pytest.fixture(autouse=True)
def _one_torch_thread():
    from learn.trainers import torch_threads

    with torch_threads(1):  # small matrices on a shared machine: one thread is fastest
        yield


@pytest.fixture(scope="module")
def small_data() -> Demonstrations:
    return synthetic_demonstrations(np.random.default_rng(0), n_expert=200, n_zero=30)


def _net(data, hidden, seed=0):
    net = CascadeForwardNet(hidden=hidden).configure(data.inputs, data.targets)
    g = torch.Generator()
    g.manual_seed(seed)
    return net.initialise(g)


def test_parameter_counts():
    assert parameter_count(36) == 3408 and parameter_count(60) == 5160
    for H, n in ((36, 3408), (60, 5160)):
        net = CascadeForwardNet(hidden=H)
        assert net.n_parameters == n == sum(p.numel() for p in net.parameters())
        assert net.get_theta().numel() == n


def test_forward_matches_the_written_map(small_data):
    net = _net(small_data, 7)
    x = torch.tensor(small_data.inputs[:5])
    g, lo, P = net.input_gain, net.input_min, net.input_rotation
    xt = (P @ (g * (x - lo) - 1.0).T).T
    a = xt @ net.W1.T + net.b1
    h = torch.maximum(0.01 * a, a)
    yt = xt @ net.Wd.T + h @ net.W2.T + net.b2
    y = net.output_min + (yt + 1) / net.output_gain
    assert torch.allclose(net(x), y, rtol=0, atol=1e-12)
    # mapminmax onto [-1, 1] and an orthogonal PCA rotation
    z = g * (torch.tensor(small_data.inputs) - lo) - 1
    assert float(z.min()) == pytest.approx(-1) and float(z.max()) == pytest.approx(1)
    assert torch.allclose(P @ P.T, torch.eye(12, dtype=D64), atol=1e-12)


def test_theta_roundtrip_and_structured_layout(small_data):
    net = _net(small_data, 5)
    th = net.get_theta()
    U, V = net.structured_from_theta(th)
    assert torch.equal(net.theta_from_structured(U, V), th)
    assert torch.equal(U[:, :12], net.W1) and torch.equal(V[:, 12:17], net.W2) and torch.equal(V[:, -1], net.b2)
    net2 = CascadeForwardNet(hidden=5)
    net2.set_theta(th)
    assert torch.equal(net2.get_theta(), th)


def test_analytic_jacobian_matches_autograd_and_finite_differences(small_data):
    net = _net(small_data, 6)
    x = torch.tensor(small_data.inputs[:4])
    J = net.jacobian(x)  # (4, 60, P)
    th0 = net.get_theta()

    def f(theta):
        U, V = net.structured_from_theta(theta)
        W1, b1 = U[:, :12], U[:, 12]
        Wd, W2, b2 = V[:, :12], V[:, 12:-1], V[:, -1]
        xt = net.scale_inputs(x)
        h = torch.nn.functional.leaky_relu(xt @ W1.T + b1, 0.01)
        return net.unscale_outputs(xt @ Wd.T + h @ W2.T + b2)

    J_auto = torch.autograd.functional.jacobian(f, th0)
    assert torch.allclose(J, J_auto, rtol=0, atol=1e-11)
    eps = 1e-6
    idx = torch.randperm(th0.numel(), generator=torch.Generator().manual_seed(1))[:25]
    for i in idx:
        e = torch.zeros_like(th0)
        e[i] = eps
        fd = (f(th0 + e) - f(th0 - e)) / (2 * eps)
        assert torch.allclose(J[:, :, i], fd.detach(), rtol=1e-6, atol=1e-7)
    v = torch.randn(4, 60, dtype=D64, generator=torch.Generator().manual_seed(2))
    assert torch.allclose(net.vjp(x, v), torch.einsum("bo,bop->bp", v, J), atol=1e-11)


def test_structured_gauss_newton_system_equals_dense(small_data):
    net = _net(small_data, 5)
    x = torch.tensor(small_data.inputs[:50])
    xt = net.scale_inputs(x)
    e = net.forward_internal(xt).detach() - net.scale_targets(torch.tensor(small_data.targets[:50]))
    U, V = net.structured_from_theta(net.get_theta())
    J = net.jacobian(x, physical=False).reshape(-1, net.n_parameters)
    sysm = _GaussNewtonSystem(net, xt, U, V, e)
    beta, lam = 3.0, 0.2
    H = beta * J.T @ J + lam * torch.eye(net.n_parameters, dtype=D64)
    assert torch.allclose(net.theta_from_structured(sysm.gU, sysm.gV), J.T @ e.reshape(-1), atol=1e-10)
    r = torch.randn(net.n_parameters, dtype=D64, generator=torch.Generator().manual_seed(0))
    xU, xV = sysm.solve(beta, lam, *net.structured_from_theta(r))
    assert torch.allclose(net.theta_from_structured(xU, xV), torch.linalg.solve(H, r), rtol=1e-9, atol=1e-10)
    assert sysm.trace_inverse(beta, lam) == pytest.approx(float(torch.trace(torch.linalg.inv(H))), rel=1e-10)


def test_random_split_sizes():
    tr, va, te = random_split(1587, (0.8, 0.1, 0.1), np.random.default_rng(0))
    assert (len(va), len(te), len(tr)) == (159, 159, 1269)
    assert len(np.unique(np.concatenate([tr, va, te]))) == 1587


def test_lm_beats_adam_at_equal_epochs(small_data):
    data = synthetic_demonstrations(np.random.default_rng(5), n_expert=400, n_zero=40)
    results = {}
    for name, trainer in (("lm", BayesianLMTrainer(epochs=25)), ("adam", FirstOrderTrainer(optimizer="adam", epochs=25))):
        net = CascadeForwardNet(hidden=12).configure(data.inputs, data.targets)
        rep = trainer.fit(net, data.inputs, data.targets, rng=np.random.default_rng(1))
        results[name] = rep.train_mse
        assert rep.epochs == 25
    assert results["lm"] < results["adam"], results


def test_lbfgs_option_trains(small_data):
    net = CascadeForwardNet(hidden=6).configure(small_data.inputs, small_data.targets)
    before = None
    rep = FirstOrderTrainer(optimizer="lbfgs", epochs=3, lr=1.0).fit(net, small_data.inputs, small_data.targets,
                                                                      rng=np.random.default_rng(0))
    before = rep.per_epoch[0]["mse"]
    assert rep.per_epoch[-1]["mse"] <= before and np.isfinite(rep.train_mse)


@pytest.mark.parametrize("trainer", [BayesianLMTrainer(epochs=5), FirstOrderTrainer(epochs=3)], ids=["lm", "adam"])
def test_same_seed_same_weights(small_data, trainer):
    thetas = []
    for seed in (7, 7, 8):
        net = CascadeForwardNet(hidden=8).configure(small_data.inputs, small_data.targets)
        trainer.fit(net, small_data.inputs, small_data.targets, rng=np.random.default_rng(seed))
        thetas.append(net.get_theta())
    assert torch.equal(thetas[0], thetas[1])
    assert not torch.equal(thetas[0], thetas[2])


def test_trainer_rejects_bad_input(small_data):
    net = CascadeForwardNet(hidden=4)
    with pytest.raises(RuntimeError, match="configure"):
        BayesianLMTrainer(epochs=1).fit(net, small_data.inputs, small_data.targets, rng=np.random.default_rng(0))
    net.configure(small_data.inputs, small_data.targets)
    bad = small_data.inputs.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        BayesianLMTrainer(epochs=1).fit(net, bad, small_data.targets, rng=np.random.default_rng(0))
    with pytest.raises(TypeError, match="Generator"):
        BayesianLMTrainer(epochs=1).fit(net, small_data.inputs, small_data.targets, rng=0)


def test_fisher_matrix_equals_per_sample_autograd_loop(small_data):
    net = _net(small_data, 4)
    S = fisher_samples(small_data.inputs, small_data.is_zero_pair)
    assert len(S) > 0 and not np.any(small_data.is_zero_pair[S])
    assert np.all(np.linalg.norm(small_data.inputs[S], axis=1) > 1)
    X, Y = small_data.inputs[S], small_data.targets[S]
    F = fisher_matrix(net, X, Y, chunk=17)
    # independent: one autograd backward per sample through the module's own forward
    acc = torch.zeros_like(F)
    for k in range(len(S)):
        net.zero_grad()
        out = net(torch.tensor(X[k:k + 1]))
        loss = 0.5 * torch.sum((out - torch.tensor(Y[k:k + 1])) ** 2) / 60.0
        loss.backward()
        g = torch.cat([p.grad.reshape(-1) for p in (net.W1, net.b1, net.Wd, net.W2, net.b2)])
        acc += torch.outer(g, g)
    acc /= len(S)
    assert torch.max(torch.abs(F - acc)) <= 1e-10 * max(1.0, float(acc.abs().max()))
    G = fisher_factor(net, X, Y)
    assert torch.allclose(G.T @ G, F, rtol=0, atol=1e-12)
    assert torch.linalg.matrix_rank(F) <= len(S)


@pytest.fixture(scope="module")
def trained_for_projection():
    data = synthetic_demonstrations(np.random.default_rng(2), n_expert=300, n_zero=40)
    net = CascadeForwardNet(hidden=8).configure(data.inputs, data.targets)
    BayesianLMTrainer(epochs=15).fit(net, data.inputs, data.targets, rng=np.random.default_rng(3))
    S = fisher_samples(data.inputs, data.is_zero_pair)
    X, Y = data.inputs[S], data.targets[S]
    return data, net, fisher_matrix(net, X, Y), fisher_factor(net, X, Y)


def test_fisher_projection_reaches_tolerance_and_beats_euclidean(trained_for_projection):
    data, net, F, G = trained_for_projection
    theta0 = net.get_theta()
    assert float(torch.linalg.norm(constraint_value(net))) > 1e-3  # there is something to project
    fisher = fisher_projection(net, fisher_factor=G, tol=1e-10)
    assert float(torch.linalg.norm(constraint_value(net))) <= 1e-10 and fisher.converged
    net.set_theta(theta0)
    euclid = fisher_projection(net, fisher_factor=G, metric="euclidean", tol=1e-10)
    assert euclid.constraint_norm <= 1e-10
    d_f, d_e = fisher.theta - theta0, euclid.theta - theta0
    fisher_norm = lambda d: float(torch.sqrt(d @ F @ d))  # noqa: E731
    assert fisher_norm(d_f) == pytest.approx(fisher.fisher_distance, rel=1e-6)
    assert fisher_norm(d_f) <= fisher_norm(d_e)
    # the Euclidean projection is the shorter move in the Euclidean norm (each wins in its metric)
    assert euclid.euclidean_distance <= fisher.euclidean_distance
    net.set_theta(theta0)


def test_fisher_projection_factor_path_matches_dense(trained_for_projection):
    data, net, F, G = trained_for_projection
    theta0 = net.get_theta()
    a = fisher_projection(net, F)
    net.set_theta(theta0)
    b = fisher_projection(net, fisher_factor=G)
    net.set_theta(theta0)
    assert b.constraint_norm <= 1e-10
    assert b.fisher_distance == pytest.approx(a.fisher_distance, rel=1e-4, abs=1e-12)


def test_projection_failure_is_reported(trained_for_projection):
    data, net, F, G = trained_for_projection
    theta0 = net.get_theta()
    with pytest.raises(ProjectionError, match="not the required"):
        fisher_projection(net, fisher_factor=G, tol=1e-10, max_iterations=0, polish_iterations=0,
                          output_layer_fallback=False)
    net.set_theta(theta0)
    with pytest.raises(ValueError, match="damping"):
        fisher_projection(net, fisher_factor=G, damping=0.0)
