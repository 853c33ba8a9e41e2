"""COIL building blocks: the empirical Fisher matrix and the Fisher-metric projection onto
``f(0, theta) = 0`` (``reference_learning.md`` section 3, steps 5 and 6; ``decisions.md``).

Fisher matrix (step 5). Over the expert samples ``S = {k : ||X_k||_2 > 1}`` (zero pairs and
in-ball samples excluded), with physical outputs [rad/s] and the *original* targets ``Y_k``::

    g_k = (1/60) J_k^T (f(X_k; theta) - Y_k),      F = (1/|S|) sum_k g_k g_k^T,

``J_k = d f(X_k; theta) / d theta`` (60 x N_theta). ``F`` is dense, PSD and has rank <= |S|.

Projection (step 6)::

    theta_z = argmin 1/2 (theta - theta_0)^T F (theta - theta_0)   s.t.   c(theta) = f(0; theta) = 0,

``c`` the 60 physical outputs at zero error. ``F`` is rank-deficient, so the minimiser is not
unique: any move in the null space of ``F`` is free. We solve the damped problem with the metric
``M = F + lambda I``, ``lambda = damping * tr(F) / N_theta`` (a small fraction of the mean
eigenvalue of ``F``): as ``lambda -> 0`` its solution tends to the minimum-Euclidean-norm
minimiser of the Fisher distance (among all moves of least Fisher cost, the shortest), and for
``lambda > 0`` the problem is strictly convex, so the SQP steps are well defined. Each
(Gauss-Newton/SQP) iteration solves the QP with the constraint linearised at ``theta_j``::

    min 1/2 d^T M d   s.t.   c(theta_j) + C_j (theta_0 + d - theta_j) = 0
    =>  d = M^-1 C_j^T nu,   (C_j M^-1 C_j^T) nu = C_j (theta_j - theta_0) - c(theta_j),

(``C_j`` the analytic 60 x N_theta constraint Jacobian), then a backtracking step from
``theta_j`` towards ``theta_0 + d`` that must reduce ``||c||`` (the damping of the Gauss-Newton
step), until ``||c(theta_z)||_2 <= tol`` (1e-10).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from .network import DTYPE, CascadeForwardNet

__all__ = ["fisher_samples", "fisher_matrix", "constraint_value", "constraint_jacobian", "fisher_projection",
           "ProjectionResult", "ProjectionError"]


def fisher_samples(inputs: np.ndarray, is_zero_pair: np.ndarray | None = None, *, radius: float = 1.0) -> np.ndarray:
    """Indices of the Fisher sample set: expert pairs with ``||X_k||_2 > radius``."""
    x = np.asarray(inputs, dtype=float)
    keep = np.linalg.norm(x, axis=1) > radius
    if is_zero_pair is not None:
        keep &= ~np.asarray(is_zero_pair, dtype=bool)
    return np.flatnonzero(keep)


@torch.no_grad()
def fisher_matrix(network: CascadeForwardNet, inputs: np.ndarray | torch.Tensor, targets: np.ndarray | torch.Tensor,
                  *, chunk: int = 512) -> torch.Tensor:
    """``F = mean_k g_k g_k^T``, ``g_k = J_k^T (f(X_k) - Y_k) / 60`` over the given samples
    (pass the Fisher set, see :func:`fisher_samples`). Returns (N_theta, N_theta) float64."""
    x = torch.as_tensor(np.array(inputs, dtype=float), dtype=DTYPE)
    y = torch.as_tensor(np.array(targets, dtype=float), dtype=DTYPE)
    if x.shape[0] == 0:
        raise ValueError("the Fisher sample set is empty (no expert sample with ||X|| > radius)")
    P = network.n_parameters
    F = torch.zeros(P, P, dtype=DTYPE)
    n_out = network.architecture.n_outputs
    for i in range(0, x.shape[0], chunk):
        xb, yb = x[i:i + chunk], y[i:i + chunk]
        g = network.vjp(xb, (network(xb) - yb) / n_out)  # (b, P)
        F.addmm_(g.T, g)
    return F / x.shape[0]


@torch.no_grad()
def constraint_value(network: CascadeForwardNet, theta: torch.Tensor | None = None) -> torch.Tensor:
    """``c(theta) = f(0; theta)`` (60,) [rad/s]: the raw output at zero tracking error."""
    if theta is not None:
        network.set_theta(theta)
    return network(torch.zeros(1, network.architecture.n_inputs, dtype=DTYPE))[0]


@torch.no_grad()
def constraint_jacobian(network: CascadeForwardNet) -> torch.Tensor:
    """``d f(0; theta) / d theta`` (60, N_theta) at the network's current weights."""
    return network.jacobian(torch.zeros(1, network.architecture.n_inputs, dtype=DTYPE))[0]


