"""Trainers for :class:`~learn.network.CascadeForwardNet`.

* :class:`BayesianLMTrainer` (default): Bayesian-regularised Levenberg-Marquardt, the equivalent
  of MATLAB ``trainbr`` (``reference_learning.md`` section 1.3). It minimises
  ``F = beta E_D + alpha E_W`` with ``E_D`` the sum of squared 'standard'-normalised errors
  (errors in the output ``mapminmax`` units, ``2 e / range``) over the training subset and
  ``E_W = ||theta||^2``. Each epoch: one Gauss-Newton matrix ``J^T J`` at the current weights,
  then steps ``(beta J^T J + (alpha + mu) I) dtheta = -(beta J^T e + alpha theta)`` with ``mu``
  raised by ``mu_inc`` until ``F`` falls (then lowered by ``mu_dec``), then the evidence updates
  ``gamma = N_theta - alpha tr((beta J^T J + alpha I)^-1)`` (= ``N_theta - 2 alpha tr(H^-1)`` with
  the Hessian ``H = 2 beta J^T J + 2 alpha I`` of ``F``), ``alpha = gamma / (2 E_W)``,
  ``beta = (n_e - gamma) / (2 E_D)``.

  ``J`` is never formed (it would be ``N 60 x N_theta``, 2.6 GB on the paper's set). The output
  layer enters ``J^T J`` as ``I_60 (x) Phi`` (``Phi = sum phi phi^T`` over samples, ``phi = [x~, h, 1]``),
  the hidden block as ``(W2^T W2) (.) sum A A^T`` and the coupling as ``W2 (x) sum phi A^T``; the
  linear solves and the trace use the Schur complement on the small hidden block
  (``H 13`` unknowns), so an epoch costs a few ``N x (13 H)^2`` products and no ``N_theta^3``
  factorisation.
The first-order trainers (Adam, L-BFGS), measured worse, are ``lab.trainers.FirstOrderTrainer``.

Trainers re-initialise the weights from their ``rng`` (as MATLAB's ``init`` before every ``train``),
draw a fresh 80/10/10 random split, and are deterministic given ``rng``.
"""
from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch

from .network import DTYPE, CascadeForwardNet

__all__ = ["BayesianLMTrainer", "TrainingReport", "random_split", "normalised_mse", "torch_generator"]


#: Torch intra-op threads used while training (env ``FWUAV_TORCH_THREADS``). The matrices here are
#: small (<= 800 x 800); on a shared 2-core machine one thread was 3-60x faster than two (spin-waits).
DEFAULT_THREADS = int(os.environ.get("FWUAV_TORCH_THREADS", "1"))


@contextlib.contextmanager
def torch_threads(n: int | None):
    """Temporarily set ``torch.set_num_threads(n)`` (None: leave as is)."""
    if n is None:
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(max(1, int(n)))
    try:
        yield
    finally:
        torch.set_num_threads(old)


def torch_generator(rng: np.random.Generator) -> torch.Generator:
    """A ``torch.Generator`` seeded from one draw of ``rng`` (no global seeding)."""
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    g = torch.Generator()
    g.manual_seed(int(rng.integers(0, 2**63 - 1)))
    return g


