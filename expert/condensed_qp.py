"""The QP of a Gauss-Newton step condensed over the shooting nodes, and a dense QP solver for it.

The SQP's QP (:mod:`expert.sqp`) has the variables ``d = (d_k, d_z)``: the kept ones ``d_k`` (the
MPC's 120 slopes: bounded, in the linear equalities) and the eliminated ones ``d_z`` (the 300 node
and integral coordinates: unbounded, in no linear equality). Its linearised defects
``c + C_k d_k + C_z d_z = 0`` have a square block ``C_z`` that is lower triangular with a nonzero
diagonal (node ``j``'s defect rows hold ``+I`` on node ``j`` and the segment map's Jacobian on node
``j - 1``), so they fix ``d_z = a + B d_k`` with ``a = -C_z^-1 c`` and ``B = -C_z^-1 C_k`` (one
triangular solve, the forward recursion over the nodes). Substituted into the objective, the QP in
``d_k`` alone has the Hessian ``H_kk + H_kz B + B^T H_zk + B^T H_zz B`` and the gradient
``g_k + H_kz a + B^T (H_zz a + g_z)`` (:func:`condense`). It is the same QP, so it has the same
solution; the defect multipliers follow from the eliminated variables' stationarity,
``C_z^T lam = -(H_zk d_k + H_zz d_z + g_z)`` (a second triangular solve).

A parameter ``p`` that enters the defects linearly, ``c(p) = c + C_p p`` (the real-time iteration's
deviation of the measured initial state from the predicted one), makes ``a`` and the condensed
gradient affine in ``p``: :func:`condense` prepares both parts, :meth:`CondensedQP.solve` takes ``p``.

:func:`solve_box_qp` solves the dense condensed QP (``min 1/2 x^T H x + g^T x``, ``E x = e``,
``lower <= x <= upper``, every bound finite) by a primal-dual interior point method with
Mehrotra's predictor-corrector: per iteration one Cholesky factorisation of ``H + D`` (``D`` the
diagonal of the bound barrier) and one of the small Schur complement of the equalities.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Iterator

import numpy as np
from scipy.linalg import cho_factor, cho_solve, solve_triangular

__all__ = ["CondensedQP", "condense", "solve_box_qp", "BoxQPResult", "one_blas_thread"]

_FRACTION_TO_BOUNDARY = 0.99
_CONTROLLER: list = []


@contextlib.contextmanager
def one_blas_thread() -> Iterator[None]:
    """Run the block on one BLAS thread. The condensing and the QP are matrix products and
    factorisations of a few hundred rows, which OpenBLAS splits over its threads; on a machine whose
    cores are busy its spinning threads made them 3-10x slower (measured, ``docs/expert.md``)."""
    from threadpoolctl import ThreadpoolController

    if not _CONTROLLER:
        _CONTROLLER.append(ThreadpoolController())
    with _CONTROLLER[0].limit(limits=1, user_api="blas"):
        yield


@dataclass(frozen=True)
class BoxQPResult:
    """The end of :func:`solve_box_qp`: ``x`` (n,), equality multipliers ``y`` (m,) (``H x + g + E^T y
    - z_l + z_u = 0``), ``ok`` (converged to the tolerance), ``iterations``, ``status`` text."""

    x: np.ndarray
    y: np.ndarray
    ok: bool
    iterations: int
    status: str


def solve_box_qp(H: np.ndarray, g: np.ndarray, E: np.ndarray, e: np.ndarray, lower: np.ndarray,
                 upper: np.ndarray, *, tolerance: float = 1e-10, max_iterations: int = 60) -> BoxQPResult:
    """``min 1/2 x^T H x + g^T x`` s.t. ``E x = e``, ``lower <= x <= upper`` (module docstring).

    ``H`` (n, n) symmetric positive definite, ``E`` (m, n) of full row rank, the bounds finite with
    ``lower < upper`` (a variable with ``lower == upper`` is refused: fix it before). Converged when
    the dual and primal residuals (relative to ``1 + max|g|`` and ``1 + max|e|``) and the mean
    complementarity (relative to ``1 + max|g|``) are below ``tolerance``, the dual residual above
    that by at most its round-off bound ``n eps (|H| |x| + |E|^T |y| + z)``: a Hessian of 1e14, as
    the Gauss-Newton model's at nearly zero node residuals, leaves round-off far above 1e-10 of
    ``|g|`` in ``H x``.
    """
    n = len(g)
    if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper)) and np.all(upper > lower)):
        raise ValueError("solve_box_qp needs finite bounds with lower < upper")
    scale_d = 1.0 + float(np.max(np.abs(g)))
    H_abs, E_abs = np.abs(H), np.abs(E)
    eps_n = n * np.finfo(float).eps
    scale_p = 1.0 + (float(np.max(np.abs(e))) if len(e) else 0.0)
    x = 0.5 * (lower + upper)
    y = np.zeros(len(e))
    zl = np.ones(n)
    zu = np.ones(n)
    for it in range(max_iterations):
        sl, su = x - lower, upper - x
        rd = H @ x + g + E.T @ y - zl + zu
        rp = E @ x - e
        mu = float((sl @ zl + su @ zu) / (2 * n))
        round_off = eps_n * (H_abs @ np.abs(x) + E_abs.T @ np.abs(y) + zl + zu)
        if (np.all(np.abs(rd) <= tolerance * scale_d + round_off) and (not len(e) or np.max(np.abs(rp)) <= tolerance * scale_p)
                and mu <= tolerance * scale_d):
            return BoxQPResult(x, y, True, it, "converged")
        K = H + np.diag(zl / sl + zu / su)
        try:
            factor = cho_factor(K, lower=True, check_finite=False)
        except np.linalg.LinAlgError:
            return BoxQPResult(x, y, False, it, "not positive definite")
        KiE = cho_solve(factor, E.T, check_finite=False)
        S = E @ KiE
        S_factor = cho_factor(S, lower=True, check_finite=False) if len(e) else None

        def newton(rcl: np.ndarray, rcu: np.ndarray) -> tuple[np.ndarray, ...]:
            rhs = -rd + rcl / sl - rcu / su
            Kir = cho_solve(factor, rhs, check_finite=False)
            dy = cho_solve(S_factor, E @ Kir + rp, check_finite=False) if len(e) else y[:0]
            dx = Kir - KiE @ dy
            return dx, dy, rcl / sl - (zl / sl) * dx, rcu / su + (zu / su) * dx

        dx, dy, dzl, dzu = newton(-sl * zl, -su * zu)  # affine (predictor) step
        a_p, a_d = _step_lengths(sl, su, zl, zu, dx, dzl, dzu, 1.0)
        mu_aff = float(((sl + a_p * dx) @ (zl + a_d * dzl) + (su - a_p * dx) @ (zu + a_d * dzu)) / (2 * n))
        sigma = (mu_aff / mu) ** 3 if mu > 0 else 0.0
        dx, dy, dzl, dzu = newton(sigma * mu - sl * zl - dx * dzl, sigma * mu - su * zu + dx * dzu)
        a_p, a_d = _step_lengths(sl, su, zl, zu, dx, dzl, dzu, _FRACTION_TO_BOUNDARY)
        x = x + a_p * dx
        y = y + a_d * dy
        zl = zl + a_d * dzl
        zu = zu + a_d * dzu
        if not np.all(np.isfinite(x)):
            return BoxQPResult(x, y, False, it, "non-finite iterate")
    return BoxQPResult(x, y, False, max_iterations, "iteration limit")


def _step_lengths(sl, su, zl, zu, dx, dzl, dzu, fraction: float) -> tuple[float, float]:
    """Largest primal and dual step lengths in (0, 1] that keep slacks and bound duals positive
    (times ``fraction``)."""
    def longest(v: np.ndarray, dv: np.ndarray) -> float:
        neg = dv < 0
        return float(np.min(-v[neg] / dv[neg])) if np.any(neg) else np.inf
    a_p = min(1.0, fraction * min(longest(sl, dx), longest(su, -dx)))
    a_d = min(1.0, fraction * min(longest(zl, dzl), longest(zu, dzu)))
    return a_p, a_d


#: The size of the diagonal blocks :func:`condense` looks for in the eliminated variables' Hessian
#: (the MPC's: one node's 12 chart and 3 integral coordinates).
BLOCK = 15


def _diagonal_blocks(M: np.ndarray, b: int) -> np.ndarray | None:
    """The (m/b, b, b) diagonal blocks of ``M`` (m, m) if every entry outside them is zero, else None."""
    m = len(M)
    if m % b:
        return None
    k = m // b
    blocks = M.reshape(k, b, k, b)[np.arange(k), :, np.arange(k), :]
    return blocks if np.count_nonzero(M) == np.count_nonzero(blocks) else None


@dataclass(frozen=True, eq=False)
class CondensedQP:
    """The QP of one Gauss-Newton step in the kept variables alone (module docstring).

    Attributes:
        H: (n_k, n_k) condensed Hessian.
        g: (n_k,) condensed gradient at parameter 0; ``g_param`` (n_k, p) its change per parameter.
        a: (n_z,) ``d_z`` at ``d_k = 0`` and parameter 0; ``a_param`` (n_z, p) its change per parameter.
        B: (n_z, n_k) ``d d_z / d d_k``.
        H_zk, H_zz, g_z: the blocks of the full QP the multipliers need; ``C_z`` the defects' block.
        kept, eliminated: index arrays of the two variable groups in the full vector.
    """

    H: np.ndarray
    g: np.ndarray
    g_param: np.ndarray
    a: np.ndarray
    a_param: np.ndarray
    B: np.ndarray
    H_zk: np.ndarray
    H_zz: np.ndarray
    g_z: np.ndarray
    C_z: np.ndarray
    kept: np.ndarray
    eliminated: np.ndarray

    def solve(self, E: np.ndarray, e: np.ndarray, lower: np.ndarray, upper: np.ndarray,
              param: np.ndarray | None = None) -> tuple[np.ndarray | None, np.ndarray | None, str]:
        """The full step ``d`` (n,) and the defect multipliers ``lam`` (m,) with the kept variables
        under ``E d_k = e`` and ``lower <= d_k <= upper`` (the kept variables' rows of the full
        problem), at parameter ``param`` (p,) (None: 0); ``(None, None, status)`` if the QP failed."""
        g, a = self.g, self.a
        if param is not None:
            g = g + self.g_param @ param
            a = a + self.a_param @ param
        res = solve_box_qp(self.H, g, E, e, lower, upper)
        if not res.ok:
            return None, None, f"condensed QP {res.status}"
        dk = res.x
        dz = a + self.B @ dk
        lam = -solve_triangular(self.C_z, self.H_zk @ dk + self.H_zz @ dz + self.g_z, lower=True, trans="T",
                                check_finite=False)
        d = np.empty(len(self.kept) + len(self.eliminated))
        d[self.kept], d[self.eliminated] = dk, dz
        return d, lam, "ok"


def condense(H: np.ndarray, g: np.ndarray, C: np.ndarray, c: np.ndarray, eliminated: np.ndarray,
             C_param: np.ndarray | None = None, *, same_defect_jacobian: CondensedQP | None = None) -> CondensedQP:
    """Condense the QP ``min 1/2 d^T H d + g^T d`` s.t. ``C d = -(c + C_param p)`` over the
    variables ``eliminated`` (module docstring).

    ``H`` (n, n), ``g`` (n,), ``C`` (m, n) with ``m`` the number of eliminated variables (the
    index array ``eliminated``, in the order of the defect rows) and ``C[:, eliminated]`` lower triangular with a nonzero diagonal, ``c`` (m,), ``C_param`` (m, p) or
    None. Raises ``ValueError`` if the eliminated block is not of that form.
    ``same_defect_jacobian``: an earlier condensing with the same ``C``, ``C_param`` and
    ``eliminated`` (a chord step's): its ``B`` and ``a_param`` are kept, only ``a`` is solved for.
    """
    n = len(g)
    elim = np.asarray(eliminated, dtype=int)
    if same_defect_jacobian is not None:
        prev = same_defect_jacobian
        kept, C_z, B, a_param = prev.kept, prev.C_z, prev.B, prev.a_param
        a = -solve_triangular(C_z, c, lower=True, check_finite=False)
    else:
        kept = np.setdiff1d(np.arange(n), elim)
        C_z = C[:, elim]
        if C_z.shape[0] != C_z.shape[1] or np.any(np.triu(C_z, 1)) or np.any(np.diag(C_z) == 0):
            raise ValueError("condensing needs a square lower-triangular defect block with a nonzero diagonal "
                             "on the eliminated variables")
        C_k = C[:, kept]
        rhs = [c[:, None], C_k] + ([] if C_param is None else [C_param])
        sol = -solve_triangular(C_z, np.concatenate(rhs, 1), lower=True, check_finite=False)
        a, B = sol[:, 0], sol[:, 1:1 + len(kept)]
        a_param = sol[:, 1 + len(kept):]
    H_kk, H_kz, H_zz = H[np.ix_(kept, kept)], H[np.ix_(kept, elim)], H[np.ix_(elim, elim)]
    blocks = _diagonal_blocks(H_zz, BLOCK)
    if blocks is not None and not np.any(H_kz):
        # The Gauss-Newton model's structure (no slope-node coupling, one block per node): the
        # products by blocks, ~10x fewer operations than the dense ones below.
        HzzB = np.einsum("jab,jbk->jak", blocks, B.reshape(len(blocks), BLOCK, -1)).reshape(B.shape)
        Hr = H_kk + B.T @ HzzB
    else:
        HzzB = H_zz @ B
        Hr = H_kk + H_kz @ B + (H_kz @ B).T + B.T @ HzzB
    Hr = 0.5 * (Hr + Hr.T)
    W = H_kz + HzzB.T  # (n_k, n_z): d (condensed gradient) / d a
    g_z = g[elim]
    gr = g[kept] + W @ a + B.T @ g_z
    return CondensedQP(H=Hr, g=gr, g_param=W @ a_param, a=a, a_param=a_param, B=B, H_zk=H_kz.T, H_zz=H_zz,
                       g_z=g_z, C_z=C_z, kept=kept, eliminated=elim)