@dataclass(frozen=True)
class ProjectionResult:
    """Outcome of :func:`fisher_projection`.

    Attributes:
        theta: the projected parameters ``theta_z``.
        constraint_norm: ``||f(0; theta_z)||_2`` [rad/s].
        fisher_distance: ``sqrt((theta_z - theta_0)^T F (theta_z - theta_0))``.
        euclidean_distance: ``||theta_z - theta_0||_2``.
        iterations: SQP iterations. converged: ``constraint_norm <= tol``.
        damping: the absolute ``lambda`` added to the metric. wall_s: wall time [s].
        metric: ``"fisher"`` or ``"euclidean"``.
    """

    theta: torch.Tensor
    constraint_norm: float
    fisher_distance: float
    euclidean_distance: float
    iterations: int
    converged: bool
    damping: float
    wall_s: float
    metric: str
    history: tuple[float, ...] = ()

    def summary(self) -> dict[str, Any]:
        return {"constraint_norm": self.constraint_norm, "fisher_distance": self.fisher_distance,
                "euclidean_distance": self.euclidean_distance, "iterations": self.iterations,
                "converged": self.converged, "damping": self.damping, "wall_s": self.wall_s, "metric": self.metric}


class ProjectionError(RuntimeError):
    """The projection did not reach its tolerance; ``.result`` holds the best point found."""

    def __init__(self, message: str, result: "ProjectionResult") -> None:
        super().__init__(message)
        self.result = result


@torch.no_grad()
def fisher_projection(network: CascadeForwardNet, fisher: torch.Tensor | None, *, metric: str = "fisher",
                      damping: float = 1e-6, tol: float = 1e-10, max_iterations: int = 50,
                      max_backtracks: int = 30) -> ProjectionResult:
    """Project the network's weights onto ``f(0; theta) = 0`` (see the module docstring).

    Args:
        network: its current weights are ``theta_0``; on return it holds ``theta_z``.
        fisher: ``F`` (N_theta, N_theta), needed for the reported Fisher distance in both metrics.
        metric: ``"fisher"`` (``M = F + lambda I``) or ``"euclidean"`` (``M = I``, the commented-out
            alternative of the reference, kept for comparison).
        damping: ``lambda`` relative to the mean eigenvalue ``tr(F) / N_theta``.
        tol: required ``||f(0; theta_z)||_2`` [rad/s].

    Raises :class:`ProjectionError` (naming the reached norm) when ``tol`` is not met within
    ``max_iterations``; the network then keeps the best weights found.
    """
    if metric not in ("fisher", "euclidean"):
        raise ValueError(f"metric must be 'fisher' or 'euclidean', got {metric!r}")
    t0 = time.perf_counter()
    theta0 = network.get_theta()
    P = theta0.numel()
    if fisher is not None and fisher.shape != (P, P):
        raise ValueError(f"Fisher matrix must be ({P}, {P}), got {tuple(fisher.shape)}")
    if metric == "fisher":
        if fisher is None:
            raise ValueError("the Fisher metric needs the Fisher matrix")
        if not (damping > 0):
            raise ValueError(f"damping must be positive (F is rank-deficient), got {damping}")
        lam = float(damping * torch.trace(fisher) / P)
        if not lam > 0:
            raise ValueError("the Fisher matrix is zero: the projection metric is undefined")
        M = fisher.clone()
        M.diagonal().add_(lam)
        L = torch.linalg.cholesky(M)
        solve_M = lambda B: torch.cholesky_solve(B, L)  # noqa: E731
    else:
        lam = 0.0
        solve_M = lambda B: B  # noqa: E731

    theta = theta0.clone()
    c = constraint_value(network, theta)
    cn = float(torch.linalg.norm(c))
    history = [cn]
    it = 0
    while cn > tol and it < max_iterations:
        it += 1
        C = constraint_jacobian(network)  # (60,P) at theta
        MiCt = solve_M(C.T.contiguous())  # (P,60)
        S = C @ MiCt
        rhs = C @ (theta - theta0) - c
        nu = torch.linalg.solve(S, rhs[:, None])[:, 0]
        target = theta0 + MiCt @ nu
        step = target - theta
        s = 1.0
        for _ in range(max_backtracks):
            trial = theta + s * step
            c_trial = constraint_value(network, trial)
            cn_trial = float(torch.linalg.norm(c_trial))
            if np.isfinite(cn_trial) and cn_trial < cn:
                break
            s *= 0.5
        else:
            network.set_theta(theta)
            break
        theta, c, cn = trial, c_trial, cn_trial
        history.append(cn)
    network.set_theta(theta)
    d = theta - theta0
    fd = float(torch.sqrt(torch.clamp(d @ (fisher @ d), min=0.0))) if fisher is not None else float("nan")
    result = ProjectionResult(theta=theta, constraint_norm=cn, fisher_distance=fd,
                              euclidean_distance=float(torch.linalg.norm(d)), iterations=it,
                              converged=cn <= tol, damping=lam, wall_s=time.perf_counter() - t0, metric=metric,
                              history=tuple(history))
    if not result.converged:
        raise ProjectionError(f"the COIL projection reached ||f(0)|| = {cn:.3e} after {it} iterations, "
                              f"not the required {tol:.1e}", result)
    return result