def random_split(n: int, fractions: tuple[float, float, float], rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``dividerand``: random train/validation/test indices; the validation and test sizes are
    rounded, the training subset takes the rest."""
    f = np.asarray(fractions, dtype=float)
    if f.shape != (3,) or np.any(f < 0) or not np.isclose(f.sum(), 1.0) or f[0] <= 0:
        raise ValueError(f"split fractions must be 3 non-negative numbers summing to 1 with a positive training share, got {fractions}")
    perm = rng.permutation(n)
    n_val, n_test = int(round(f[1] * n)), int(round(f[2] * n))
    n_train = n - n_val - n_test
    if n_train < 1:
        raise ValueError(f"{n} samples leave no training subset with split {fractions}")
    return np.sort(perm[:n_train]), np.sort(perm[n_train:n_train + n_val]), np.sort(perm[n_train + n_val:])


def normalised_mse(network: CascadeForwardNet, inputs: np.ndarray | torch.Tensor, targets: np.ndarray | torch.Tensor) -> float:
    """MATLAB ``perform`` with ``normalization = 'standard'``: the mean over samples and outputs
    of ``(2 (y - t) / range_t)^2``, ranges from the network's output scaling."""
    x = torch.as_tensor(np.array(inputs, dtype=float), dtype=DTYPE)
    t = torch.as_tensor(np.array(targets, dtype=float), dtype=DTYPE)
    with torch.no_grad():
        e = (network(x) - t) * network.output_gain
    return float(torch.mean(e * e))


@dataclass(frozen=True)
class TrainingReport:
    """Outcome of one training run.

    Attributes:
        trainer: trainer name.
        epochs: epochs run.
        stop_reason: why it stopped ("epochs", "mu_max", "min_grad").
        train_mse, val_mse, test_mse: normalised MSE on the subsets at the end (NaN when empty).
        wall_s: wall time [s].
        per_epoch: per-epoch records (normalised training MSE and trainer internals).
    """

    trainer: str
    epochs: int
    stop_reason: str
    train_mse: float
    val_mse: float
    test_mse: float
    wall_s: float
    per_epoch: tuple[dict[str, float], ...] = field(default_factory=tuple)

    def to_dict(self) -> dict[str, Any]:
        return {"trainer": self.trainer, "epochs": self.epochs, "stop_reason": self.stop_reason,
                "train_mse": self.train_mse, "val_mse": self.val_mse, "test_mse": self.test_mse,
                "wall_s": self.wall_s, "per_epoch": list(self.per_epoch)}


def _prepare(network: CascadeForwardNet, inputs, targets) -> tuple[torch.Tensor, torch.Tensor]:
    if not bool(network.configured):
        raise RuntimeError("the network's scalings are not configured; call network.configure(inputs, targets) first")
    x = torch.as_tensor(np.array(inputs, dtype=float) if not isinstance(inputs, torch.Tensor) else inputs, dtype=DTYPE)
    t = torch.as_tensor(np.array(targets, dtype=float) if not isinstance(targets, torch.Tensor) else targets, dtype=DTYPE)
    if x.ndim != 2 or x.shape[1] != network.architecture.n_inputs:
        raise ValueError(f"inputs must have shape (N, {network.architecture.n_inputs}), got {tuple(x.shape)}")
    if t.shape != (x.shape[0], network.architecture.n_outputs):
        raise ValueError(f"targets must have shape ({x.shape[0]}, {network.architecture.n_outputs}), got {tuple(t.shape)}")
    if not (torch.all(torch.isfinite(x)) and torch.all(torch.isfinite(t))):
        raise ValueError("training data contain non-finite values")
    return x, t


def _subset_mse(network, xt, tt, idx) -> float:
    if len(idx) == 0:
        return float("nan")
    with torch.no_grad():
        e = network.forward_internal(xt[idx]) - tt[idx]
    return float(torch.mean(e * e))


class _Trainer:
    """What every trainer shares: the ``fit`` entry point (torch threads) and the start of a fit
    (prepared tensors, the random 80/10/10 split, fresh weights, scaled training data)."""

    threads: int | None

    def fit(self, network: CascadeForwardNet, inputs: np.ndarray | torch.Tensor, targets: np.ndarray | torch.Tensor, *,
            rng: np.random.Generator, initialise: bool = True,
            callback: Callable[[int, dict[str, float]], None] | None = None) -> TrainingReport:
        """Train ``network`` in place on ``inputs`` (N,12) -> ``targets`` (N,60) [rad/s]."""
        with torch_threads(self.threads):
            return self._fit(network, inputs, targets, rng=rng, initialise=initialise, callback=callback)

    def _start(self, network, inputs, targets, *, rng, initialise):
        x, t = _prepare(network, inputs, targets)
        gen = torch_generator(rng)
        tr, va, te = random_split(x.shape[0], self.split, rng)
        if initialise:
            network.initialise(gen)
        with torch.no_grad():
            xt_all, tt_all = network.scale_inputs(x), network.scale_targets(t)
        return x, t, gen, (tr, va, te), xt_all, tt_all


class BayesianLMTrainer(_Trainer):
    """Bayesian-regularised Levenberg-Marquardt (MATLAB ``trainbr``), see the module docstring.

    Args:
        epochs: LM epochs (25 in the paper).
        mu, mu_dec, mu_inc, mu_max: LM damping and its adaptation (toolbox defaults).
        min_grad: stop when ``||grad F|| < min_grad``.
        split: train/validation/test fractions; only the training subset is fitted (the
            others are monitored, ``max_fail = 0``).
        bayesian: False keeps ``alpha = 0, beta = 1`` (plain ``trainlm``).
        threads: torch threads during the fit (None: unchanged).
    """

    name = "trainbr"

    def __init__(self, *, epochs: int = 25, mu: float = 0.005, mu_dec: float = 0.1, mu_inc: float = 10.0,
                 mu_max: float = 1e10, min_grad: float = 1e-7, split: tuple[float, float, float] = (0.8, 0.1, 0.1),
                 bayesian: bool = True, threads: int | None = DEFAULT_THREADS) -> None:
        if epochs < 0 or int(epochs) != epochs:
            raise ValueError(f"epochs must be a non-negative integer, got {epochs}")
        if not (mu > 0 and 0 < mu_dec < 1 < mu_inc and mu_max > mu):
            raise ValueError(f"need mu > 0, 0 < mu_dec < 1 < mu_inc, mu_max > mu; got {mu}, {mu_dec}, {mu_inc}, {mu_max}")
        self.epochs, self.mu, self.mu_dec, self.mu_inc, self.mu_max = int(epochs), float(mu), float(mu_dec), float(mu_inc), float(mu_max)
        self.min_grad, self.split, self.bayesian = float(min_grad), tuple(split), bool(bayesian)
        self.threads = threads

    def hyperparameters(self) -> dict[str, Any]:
        return {"trainer": self.name, "epochs": self.epochs, "mu": self.mu, "mu_dec": self.mu_dec, "mu_inc": self.mu_inc,
                "mu_max": self.mu_max, "min_grad": self.min_grad, "split": list(self.split), "bayesian": self.bayesian}

    def _fit(self, network, inputs, targets, *, rng, initialise, callback) -> TrainingReport:
        t_start = time.perf_counter()
        x, t, gen, (tr, va, te), xt_all, tt_all = self._start(network, inputs, targets, rng=rng, initialise=initialise)
        xt, tt = xt_all[tr], tt_all[tr]
        ni, H = network.architecture.n_inputs, network.hidden
        P = network.n_parameters
        n_err = tt.numel()
        U, V = network.structured_from_theta(network.get_theta())

        def residual(U, V):
            a = xt @ U[:, :ni].T + U[:, ni]
            h = torch.nn.functional.leaky_relu(a, network.architecture.leaky_slope)
            return xt @ V[:, :ni].T + h @ V[:, ni:ni + H].T + V[:, -1] - tt

        def sq(U, V):
            return float(torch.sum(U * U) + torch.sum(V * V))

        with torch.no_grad():
            e = residual(U, V)
            ssE, ssX = float(torch.sum(e * e)), sq(U, V)
            if self.bayesian:
                gamma = float(P)
                alpha = 1.0 if ssX == 0 else gamma / (2 * ssX)
                beta = max(n_err - gamma, 1.0) / (2 * ssE) if ssE > 0 else 1.0
            else:
                gamma, alpha, beta = float(P), 0.0, 1.0
            perf = beta * ssE + alpha * ssX
            mu = self.mu
            records: list[dict[str, float]] = []
            stop = "epochs"
            epoch = 0
            for epoch in range(1, self.epochs + 1):
                sysm = _GaussNewtonSystem(network, xt, U, V, e)
                gV = beta * sysm.gV + alpha * V
                gU = beta * sysm.gU + alpha * U
                grad_norm = 2.0 * float(torch.sqrt(torch.sum(gV * gV) + torch.sum(gU * gU)))
                if grad_norm < self.min_grad:
                    stop = "min_grad"
                    epoch -= 1
                    break
                accepted = False
                while mu <= self.mu_max:
                    dU, dV = sysm.solve(beta, alpha + mu, -gU, -gV)
                    U2, V2 = U + dU, V + dV
                    e2 = residual(U2, V2)
                    ssE2, ssX2 = float(torch.sum(e2 * e2)), sq(U2, V2)
                    perf2 = beta * ssE2 + alpha * ssX2
                    if np.isfinite(perf2) and perf2 < perf:
                        U, V, e, ssE, ssX = U2, V2, e2, ssE2, ssX2
                        mu *= self.mu_dec
                        accepted = True
                        break
                    mu *= self.mu_inc
                if self.bayesian and accepted:
                    gamma = P - alpha * sysm.trace_inverse(beta, alpha) if alpha > 0 else float(P)
                    alpha = 1.0 if ssX == 0 else gamma / (2 * ssX)
                    beta = max(n_err - gamma, 1.0) / (2 * ssE) if ssE > 0 else beta
                perf = beta * ssE + alpha * ssX
                rec = {"epoch": epoch, "mse": ssE / n_err, "mu": mu, "alpha": alpha, "beta": beta, "gamma": gamma}
                records.append(rec)
                if callback is not None:
                    callback(epoch, rec)
                if not accepted:
                    stop = "mu_max"
                    break
            network.set_theta(network.theta_from_structured(U, V))
        return TrainingReport(
            trainer=self.name, epochs=epoch, stop_reason=stop,
            train_mse=_subset_mse(network, xt_all, tt_all, tr), val_mse=_subset_mse(network, xt_all, tt_all, va),
            test_mse=_subset_mse(network, xt_all, tt_all, te), wall_s=time.perf_counter() - t_start,
            per_epoch=tuple(records),
        )  # fmt: skip


class _GaussNewtonSystem:
    """``J^T J`` and ``J^T e`` of the internal outputs at fixed weights, in structured form, and
    solves of ``(beta J^T J + lam I) x = r`` for any ``lam`` by the Schur complement on the hidden
    block.

    Output block ``A = beta I_60 (x) Phi + lam I``: with ``Phi = E diag(l) E^T`` once per epoch,
    ``A^-1 = I (x) E diag(1/(beta l + lam)) E^T``. Coupling ``B[(o,q),(k,m)] = beta W2[o,k] C[q,k,m]``
    with ``C = sum_n phi_n A_n^T``; hence ``B^T A^-1 B = beta^2 (W2^T W2 (x) 1) (.) C~^T diag(w) C~``
    with ``C~ = E^T C`` and ``w = 1/(beta l + lam)``: no 60-fold product is ever formed.
    """

    def __init__(self, network: CascadeForwardNet, xt: torch.Tensor, U: torch.Tensor, V: torch.Tensor, e: torch.Tensor) -> None:
        ni, H, no = network.architecture.n_inputs, network.hidden, network.architecture.n_outputs
        a = xt @ U[:, :ni].T + U[:, ni]
        slope = torch.where(a >= 0, torch.ones_like(a), torch.full_like(a, network.architecture.leaky_slope))
        one = torch.ones(xt.shape[0], 1, dtype=DTYPE)
        phi = torch.cat([xt, a * slope, one], 1)  # (N,Q)
        psi = torch.cat([xt, one], 1)  # (N,13)
        A = (slope[:, :, None] * psi[:, None, :]).reshape(xt.shape[0], -1)  # (N, H*13)
        self.W2 = V[:, ni:ni + H]
        self.H, self.m, self.no = H, ni + 1, no
        self.Q, self.nU = phi.shape[1], A.shape[1]
        # phi = U diag(sig) E^T (thin SVD): Phi = E diag(sig^2) E^T, and the hidden-block Jacobian
        # splits into its part outside span(phi) (A_perp) and its coordinates inside (UA), so that
        # the Schur complement is assembled from PSD pieces (no cancellation; the Hadamard product
        # with W2^T W2 keeps it PSD by the Schur product theorem).
        Uphi, sig, Eh = torch.linalg.svd(phi, full_matrices=False)
        self.E = Eh.T
        self.lam_phi = sig * sig
        UA = Uphi.T @ A  # (Q, nU)
        A_perp = A - Uphi @ UA
        self.N_perp = A_perp.T @ A_perp
        self.UA = UA
        G = self.W2.T @ self.W2
        self.Gk = G.repeat_interleave(self.m, 0).repeat_interleave(self.m, 1)  # (nU,nU)
        self.JJ_UU = (A.T @ A) * self.Gk
        self.C = (phi.T @ A).reshape(self.Q, H, self.m)
        self.Ct = sig[:, None] * UA  # E^T C, (Q, nU) in the eigenbasis of Phi
        self.gV = e.T @ phi  # (60,Q)
        self.gU = ((e @ self.W2) * slope).T @ psi  # (H,13)

    def _schur(self, beta: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
        w = 1.0 / (beta * self.lam_phi + lam)
        eps = lam / beta
        Nmat = self.N_perp + (self.UA.T * (eps / (self.lam_phi + eps))) @ self.UA
        S = beta * self.Gk * Nmat
        S.diagonal().add_(lam)
        L, info = torch.linalg.cholesky_ex(S)
        jitter = 1e-15 * float(S.diagonal().mean())
        while int(info) != 0:  # round-off only (S is PD analytically): add a tiny diagonal
            S.diagonal().add_(jitter)
            jitter *= 10.0
            L, info = torch.linalg.cholesky_ex(S)
        return w, L

    def _apply_Ainv(self, r: torch.Tensor, w: torch.Tensor) -> torch.Tensor:  # r (60,Q)
        return ((r @ self.E) * w) @ self.E.T

    def solve(self, beta: float, lam: float, rU: torch.Tensor, rV: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        w, LS = self._schur(beta, lam)
        y = self._apply_Ainv(rV, w)
        Bt_y = beta * torch.einsum("qkm,qk->km", self.C, y.T @ self.W2).reshape(-1)
        xU = torch.cholesky_solve((rU.reshape(-1) - Bt_y)[:, None], LS)[:, 0].reshape(self.H, self.m)
        Z = torch.einsum("qkm,km->qk", self.C, xU)  # B xU = beta W2 Z^T
        xV = y - self._apply_Ainv(beta * self.W2 @ Z.T, w)
        return xU, xV

    def trace_inverse(self, beta: float, lam: float) -> float:
        """``tr((beta J^T J + lam I)^-1) = tr(A^-1) + tr(S^-1 (I + B^T A^-2 B))``."""
        w, LS = self._schur(beta, lam)
        Sinv = torch.cholesky_inverse(LS)
        BtA2B = beta * beta * self.Gk * ((self.Ct.T * (w * w)) @ self.Ct)
        return float(self.no * torch.sum(w) + torch.sum(Sinv * BtA2B) + torch.trace(Sinv))
