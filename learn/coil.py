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

Closed-form fallback. ``f(0; theta)`` is affine in the output layer ``V = [Wd, W2, b2]`` once the
hidden layer ``U = [W1, b1]`` is fixed (``f(0) = unscale(V phi_0(U))``), so when the SQP stalls (on
small data sets its linearised steps can overshoot the bilinear ``W2 h(0)`` term on every retry)
the projection solves, in closed form, the same metric problem over ``V`` alone with ``U`` held
(at ``theta_0`` and at the SQP's last point; the cheaper of the two in ``M`` wins), then removes
the round-off with minimum-norm ``V`` corrections. Exact up to rounding, whatever the processor;
it runs only when the SQP and its polishing missed ``tol``, so converged projections are unchanged.

Gauss-Newton metric (:func:`gauss_newton_projection`, a departure for conditioned networks). Over the
output layer the normalised training MSE is exactly quadratic, ``sum_o ||Phi v_o - y~_o||^2 / N``
(``Phi`` the data's features ``[x~, h, 1]``, ``v_o`` output row ``o``), so its Hessian
``H = Phi^T Phi / N`` is the metric of least MSE increase; every output row then solves the same
small problem, ``v_o = v0_o + (t_o 1 - P_c v0_o)^T (P_c H^-1 P_c^T)^-1 P_c H^-1`` (``P_c`` the
constrained inputs' features, ``t_o`` the internal output of ``f_o = 0``). Across the envelope's 15
independent conditions the empirical Fisher metric raised the training MSE 5-30x (and every run
diverged); this one 1.3x (``lab/NOTES.md``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from .network import DTYPE, CascadeForwardNet

__all__ = ["fisher_samples", "fisher_matrix", "fisher_factor", "constraint_value", "constraint_jacobian", "spanning_inputs",
           "fisher_projection", "gauss_newton_projection",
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


def _output_features(network: CascadeForwardNet, x: torch.Tensor) -> torch.Tensor:
    """The output layer's features ``phi = [x~, h, 1]`` (B, Q) of network inputs ``x`` (B, n_in): ``f`` is
    ``phi`` times the output layer's weights, the hidden layer held."""
    return network.hidden_terms(network.scale_inputs(x))[2]


def _constraint_inputs(network: CascadeForwardNet, at: torch.Tensor | None) -> torch.Tensor:
    """The network inputs (K, n_in) where the output must vanish (default: the origin, K = 1)."""
    if at is None:
        return torch.zeros(1, network.architecture.n_inputs, dtype=DTYPE)
    return torch.as_tensor(at, dtype=DTYPE).reshape(-1, network.architecture.n_inputs)


@torch.no_grad()
def constraint_value(network: CascadeForwardNet, theta: torch.Tensor | None = None, *,
                     at: torch.Tensor | None = None) -> torch.Tensor:
    """``c(theta) = f(0; theta)`` (60,) [rad/s]: the raw output at zero tracking error; with ``at``
    (K, n_in) network inputs, the outputs there stacked (60 K,) (a conditioned network: zero error
    in K flight conditions)."""
    if theta is not None:
        network.set_theta(theta)
    return network(_constraint_inputs(network, at)).reshape(-1)


@torch.no_grad()
def constraint_jacobian(network: CascadeForwardNet, *, at: torch.Tensor | None = None) -> torch.Tensor:
    """``d f(0; theta) / d theta`` (60, N_theta) at the network's current weights; with ``at``, the
    Jacobians of the K outputs stacked (60 K, N_theta) in the order of :func:`constraint_value`."""
    return network.jacobian(_constraint_inputs(network, at)).reshape(-1, network.n_parameters)


@torch.no_grad()
def spanning_inputs(network: CascadeForwardNet, inputs: np.ndarray | torch.Tensor, *, rtol: float = 1e-9) -> np.ndarray:
    """Indices of a subset of ``inputs`` (K, n_in) whose output-layer features ``phi = [x~, h, 1]``
    span those of all of them (pivoted QR, pivots above ``rtol`` times the largest): with the hidden
    layer held, ``f`` is affine in the output layer with the features as coefficients, so ``f = 0``
    at the subset gives ``f = 0`` at every input (to rounding). A piecewise-linear hidden layer over
    a low-dimensional set of conditions has few independent features (the envelope's: 15 of 79)."""
    from scipy.linalg import qr

    x = _constraint_inputs(network, inputs)
    phi = _output_features(network, x).numpy()
    _, R, piv = qr(phi.T, mode="economic", pivoting=True)
    d = np.abs(np.diag(R))
    return np.sort(piv[:int(np.sum(d > rtol * d[0]))]) if d.size and d[0] > 0 else piv[:0]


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
        output_layer_step: the SQP missed ``tol`` and the closed-form output-layer projection
            (module docstring) gave ``theta_z``.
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
    output_layer_step: bool = False

    def summary(self) -> dict[str, Any]:
        out = {"constraint_norm": self.constraint_norm, "fisher_distance": self.fisher_distance,
               "euclidean_distance": self.euclidean_distance, "iterations": self.iterations,
               "converged": self.converged, "damping": self.damping, "wall_s": self.wall_s, "metric": self.metric}
        if self.output_layer_step:  # only then: a converged SQP's record stays as it was
            out["output_layer_step"] = True
        return out


class ProjectionError(RuntimeError):
    """The projection did not reach its tolerance; ``.result`` holds the best point found."""

    def __init__(self, message: str, result: "ProjectionResult") -> None:
        super().__init__(message)
        self.result = result


class _SpectralMetric:
    """``M = F + lam I`` with ``F = W diag(s) W^T`` (W orthonormal, P x r): solves with
    ``M + mu I`` for any ``mu`` in ``O(P r)`` per column."""

    def __init__(self, W: torch.Tensor, s: torch.Tensor, lam: float) -> None:
        self.W, self.s, self.lam = W, s, lam

    @classmethod
    def from_factor(cls, G: torch.Tensor, lam_rel: float, metric: str) -> "_SpectralMetric":
        P = G.shape[1]
        if metric == "euclidean":
            return cls(torch.zeros(P, 0, dtype=DTYPE), torch.zeros(0, dtype=DTYPE), 1.0)
        s, U = torch.linalg.eigh(G @ G.T)  # G G^T = U diag(s) U^T, s = eigenvalues of F
        keep = s > s.max().clamp_min(0) * 1e-13
        s, U = s[keep], U[:, keep]
        W = (G.T @ U) / torch.sqrt(s)
        lam = float(lam_rel * s.sum() / P)
        if not lam > 0:
            raise ValueError("the Fisher matrix is zero: the projection metric is undefined")
        return cls(W, s, lam)

    @classmethod
    def from_dense(cls, F: torch.Tensor, lam_rel: float, metric: str) -> "_SpectralMetric":
        if metric == "euclidean":
            return cls(torch.zeros(F.shape[0], 0, dtype=DTYPE), torch.zeros(0, dtype=DTYPE), 1.0)
        s, V = torch.linalg.eigh(F)
        keep = s > s.max().clamp_min(0) * 1e-13
        lam = float(lam_rel * torch.trace(F) / F.shape[0])
        if not lam > 0:
            raise ValueError("the Fisher matrix is zero: the projection metric is undefined")
        return cls(V[:, keep], s[keep], lam)

    def solve(self, B: torch.Tensor, mu: float = 0.0) -> torch.Tensor:
        """``(M + mu I)^-1 B`` for B (P,) or (P,k)."""
        tau = self.lam + mu
        WtB = self.W.T @ B
        scale = 1.0 / (self.s + tau)
        inner = WtB * (scale[:, None] if B.ndim == 2 else scale)
        return self.W @ inner + (B - self.W @ WtB) / tau

    def gram(self, WtC: torch.Tensor, CCt: torch.Tensor, mu: float = 0.0) -> torch.Tensor:
        """``C (M + mu I)^-1 C^T`` from ``W^T C^T`` (r,k) and ``C C^T`` (k,k)."""
        tau = self.lam + mu
        scale = 1.0 / (self.s + tau)
        return WtC.T @ (WtC * scale[:, None]) + (CCt - WtC.T @ WtC) / tau

    def apply_transpose(self, C: torch.Tensor, WtC: torch.Tensor, nu: torch.Tensor, mu: float = 0.0) -> torch.Tensor:
        """``(M + mu I)^-1 C^T nu`` (P,) by matrix-vector products."""
        tau = self.lam + mu
        y = WtC @ nu
        return self.W @ (y / (self.s + tau)) + (C.T @ nu - self.W @ y) / tau

    def quad(self, d: torch.Tensor) -> float:
        """``d^T M d``."""
        Wd = self.W.T @ d
        return float(torch.sum(self.s * Wd * Wd) + self.lam * (d @ d))

    def fisher_quad(self, d: torch.Tensor) -> float:
        Wd = self.W.T @ d
        return float(torch.sum(self.s * Wd * Wd))


@torch.no_grad()
def fisher_factor(network: CascadeForwardNet, inputs: np.ndarray | torch.Tensor, targets: np.ndarray | torch.Tensor) -> torch.Tensor:
    """``G`` (|S|, N_theta) with ``F = G^T G``: rows ``g_k / sqrt(|S|)`` (see :func:`fisher_matrix`)."""
    x = torch.as_tensor(np.array(inputs, dtype=float), dtype=DTYPE)
    y = torch.as_tensor(np.array(targets, dtype=float), dtype=DTYPE)
    if x.shape[0] == 0:
        raise ValueError("the Fisher sample set is empty (no expert sample with ||X|| > radius)")
    g = network.vjp(x, (network(x) - y) / network.architecture.n_outputs)
    return g / np.sqrt(x.shape[0])


@torch.no_grad()
def fisher_projection(network: CascadeForwardNet, fisher: torch.Tensor | None = None, *,
                      fisher_factor: torch.Tensor | None = None, metric: str = "fisher",
                      damping: float = 1e-6, tol: float = 1e-10, max_iterations: int = 100,
                      polish_iterations: int = 10, output_layer_fallback: bool = True,
                      at: torch.Tensor | None = None, output_layer_only: bool = False) -> ProjectionResult:
    """Project the network's weights onto ``f(0; theta) = 0`` (see the module docstring).

    Args:
        network: its current weights are ``theta_0``; on return it holds ``theta_z``.
        fisher: ``F`` (N_theta, N_theta), or give ``fisher_factor`` ``G`` with ``F = G^T G``
            (:func:`fisher_factor`; much cheaper: no N_theta^2 matrix and an |S|-size eigenproblem).
        metric: ``"fisher"`` (``M = F + lambda I``) or ``"euclidean"`` (``M = I``, the commented-out
            alternative of the reference, kept for comparison).
        damping: ``lambda`` relative to the mean eigenvalue ``tr(F) / N_theta``.
        tol: required ``||f(0; theta_z)||_2`` [rad/s].
        output_layer_fallback: when the SQP misses ``tol``, finish with the closed-form
            output-layer projection (module docstring); False keeps the SQP's result (tests).
        at: network inputs (K, n_in) where the output must vanish (default: the origin); the
            constraint is then the 60 K stacked outputs, ``||c||`` their 2-norm. They must give
            independent constraint rows (:func:`spanning_inputs` picks such a subset).
        output_layer_only: skip the SQP: the closed-form output-layer projection with the hidden
            layer held at ``theta_0`` (exact for any number of inputs ``at``: the constraint is
            affine there).

    Globalisation: SQP steps on the exact penalty ``1/2 d^T M d + rho ||c||`` (``rho`` above twice
    the multiplier norm); a rejected step is retried with a proximal term ``mu ||theta - theta_j||^2``
    (``mu`` x10, Levenberg-style), an accepted one divides ``mu`` by 10. Stops when
    ``||c|| <= tol`` and the step is negligible, then polishes feasibility with minimum-``M``-norm
    corrections.

    Raises :class:`ProjectionError` (naming the reached norm) when ``tol`` is not met; the
    network then keeps the best weights found.
    """
    from .trainers import DEFAULT_THREADS, torch_threads

    with torch_threads(DEFAULT_THREADS):
        return _fisher_projection(network, fisher, fisher_factor=fisher_factor, metric=metric, damping=damping,
                                  tol=tol, max_iterations=max_iterations, polish_iterations=polish_iterations,
                                  output_layer_fallback=output_layer_fallback or output_layer_only, at=at,
                                  output_layer_only=output_layer_only)


def _fisher_projection(network, fisher, *, fisher_factor, metric, damping, tol, max_iterations,
                       polish_iterations, output_layer_fallback, at, output_layer_only) -> ProjectionResult:
    if metric not in ("fisher", "euclidean"):
        raise ValueError(f"metric must be 'fisher' or 'euclidean', got {metric!r}")
    if metric == "fisher" and not (damping > 0):
        raise ValueError(f"damping must be positive (F is rank-deficient), got {damping}")
    if at is not None:
        a = torch.as_tensor(at, dtype=DTYPE)
        if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] != network.architecture.n_inputs or not torch.all(torch.isfinite(a)):
            raise ValueError(f"the constraint inputs must be finite, of shape (K >= 1, {network.architecture.n_inputs}), "
                             f"got {tuple(a.shape)}")
    t0 = time.perf_counter()
    theta0 = network.get_theta()
    P = theta0.numel()
    if fisher is None and fisher_factor is None and metric == "fisher":
        raise ValueError("the Fisher metric needs the Fisher matrix or its factor")
    if fisher_factor is not None:
        if fisher_factor.ndim != 2 or fisher_factor.shape[1] != P:
            raise ValueError(f"Fisher factor must be (n, {P}), got {tuple(fisher_factor.shape)}")
        Mx = _SpectralMetric.from_factor(fisher_factor, damping, metric)
        Fm = Mx if metric == "fisher" else _SpectralMetric.from_factor(fisher_factor, 1.0, "fisher")
    else:
        if fisher is not None and fisher.shape != (P, P):
            raise ValueError(f"Fisher matrix must be ({P}, {P}), got {tuple(fisher.shape)}")
        Mx = _SpectralMetric.from_dense(fisher, damping, metric) if metric == "fisher" else \
            _SpectralMetric.from_factor(torch.zeros(1, P, dtype=DTYPE), damping, "euclidean")
        Fm = Mx if metric == "fisher" else (_SpectralMetric.from_dense(fisher, 1.0, "fisher") if fisher is not None else None)

    theta = theta0.clone()
    c = constraint_value(network, theta, at=at)
    cn = float(torch.linalg.norm(c))
    J = 0.0
    rho = 0.0
    mu = 0.0
    mu_floor = 1e-4 * (Mx.lam if metric == "fisher" else 1.0)
    history = [cn]
    it = 0
    rejected_when_feasible = 0
    C = constraint_jacobian(network, at=at)
    WtC, CCt = Mx.W.T @ C.T, C @ C.T  # per Jacobian; each mu then costs matrix-vector products
    while it < (0 if output_layer_only else max_iterations):
        it += 1
        r = theta - theta0
        q = Mx.solve(r, mu) if mu > 0 else torch.zeros_like(r)
        nu = torch.linalg.solve(Mx.gram(WtC, CCt, mu), (c - C @ r + mu * (C @ q))[:, None])[:, 0]
        d = -r + mu * q - Mx.apply_transpose(C, WtC, nu, mu)
        rho = max(rho, 2.0 * float(torch.linalg.norm(nu)))
        trial = theta + d
        c_t = constraint_value(network, trial, at=at)
        cn_t = float(torch.linalg.norm(c_t))
        J_t = 0.5 * Mx.quad(trial - theta0)
        phi, phi_t = J + rho * cn, J_t + rho * cn_t
        if np.isfinite(phi_t) and (phi_t < phi or (cn_t <= tol and cn_t < cn)):
            small = float(torch.linalg.norm(d)) <= 1e-9 * (1.0 + float(torch.linalg.norm(r)))
            theta, c, cn, J = trial, c_t, cn_t, J_t
            history.append(cn)
            pure = mu == 0.0
            mu = 0.0 if mu <= mu_floor else mu / 10.0
            C = constraint_jacobian(network, at=at)
            WtC, CCt = Mx.W.T @ C.T, C @ C.T
            rejected_when_feasible = 0
            if cn <= tol and (small or (pure and abs(phi - phi_t) <= 1e-6 * max(phi, 1e-300))):
                break
        else:
            network.set_theta(theta)
            if cn <= tol:  # feasible and no further decrease of the penalty: done
                rejected_when_feasible += 1
                if rejected_when_feasible >= 3:
                    break
            mu = mu_floor if mu == 0.0 else mu * 10.0
            if mu > 1e12 * max(Mx.lam, 1.0) * max(float(Mx.s.max()) if Mx.s.numel() else 1.0, 1.0):
                break
    # feasibility polishing: minimum-M-norm corrections
    for _ in range(0 if output_layer_only else polish_iterations):
        if cn <= tol:
            break
        Z = Mx.solve(C.T.contiguous())
        d = -Z @ torch.linalg.solve(C @ Z, c[:, None])[:, 0]
        c_t = constraint_value(network, theta + d, at=at)
        cn_t = float(torch.linalg.norm(c_t))
        if not cn_t < cn:
            network.set_theta(theta)
            break
        theta, c, cn = theta + d, c_t, cn_t
        history.append(cn)
        C = constraint_jacobian(network, at=at)
    fallback = False
    if cn > tol and output_layer_fallback:
        best = _output_layer_projection(network, Mx, theta0, [theta0] if torch.equal(theta, theta0) else [theta0, theta], tol,
                                        at=at)
        if best is not None:
            theta, cn, fallback = best[0], best[1], True
            history.append(cn)
    network.set_theta(theta)
    d = theta - theta0
    fd = float(np.sqrt(max(Fm.fisher_quad(d), 0.0))) if Fm is not None else float("nan")
    result = ProjectionResult(theta=theta, constraint_norm=cn, fisher_distance=fd,
                              euclidean_distance=float(torch.linalg.norm(d)), iterations=it,
                              converged=cn <= tol, damping=Mx.lam if metric == "fisher" else 0.0,
                              wall_s=time.perf_counter() - t0, metric=metric, history=tuple(history),
                              output_layer_step=fallback)
    if not result.converged:
        raise ProjectionError(f"the COIL projection reached ||f(0)|| = {cn:.3e} after {it} iterations, "
                              f"not the required {tol:.1e}", result)
    return result


@torch.no_grad()
def gauss_newton_projection(network: CascadeForwardNet, inputs: np.ndarray | torch.Tensor, *,
                            at: torch.Tensor | None = None, damping: float = 1e-6, tol: float = 1e-10,
                            corrections: int = 5) -> ProjectionResult:
    """Project the output layer (hidden layer held) onto ``f(at) = 0`` in the Gauss-Newton metric of
    the training MSE over ``inputs`` (N, n_in) (module docstring), ``H + lambda I`` with ``lambda =
    damping * tr(H) / Q``. ``at`` must give independent constraints (:func:`spanning_inputs`).
    Raises :class:`ProjectionError` when ``tol`` is not met."""
    t0 = time.perf_counter()
    if not damping > 0:
        raise ValueError(f"damping must be positive, got {damping}")
    a = _constraint_inputs(network, at)
    if a.ndim != 2 or a.shape[0] < 1 or not torch.all(torch.isfinite(a)):
        raise ValueError(f"the constraint inputs must be finite, of shape (K >= 1, {network.architecture.n_inputs}), "
                         f"got {tuple(a.shape)}")
    x = torch.as_tensor(np.array(inputs, dtype=float), dtype=DTYPE)
    phi, Pc = _output_features(network, x), _output_features(network, a)
    H = phi.T @ phi / phi.shape[0]
    lam = float(damping * torch.trace(H) / H.shape[0])
    H = H + lam * torch.eye(H.shape[0], dtype=DTYPE)
    theta0 = network.get_theta()
    U, V0 = network.structured_from_theta(theta0)
    target = -1.0 - network.output_gain * network.output_min  # internal output of f = 0, per output row
    HiPt = torch.linalg.solve(H, Pc.T)
    V = V0 + (target[:, None] - V0 @ Pc.T) @ torch.linalg.solve(Pc @ HiPt, HiPt.T)
    for _ in range(corrections):  # round-off: minimum-norm corrections of the rows
        network.set_theta(network.theta_from_structured(U, V))
        c = constraint_value(network, at=a)
        if float(torch.linalg.norm(c)) <= tol:
            break
        resid = (V @ Pc.T) - target[:, None]
        V = V - resid @ torch.linalg.solve(Pc @ Pc.T, Pc)
    theta = network.theta_from_structured(U, V)
    network.set_theta(theta)
    cn = float(torch.linalg.norm(constraint_value(network, at=a)))
    dV = V - V0
    result = ProjectionResult(theta=theta, constraint_norm=cn, fisher_distance=float("nan"),
                              euclidean_distance=float(torch.linalg.norm(theta - theta0)), iterations=0,
                              converged=cn <= tol, damping=lam, wall_s=time.perf_counter() - t0, metric="gauss-newton",
                              history=(float(torch.sqrt(torch.sum((dV @ H) * dV))),), output_layer_step=True)
    if not result.converged:
        raise ProjectionError(f"the Gauss-Newton projection reached ||f|| = {cn:.3e}, not the required {tol:.1e}", result)
    return result


def _output_layer_projection(network: CascadeForwardNet, Mx: _SpectralMetric, theta0: torch.Tensor,
                             starts: list[torch.Tensor], tol: float, corrections: int = 5, *,
                             at: torch.Tensor | None = None) -> tuple[torch.Tensor, float] | None:
    """The closed-form fallback (module docstring): for each start, hold its hidden layer ``U``
    and solve ``min 1/2 e^T M e`` (``e = theta - theta_0``) s.t. ``f(0) = 0`` over the output layer
    (exact: the constraint is affine in it), as a KKT system with the held ``U`` as extra equality
    rows; then minimum-Euclidean-norm output-layer corrections remove the round-off. Returns the
    feasible ``(theta, ||f(0)||)`` of least ``M`` cost, or None when no start reaches ``tol``."""
    n_u = network.n_hidden_block
    P = theta0.numel()
    best: tuple[float, torch.Tensor, float] | None = None
    for start in starts:
        constraint_value(network, start, at=at)
        C_v = constraint_jacobian(network, at=at)[:, n_u:]
        # KKT rows: e_U = start_U - theta0_U (held), C_v e_V = C_v (start_V - theta0_V) - c(start)
        A = torch.zeros(n_u + C_v.shape[0], P, dtype=DTYPE)
        A[:n_u, :n_u] = torch.eye(n_u, dtype=DTYPE)
        A[n_u:, n_u:] = C_v
        e_start = start - theta0
        rhs = torch.cat([e_start[:n_u], C_v @ e_start[n_u:] - constraint_value(network, start, at=at)])
        Z = Mx.solve(A.T.contiguous())
        try:
            e = Z @ torch.linalg.solve(A @ Z, rhs[:, None])[:, 0]
        except RuntimeError:  # a singular KKT matrix: this start gives nothing
            continue
        theta = torch.cat([start[:n_u], theta0[n_u:] + e[n_u:]])
        if not torch.all(torch.isfinite(theta)):
            continue
        c = constraint_value(network, theta, at=at)
        for _ in range(corrections):  # C_v C_v^T is diagonal and >= 1/gain^2: well conditioned
            if float(torch.linalg.norm(c)) <= tol:
                break
            C_v = constraint_jacobian(network, at=at)[:, n_u:]
            theta = torch.cat([theta[:n_u], theta[n_u:] - C_v.T @ torch.linalg.solve(C_v @ C_v.T, c[:, None])[:, 0]])
            c = constraint_value(network, theta, at=at)
        cn = float(torch.linalg.norm(c))
        cost = 0.5 * Mx.quad(theta - theta0)
        if cn <= tol and np.isfinite(cost) and (best is None or cost < best[0]):
            best = (cost, theta, cn)
    return None if best is None else (best[1], best[2])
