"""The 18-vector state layout ``X = [x (3), vec(R) (9, column-major), xdot (3), Omega (3)]``.

``x`` is the thorax position in the inertial frame (``e3`` down) [m], ``R`` the body-to-inertial
attitude, ``xdot`` the inertial velocity [m/s] and ``Omega`` the body angular velocity in the
body frame [rad/s]. Arrays have a leading batch axis; a single state is shape (18,).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ._fast_ops import float_or_object, kernel_function, to_batch
from .so3 import validate_rotation

__all__ = [
    "STATE_SIZE", "STATE_NAMES", "BodyState", "unpack_state", "pack_state", "validate_state", "as_state_batch",
    "attitude_components", "state_from_components", "pack_state_components",
]  # fmt: skip

STATE_SIZE = 18

#: Names of the 18 entries, in the layout's order: position ``x, y, z`` [m]; ``R_ij`` the entry in
#: row ``i``, column ``j`` of ``R`` (column-major); velocity ``xdot, ydot, zdot`` [m/s]; body rate
#: ``Omega_1..3`` [rad/s] (``pydrake.common.containers.namedview`` of the plant's state uses them).
STATE_NAMES = ("x", "y", "z", *(f"R_{i}{j}" for j in range(1, 4) for i in range(1, 4)),
               "xdot", "ydot", "zdot", "Omega_1", "Omega_2", "Omega_3")


class BodyState(NamedTuple):
    """Unpacked state: ``x`` (B,3), ``R`` (B,3,3), ``xdot`` (B,3), ``Omega`` (B,3)."""

    x: np.ndarray
    R: np.ndarray
    xdot: np.ndarray
    Omega: np.ndarray


def unpack_state(X: np.ndarray) -> BodyState:
    """Split (B,18) states; ``R`` is read column-major from entries 3..11."""
    X = float_or_object(X)  # object arrays (Drake scalars) stay as they are
    R = X[..., 3:12].reshape(X.shape[:-1] + (3, 3)).swapaxes(-1, -2)
    return BodyState(X[..., 0:3], R, X[..., 12:15], X[..., 15:18])


def pack_state(x: np.ndarray, R: np.ndarray, xdot: np.ndarray, Omega: np.ndarray) -> np.ndarray:
    """Inverse of :func:`unpack_state`: (B,18) with ``R`` stored column-major."""
    R = np.asarray(R, dtype=float)
    vecR = R.swapaxes(-1, -2).reshape(R.shape[:-2] + (9,))
    return np.concatenate([np.asarray(x, float), vecR, np.asarray(xdot, float), np.asarray(Omega, float)], -1)


@kernel_function
def attitude_components(c) -> tuple:
    """``R`` as a row-major 9-tuple from the 18 components ``c`` of a state (floats or rows)."""
    return (c[3], c[6], c[9], c[4], c[7], c[10], c[5], c[8], c[11])


@kernel_function
def state_from_components(x, R, xdot, Om) -> tuple:
    """The 18 components in the state layout from 3-tuples ``x``, ``xdot``, ``Om`` and the
    row-major 9-tuple ``R`` (stored column-major); also lays out a state derivative."""
    return (x[0], x[1], x[2], R[0], R[3], R[6], R[1], R[4], R[7], R[2], R[5], R[8],
            xdot[0], xdot[1], xdot[2], Om[0], Om[1], Om[2])  # fmt: skip


def pack_state_components(x, R, xdot, Om, B: int) -> np.ndarray:
    """:func:`state_from_components` stacked into a C-contiguous (B,18) array."""
    return np.ascontiguousarray(to_batch(state_from_components(x, R, xdot, Om), B))


def as_state_batch(X: np.ndarray, *, name: str = "state") -> tuple[np.ndarray, bool]:
    """Return ``(X as (B,18) float array, whether the input was a single state)``."""
    X = np.asarray(X, dtype=float)
    if X.ndim == 1:
        if X.shape != (STATE_SIZE,):
            raise ValueError(f"{name} must have 18 entries, got shape {X.shape}")
        return X[None, :], True
    if X.ndim != 2 or X.shape[1] != STATE_SIZE:
        raise ValueError(f"{name} must have shape (18,) or (B, 18), got {X.shape}")
    return X, False


def validate_state(X: np.ndarray, *, rotation_tol: float = 1e-6, name: str = "state") -> np.ndarray:
    """Check shape, finiteness and that ``R`` is a rotation; return the (B,18) batch.

    Raises ``ValueError`` naming the first offending batch element.
    """
    Xb, _ = as_state_batch(X, name=name)
    bad = ~np.all(np.isfinite(Xb), axis=1)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{name} {i} is not finite: {Xb[i].tolist()}")
    R = unpack_state(Xb).R
    for i in range(0, len(Xb), 4096):
        try:
            validate_rotation(R[i : i + 4096], tol=rotation_tol, name=f"{name} attitude R")
        except ValueError as err:
            raise ValueError(f"{err} (batch elements {i}..{min(i + 4096, len(Xb)) - 1})") from None
    return Xb
