"""The feasible set of the 20 orbit variables: the reference's box, the linear inequalities on the
stroke and deviation amplitudes, the checks of a guess against them, seeded perturbation inside them,
and the projection of a solver's answer onto them."""
from __future__ import annotations

import numpy as np

from .orbit_variables import F0, VARIABLE_INDEX, VARIABLE_NAMES

__all__ = ["SINGULAR_MARGIN", "AMPLITUDE_LIMITS_DEG", "default_bounds", "linear_inequalities", "check_guess", "perturbed_guess",
           "project_feasible"]  # fmt: skip

#: Margins that keep the singular bound values out (WingKinematics refuses phi_K in {0, 1},
#: theta_C <= 0): phi_K in [1e-3, 1 - 1e-3], theta_C >= 1e-3.
SINGULAR_MARGIN = 1e-3


def default_bounds(f0: float = F0, *, strict: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The reference's bounds ``(lb, ub)`` on the 20 variables.

    ``strict`` moves the singular ends of ``phi_K`` (0 and 1) and ``theta_C`` (0) inside by
    :data:`SINGULAR_MARGIN`.
    """
    d = np.pi / 180.0
    lb = np.array([-np.pi / 8, 0, 0, -np.pi / 2, 0, 0, -np.pi / 6, -np.pi / 2, 0, -np.pi, -5 * d,
                   -2, -2, -2, 0, np.pi / 15, -np.pi, 0.85 * f0, 0, -5], dtype=float)  # fmt: skip
    ub = np.array([np.pi / 5, np.pi / 2, 1, np.pi / 2, 40 * d, 3, np.pi / 6, np.pi / 2, 5 * d, np.pi, 5 * d,
                   2, 2, 2, np.pi / 12, np.pi / 4, np.pi, 1.15 * f0, 45 * d, 5], dtype=float)  # fmt: skip
    if strict:
        lb[VARIABLE_INDEX["phi_K"]] = SINGULAR_MARGIN
        ub[VARIABLE_INDEX["phi_K"]] = 1.0 - SINGULAR_MARGIN
        lb[VARIABLE_INDEX["theta_C"]] = SINGULAR_MARGIN
    return lb, ub


#: The amplitude limits ``|offset| + amplitude <= limit`` [deg] on the stroke and the deviation.
AMPLITUDE_LIMITS_DEG = (("phi_m", "phi_0", 75.0), ("psi_m", "psi_0", 5.0))


def linear_inequalities() -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """``(A, b, names)`` of the four linear inequalities ``A z <= b`` (:data:`AMPLITUDE_LIMITS_DEG`:
    ``|phi_0| + phi_m <= 75 deg`` and ``|psi_0| + psi_m <= 5 deg``, two rows each)."""
    d = np.pi / 180.0
    A = np.zeros((4, 20))
    b = np.empty(4)
    names = []
    for i, (amp, off, limit) in enumerate(AMPLITUDE_LIMITS_DEG):
        for j, sign in enumerate((1, -1)):
            A[2 * i + j, [VARIABLE_INDEX[amp], VARIABLE_INDEX[off]]] = [1, sign]
            b[2 * i + j] = limit * d
            names.append(f"{amp} {'+' if sign > 0 else '-'} {off} <= {limit:g} deg")
    return A, b, tuple(names)


def check_guess(z: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> None:
    """Raise ``ValueError`` naming the problem for a NaN guess, an infeasible bound set, or a
    guess outside the bounds or violating the linear inequalities."""
    z, lower, upper = (np.asarray(a, dtype=float) for a in (z, lower, upper))
    for name, a in (("initial guess", z), ("lower bounds", lower), ("upper bounds", upper)):
        if a.shape != (20,):
            raise ValueError(f"{name} must have 20 entries (the orbit variables), got shape {a.shape}")
    bad = [VARIABLE_NAMES[i] for i in np.flatnonzero(~np.isfinite(z))]
    if bad:
        raise ValueError(f"initial guess is not finite in: {', '.join(bad)}")
    if np.any(np.isnan(lower)) or np.any(np.isnan(upper)):
        raise ValueError("bounds contain NaN")
    crossed = [f"{VARIABLE_NAMES[i]} ({lower[i]:.6g} > {upper[i]:.6g})" for i in np.flatnonzero(lower > upper)]
    if crossed:
        raise ValueError(f"infeasible bounds, lower above upper for: {', '.join(crossed)}")
    A, b, names = linear_inequalities()
    for amp, off, limit in AMPLITUDE_LIMITS_DEG:
        label = f"|{off}| + {amp} <= {limit:g} deg"
        ia, io = VARIABLE_NAMES.index(amp), VARIABLE_NAMES.index(off)
        min_abs_off = 0.0 if lower[io] <= 0.0 <= upper[io] else min(abs(lower[io]), abs(upper[io]))
        if lower[ia] + min_abs_off > np.radians(limit) + 1e-15:
            raise ValueError(f"infeasible bounds: no point in the box satisfies {label} "
                             f"({amp} >= {lower[ia]:.6g}, |{off}| >= {min_abs_off:.6g})")
    out = [f"{VARIABLE_NAMES[i]} = {z[i]:.6g} not in [{lower[i]:.6g}, {upper[i]:.6g}]"
           for i in np.flatnonzero((z < lower) | (z > upper))]  # fmt: skip
    if out:
        raise ValueError(f"initial guess outside the bounds: {'; '.join(out)}")
    viol = [names[i] for i in np.flatnonzero(A @ z > b + 1e-12)]
    if viol:
        raise ValueError(f"initial guess violates {', '.join(viol)}")


def perturbed_guess(z: np.ndarray, fraction: float, rng: np.random.Generator, lower: np.ndarray,
                    upper: np.ndarray, *, held: tuple[str, ...] = ()) -> np.ndarray:
    """Move every orbit variable (except ``held``) by ``fraction`` of its bound range, with a random
    sign drawn from ``rng``; a move that would leave the box goes the other way instead (never
    clipped). Raises ``ValueError`` if neither direction stays inside."""
    z, lower, upper = (np.asarray(a, dtype=float) for a in (z, lower, upper))
    sign = rng.choice([-1.0, 1.0], size=20)
    out = z.copy()
    for i, name in enumerate(VARIABLE_NAMES):
        if name in held:
            continue
        d = fraction * (upper[i] - lower[i])
        for s in (sign[i], -sign[i]):
            if lower[i] <= z[i] + s * d <= upper[i]:
                out[i] = z[i] + s * d
                break
        else:
            raise ValueError(f"cannot move {name} by {fraction:g} of its range inside the bounds")
    return out


def project_feasible(x: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, float]:
    """Clip the decision vector ``x`` to the box ``[lower, upper]`` and pull the amplitudes
    ``phi_m``/``psi_m`` in (then the offsets, if an amplitude reaches its lower bound) until
    ``|offset| + amplitude`` meets its limit; returns the point and the largest move."""
    y = np.clip(x, lower, upper)
    for amp, off, limit in AMPLITUDE_LIMITS_DEG:
        ia, io = VARIABLE_NAMES.index(amp), VARIABLE_NAMES.index(off)
        excess = y[ia] + abs(y[io]) - np.radians(limit)
        if excess > 0:
            take = min(excess, y[ia] - lower[ia])
            y[ia] -= take
            y[io] -= np.sign(y[io]) * (excess - take)
    return y, float(np.max(np.abs(y - x)))
