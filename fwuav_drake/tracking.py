"""Tracking errors, perturbation scales, weighted norms and initial-perturbation sampling
(``decisions.md``, "Errors, scales, norms").

* ``tracking_error``: the 12-dim error ``[x - x_d, vee(R_d^T R - R^T R_d)/2, xdot - xdot_d,
  Omega - R^T R_d Omega_d]`` [m, rad, m/s, rad/s]; divided by the perturbation scales ``PV`` it is
  the policy input.
* ``weighted_error_norm``: ``||X - X_d||_W`` on the raw 18-vector with ``W = 1/PV`` (all nine
  ``R`` entries weighted ``1/dtheta``), used by the MPC cost and the evaluation.
* ``sample_unit_blocks``: per 3-vector block, a radius ``r ~ U(0,1)`` times the normalised
  direction of ``c ~ U([-1,1]^3)``; draw order per sample: blocks ``x, theta, xdot, Omega``, each
  three numbers for ``c`` then one for ``r``. With ``numpy.random.RandomState(seed)`` the draws
  equal MATLAB's ``rng(seed); rand`` stream.
"""
from __future__ import annotations

from typing import Union

import numpy as np

from .so3 import expm_so3, vee
from ._fast_ops import float_or_object
from .state import as_state_batch, pack_state, unpack_state

__all__ = [
    "attitude_error",
    "tracking_error",
    "normalised_error",
    "perturbation_scales",
    "state_weights",
    "weighted_error_norm",
    "sample_unit_blocks",
    "perturb_states",
    "state_from_normalised_error",
    "DTHETA_REFERENCE",
]

#: Attitude perturbation scale of the reference rule, 2.86 deg [rad].
DTHETA_REFERENCE = 0.0499164

RandomSource = Union[np.random.Generator, np.random.RandomState]


def attitude_error(R: np.ndarray, R_d: np.ndarray) -> np.ndarray:
    """``vee(R_d^T R - R^T R_d) / 2`` [rad], (..., 3)."""
    E = np.swapaxes(R_d, -1, -2) @ R
    return 0.5 * vee(E - np.swapaxes(E, -1, -2))


def tracking_error(X: np.ndarray, X_d: np.ndarray) -> np.ndarray:
    """The 12-dim error of states ``X`` ((18,) or (B,18)) against ``X_d`` ((18,) or (B,18))."""
    s, d = unpack_state(X), unpack_state(X_d)  # float arrays, or object arrays of Drake scalars
    e_R = attitude_error(s.R, d.R)
    RtRd = np.swapaxes(s.R, -1, -2) @ d.R
    e_W = s.Omega - (RtRd @ d.Omega[..., None])[..., 0]
    return np.concatenate(np.broadcast_arrays(s.x - d.x, e_R, s.xdot - d.xdot, e_W), -1)


