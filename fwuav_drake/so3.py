"""Rotations: ``hat``, ``vee``, the exponential map and validation, batched over leading axes.

All functions take arrays whose last axis (vectors, length 3) or last two axes (matrices, 3x3)
carry the geometry; any leading axes are batch axes.
"""
from __future__ import annotations

import numpy as np

from ._fast_ops import cos_any, float_or_object, kernel_function, sin_any, sqrt, where
from ._fast_ops import cross as cross_components

__all__ = [
    "hat",
    "vee",
    "cross",
    "expm_so3",
    "expm_so3_components",
    "rotation_derivative_components",
    "so3_log",
    "right_jacobian_so3",
    "rot_x",
    "rot_y",
    "rot_z",
    "orthogonality_error",
    "validate_rotation",
]


def hat(v: np.ndarray) -> np.ndarray:
    """Skew matrix ``hat(v)`` with ``hat(v) @ w = v x w``; ``v`` has shape (..., 3)."""
    v = np.asarray(v, dtype=float)
    z = np.zeros_like(v[..., 0])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def vee(M: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat` (reads the skew part's lower-left entries); ``M`` is (..., 3, 3)."""
    M = float_or_object(M)
    return np.stack([M[..., 2, 1], M[..., 0, 2], M[..., 1, 0]], -1)


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis, broadcasting the leading axes (faster than ``np.cross``)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def expm_so3(w: np.ndarray) -> np.ndarray:
    """Rodrigues formula ``exp(hat(w))`` for ``w`` of shape (..., 3) [rad].

    Uses the Taylor series of ``sin(t)/t`` and ``(1 - cos t)/t^2`` for small angles, so it is
    accurate to round-off for every angle, zero included.
    """
    w = np.asarray(w, dtype=float)
    E = expm_so3_components(w[..., 0], w[..., 1], w[..., 2])
    return np.stack(np.broadcast_arrays(*E), -1).reshape(w.shape[:-1] + (3, 3))


def so3_log(R: np.ndarray) -> np.ndarray:
    """``vee(log R)`` [rad] for rotations ``R`` (..., 3, 3) with angle below pi (the inverse of
    :func:`expm_so3` there); a Taylor series near the identity."""
    R = np.asarray(R, dtype=float)
    tr = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(tr)
    small = th < 1e-4
    ths = np.where(small, 1.0, th)
    k = np.where(small, 0.5 + th * th / 12.0, ths / (2.0 * np.sin(ths)))
    return k[..., None] * vee(R - np.swapaxes(R, -1, -2))


def right_jacobian_so3(phi: np.ndarray) -> np.ndarray:
    """Right Jacobian ``J_r`` (..., 3, 3) of ``phi`` (..., 3) [rad], with
    ``exp(hat(phi + e)) = exp(hat(phi)) exp(hat(J_r(phi) e)) + O(e^2)``."""
    phi = np.asarray(phi, dtype=float)
    t2 = np.einsum("...i,...i->...", phi, phi)
    t = np.sqrt(t2)
    small = t2 < 1e-8
    ts = np.where(small, 1.0, t)
    a = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(ts)) / (ts * ts))
    b = np.where(small, 1.0 / 6.0 - t2 / 120.0, (ts - np.sin(ts)) / (ts ** 3))
    P = hat(phi)
    return np.eye(3) - a[..., None, None] * P + b[..., None, None] * (P @ P)


@kernel_function
def expm_so3_components(w0, w1, w2) -> tuple:
    """:func:`expm_so3` on components (floats or arrays, see ``_fast_ops``): row-major 9-tuple."""
    q00, q11, q22 = w0 * w0, w1 * w1, w2 * w2
    t2 = q00 + q11 + q22
    small = t2 < 1e-8
    ts = where(small, 1.0, sqrt(t2))
    a = where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, sin_any(ts) / ts)
    b = where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - cos_any(ts)) / (ts * ts))
    # I + a hat(w) + b hat(w)^2, hat(w)^2 = w w^T - |w|^2 I
    b01, b02, b12 = b * (w0 * w1), b * (w0 * w2), b * (w1 * w2)
    a0, a1, a2 = a * w0, a * w1, a * w2
    return (
        1.0 + b * -(q11 + q22), b01 - a2, a1 + b02,
        a2 + b01, 1.0 + b * -(q00 + q22), b12 - a0,
        b02 - a1, a0 + b12, 1.0 + b * -(q00 + q11),
    )  # fmt: skip


@kernel_function
def rotation_derivative_components(R, Om) -> tuple:
    """``Rdot = R hat(Omega)`` on components: row-major 9-tuples ``R`` and ``Rdot``, ``Omega`` a
    3-tuple (body frame); the rows of ``R hat(Omega)`` are the rows of ``R`` crossed with ``Omega``."""
    r0 = cross_components((R[0], R[1], R[2]), Om)
    r1 = cross_components((R[3], R[4], R[5]), Om)
    r2 = cross_components((R[6], R[7], R[8]), Om)
    return (r0[0], r0[1], r0[2], r1[0], r1[1], r1[2], r2[0], r2[1], r2[2])


def _elementary(angle: np.ndarray, i: int, j: int) -> np.ndarray:
    angle = np.asarray(angle, dtype=float)
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros(angle.shape + (3, 3))
    k = 3 - i - j
    out[..., k, k] = 1.0
    out[..., i, i] = c
    out[..., j, j] = c
    out[..., i, j] = -s
    out[..., j, i] = s
    return out


def rot_x(angle: np.ndarray) -> np.ndarray:
    """``exp(angle hat(e1))``, batched over the shape of ``angle``."""
    return _elementary(angle, 1, 2)


def rot_y(angle: np.ndarray) -> np.ndarray:
    """``exp(angle hat(e2))``, batched over the shape of ``angle``."""
    return _elementary(angle, 2, 0)


def rot_z(angle: np.ndarray) -> np.ndarray:
    """``exp(angle hat(e3))``, batched over the shape of ``angle``."""
    return _elementary(angle, 0, 1)


def orthogonality_error(R: np.ndarray) -> np.ndarray:
    """Frobenius norm ``||R^T R - I||`` per matrix, shape (...)."""
    R = np.asarray(R, dtype=float)
    E = np.swapaxes(R, -1, -2) @ R - np.eye(3)
    E *= E
    return np.sqrt(E.sum((-1, -2)))


def validate_rotation(R: np.ndarray, *, tol: float = 1e-6, name: str = "R") -> None:
    """Raise ``ValueError`` unless every matrix in ``R`` is a rotation to within ``tol``.

    Checks shape (..., 3, 3), finiteness, ``||R^T R - I||_F <= tol`` and ``det R > 0``.
    """
    R = np.asarray(R)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must have shape (..., 3, 3), got {R.shape}")
    if not np.all(np.isfinite(R)):
        raise ValueError(f"{name} contains non-finite entries")
    err = orthogonality_error(R)
    worst = float(np.max(err)) if err.size else 0.0
    if worst > tol:
        raise ValueError(
            f"{name} is not a rotation matrix: ||R^T R - I|| = {worst:.3e} exceeds {tol:.1e}"
        )
    # det R as the triple product of the rows (cheaper than LU for 3x3 stacks)
    if np.any(np.sum(R[..., 0, :] * cross(R[..., 1, :], R[..., 2, :]), -1) <= 0):
        raise ValueError(f"{name} is not a rotation matrix: det(R) <= 0 (a reflection)")
