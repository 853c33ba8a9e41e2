"""COIL's projection onto f(0) = 0 reaches its tolerance on small data, whatever the processor's
rounding: the closed-form output-layer fallback (learn/coil.py) behind the SQP."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from learn.coil import ProjectionError, constraint_value, fisher_factor, fisher_projection, fisher_samples
from learn.demonstrations import synthetic_demonstrations
from learn.network import DTYPE, CascadeForwardNet
from learn.trainers import BayesianLMTrainer

TOL = 1e-10
# (seed, expert pairs, hidden): tiny data sets, from one Fisher sample to a few dozen
CASES = [(0, 3, 4), (1, 5, 8), (2, 8, 8), (3, 12, 16), (4, 30, 8), (5, 6, 36)]


@pytest.fixture(autouse=True)
def _one_torch_thread():
    from learn.trainers import torch_threads

    with torch_threads(1):
        yield


def _problem(seed: int, n_expert: int, hidden: int):
    data = synthetic_demonstrations(np.random.default_rng(seed), n_expert=n_expert, n_zero=2)
    net = CascadeForwardNet(hidden=hidden).configure(data.inputs, data.targets)
    BayesianLMTrainer(epochs=4).fit(net, data.inputs, data.targets, rng=np.random.default_rng(seed + 50))
    S = fisher_samples(data.inputs, data.is_zero_pair)
    if len(S) == 0:  # every sample in the ball: use them all (the projection does not care)
        S = np.flatnonzero(~data.is_zero_pair)
    return net, fisher_factor(net, data.inputs[S], data.targets[S])


@pytest.mark.parametrize("seed,n_expert,hidden", CASES)
@pytest.mark.parametrize("metric", ["fisher", "euclidean"])
def test_a_stalled_sqp_still_reaches_the_tolerance_in_closed_form(seed, n_expert, hidden, metric) -> None:
    """No SQP iteration at all (the worst stall): the output-layer step alone meets 1e-10, moves
    only the output layer, and names itself in the summary."""
    net, G = _problem(seed, n_expert, hidden)
    theta0 = net.get_theta()
    assert float(torch.linalg.norm(constraint_value(net))) > 1e-4
    with pytest.raises(ProjectionError, match="not the required"):
        fisher_projection(net, fisher_factor=G, metric=metric, max_iterations=0, polish_iterations=0,
                          output_layer_fallback=False)
    net.set_theta(theta0)
    res = fisher_projection(net, fisher_factor=G, metric=metric, max_iterations=0, polish_iterations=0)
    assert res.converged and res.output_layer_step and res.summary()["output_layer_step"] is True
    assert float(torch.linalg.norm(constraint_value(net))) <= TOL
    n_u = net.n_hidden_block
    assert torch.equal(res.theta[:n_u], theta0[:n_u])  # the hidden layer is held


@pytest.mark.parametrize("seed,n_expert,hidden", CASES[:4])
def test_the_closed_form_step_is_the_metric_minimiser_over_the_output_layer(seed, n_expert, hidden) -> None:
    """Independent truth: the same problem, min 1/2 e^T M e over the output layer with
    M = F + lambda I formed densely and f(0) = 0 written as an explicit linear map of the output
    weights (f(0) = unscale(V phi_0)), solved by numpy's KKT solve."""
    net, G = _problem(seed, n_expert, hidden)
    theta0 = net.get_theta()
    res = fisher_projection(net, fisher_factor=G, max_iterations=0, polish_iterations=0)
    n_u, P = net.n_hidden_block, net.n_parameters
    F = (G.T @ G).numpy()
    M = F + res.damping * np.eye(P)
    # the linear map from the output weights to f(0): apply to unit vectors through the network
    net.set_theta(theta0)
    c0 = constraint_value(net).numpy()
    cols = []
    for j in range(n_u, P):
        th = theta0.clone()
        th[j] += 1.0
        cols.append(constraint_value(net, th).numpy() - c0)
    A = np.array(cols).T  # exact: f(0) is affine in the output layer
    Mvv = M[n_u:, n_u:]
    kkt = np.block([[Mvv, A.T], [A, np.zeros((60, 60))]])
    sol = np.linalg.solve(kkt, np.r_[np.zeros(P - n_u), -c0])
    e_true = sol[:P - n_u]
    e = (res.theta - theta0).numpy()[n_u:]
    cost = lambda v: 0.5 * v @ Mvv @ v  # noqa: E731
    assert cost(e) <= cost(e_true) * (1 + 1e-6) + 1e-14
    assert np.linalg.norm(A @ e + c0) <= TOL


@pytest.mark.parametrize("seed,n_expert,hidden", CASES)
def test_a_converging_sqp_is_left_exactly_as_it_was(seed, n_expert, hidden) -> None:
    """Where the SQP meets the tolerance the fallback never runs: bit-identical weights and summary."""
    net, G = _problem(seed, n_expert, hidden)
    theta0 = net.get_theta()
    try:
        plain = fisher_projection(net, fisher_factor=G, output_layer_fallback=False)
    except ProjectionError:
        pytest.skip("the SQP did not converge on this processor: the other tests cover the fallback")
    net.set_theta(theta0)
    with_fallback = fisher_projection(net, fisher_factor=G)
    assert torch.equal(plain.theta, with_fallback.theta) and not with_fallback.output_layer_step
    assert "output_layer_step" not in with_fallback.summary()
    summary = lambda r: {k: v for k, v in r.summary().items() if k != "wall_s"}  # noqa: E731
    assert summary(plain) == summary(with_fallback)


def test_a_truncated_sqp_ends_at_the_cheaper_feasible_point() -> None:
    """After a few SQP steps both starts (theta_0 and the SQP's point) are tried; the result is
    feasible and no more expensive in the metric than the output-layer step from theta_0 alone."""
    net, G = _problem(7, 10, 8)
    theta0 = net.get_theta()
    only_start = fisher_projection(net, fisher_factor=G, max_iterations=0, polish_iterations=0)
    net.set_theta(theta0)
    after_sqp = fisher_projection(net, fisher_factor=G, max_iterations=2, polish_iterations=0)
    assert after_sqp.converged and after_sqp.constraint_norm <= TOL
    M_cost = lambda r: float(r.fisher_distance ** 2 + r.damping * r.euclidean_distance ** 2)  # noqa: E731
    assert M_cost(after_sqp) <= M_cost(only_start) * (1 + 1e-9)


def test_a_non_finite_network_still_fails_in_one_line() -> None:
    net, G = _problem(0, 5, 4)
    with torch.no_grad():
        net.output_gain.fill_(1e-300)  # f(0) overflows: nothing can be projected
    with pytest.raises((ProjectionError, ValueError)) as err:
        fisher_projection(net, fisher_factor=G.to(DTYPE))
    assert "\n" not in str(err.value)