def normalised_error(X: np.ndarray, X_d: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """``tracking_error / PV``: the dimensionless policy input, (..., 12)."""
    return tracking_error(X, X_d) / _check_scales(scales)


def _check_scales(scales: np.ndarray) -> np.ndarray:
    pv = np.asarray(scales, dtype=float)
    if pv.shape != (12,) or not np.all(np.isfinite(pv)) or np.any(pv <= 0):
        raise ValueError(f"perturbation scales must be 12 positive finite numbers, got {scales!r}")
    return pv


def perturbation_scales(X_period: np.ndarray, *, dtheta: float = DTHETA_REFERENCE) -> np.ndarray:
    """The reference rule for ``PV`` (12,) from one sampled orbit period ``X_period`` (N,18):
    ``dx = 0.2 max|x_d|``, ``dtheta`` fixed, ``dv = 0.05 max|xdot_d|``, ``dOmega = 0.05 max|Omega_d|``
    (maxima over all samples and axes)."""
    Xp, _ = as_state_batch(X_period, name="orbit samples")
    dx = 0.2 * np.max(np.abs(Xp[:, 0:3]))
    dv = 0.05 * np.max(np.abs(Xp[:, 12:15]))
    dw = 0.05 * np.max(np.abs(Xp[:, 15:18]))
    return np.repeat([dx, dtheta, dv, dw], 3)


def state_weights(scales: np.ndarray) -> np.ndarray:
    """The 18 weights ``W = 1/PV`` on the raw state (every ``R`` entry gets ``1/dtheta``)."""
    pv = _check_scales(scales)
    return np.concatenate([1 / pv[0:3], np.full(9, 1 / pv[3]), 1 / pv[6:9], 1 / pv[9:12]])


def weighted_error_norm(X: np.ndarray, X_d: np.ndarray, scales: np.ndarray | None = None, *,
                        weights: np.ndarray | None = None) -> np.ndarray:
    """``||W (X - X_d)||`` on the raw 18-vector, (...). Give ``scales`` (PV) or ``weights`` (18,)."""
    if (scales is None) == (weights is None):
        raise ValueError("give exactly one of scales (PV, 12) or weights (W, 18)")
    W = state_weights(scales) if weights is None else np.asarray(weights, dtype=float)
    if W.shape != (18,):
        raise ValueError(f"weights must have 18 entries, got shape {W.shape}")
    D = (np.asarray(X, float) - np.asarray(X_d, float)) * W
    return np.sqrt(np.sum(D * D, -1))


def sample_unit_blocks(rng: RandomSource, n: int) -> np.ndarray:
    """``n`` perturbation directions (n,12), each 3-block inside the unit ball (radius uniform).

    ``rng`` is a ``numpy.random.Generator`` or, for MATLAB-identical draws, a
    ``numpy.random.RandomState`` (its ``random_sample`` equals MATLAB's ``rand``).
    """
    if isinstance(rng, np.random.RandomState):
        u = rng.random_sample(16 * n)
    elif isinstance(rng, np.random.Generator):
        u = rng.random(16 * n)
    else:
        raise TypeError(f"rng must be a numpy Generator or RandomState, got {type(rng).__name__}")
    u = u.reshape(n, 4, 4)  # sample, block, (c1 c2 c3 r)
    c = 2.0 * u[..., :3] - 1.0
    r = u[..., 3:4]
    return (r * c / np.linalg.norm(c, axis=-1, keepdims=True)).reshape(n, 12)


def state_from_normalised_error(X_d: np.ndarray, e: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """The state (18,) whose :func:`normalised_error` against ``X_d`` (18,) is ``e`` (12,): the
    inverse chart of the orbit's own coordinates (exact; ``|e_R PV_R| < 1``). ``x = x_d + PV e_x``,
    ``R = R_d exp(hat(phi))`` with ``phi = asin(|s|) s/|s|``, ``s = PV e_R`` (so that
    ``vee(E - E^T)/2 = s``, ``E = R_d^T R``), ``xdot = xdot_d + PV e_v`` and
    ``Omega = PV e_W + E^T Omega_d``. ``e`` may hold Drake scalars (an object array)."""
    from ._fast_ops import asin, sqrt, where
    from .so3 import expm_so3_components

    pv = _check_scales(scales)
    d = unpack_state(np.asarray(X_d, dtype=float))
    v = float_or_object(e) * pv
    s = v[3:6]
    q = s[0] * s[0] + s[1] * s[1] + s[2] * s[2]
    small = q < 1e-10
    root = sqrt(where(small, 1.0, q))
    k = where(small, 1.0 + q / 6.0 + 0.075 * q * q, asin(root) / root)  # asin(|s|)/|s|, its series near 0
    E = np.array(expm_so3_components(k * s[0], k * s[1], k * s[2]), dtype=v.dtype).reshape(3, 3)
    R = d.R @ E
    X = np.empty(18, dtype=v.dtype)
    X[0:3] = d.x + v[0:3]
    X[3:12] = R.T.reshape(9)  # column-major
    X[12:15] = d.xdot + v[6:9]
    X[15:18] = v[9:12] + E.T @ d.Omega
    return X


def perturb_states(X_d: np.ndarray, dX: np.ndarray) -> np.ndarray:
    """``X_d (+) dX``: apply 12-dim perturbations ``dX`` (n,12) [m, rad, m/s, rad/s] to the state
    ``X_d`` (18,) (every row perturbs the same state) or to the states ``X_d`` (n,18) (row by row):
    additive on ``x, xdot, Omega`` and ``R = R_d exp(hat(dtheta))`` on the attitude; (n,18)."""
    d = unpack_state(np.asarray(X_d, float))
    dX = np.atleast_2d(np.asarray(dX, dtype=float))
    if dX.shape[-1] != 12:
        raise ValueError(f"perturbations must have 12 entries, got shape {dX.shape}")
    R = d.R @ expm_so3(dX[:, 3:6])
    return pack_state(d.x + dX[:, 0:3], R, d.xdot + dX[:, 6:9], d.Omega + dX[:, 9:12])
