"""The discrete LQR of an orbit's period map: the controller a Drake user builds first, as a slope policy.

:func:`fwuav_drake.systems.period_map.period_map_system` gives any orbit's linearised period map as a
discrete ``AffineSystem`` (state: the normalised error ``e`` at a period start (12); input: the
period's 60 raw slopes [rad/s]). :func:`period_map_lqr` hands its ``A()`` and ``B()`` to Drake's
``DiscreteTimeLinearQuadraticRegulator`` and returns the gain as a :class:`PeriodMapLQR`, an ordinary
slope policy ``u = -K e`` that the evaluator, the roll-outs and the Drake ``PeriodicPolicyController``
fly like any other; its slopes go through the same post-processing (zero-sum projection and the
slope bound ``|u| <= 0.5 f`` of the orbit flown).

Design choices (``docs/evaluation.md``, "Envelope evaluation"):

* **Zero-sum slopes.** Every applied period's slopes sum to zero per channel (the projection of
  ``decisions.md``), so the regulator is designed on that subspace: ``B Z`` with ``Z`` (60, 54) an
  orthonormal basis of it, and ``K = Z K_z``. A gain designed on the raw ``B`` would rely on slope
  means that the projection then removes.
* **The MPC's weights.** The MPC expert weighs the state error by ``W = 1/PV`` (``MPCConfig.weights``
  None), which in normalised errors is ``Q = I_12``; its slopes by the slope effort ``lambda`` of
  the smooth-expert data (``1e-3``), here ``R = lambda I``. The MPC's sum of norms over its horizon
  is not a quadratic cost, so these are the nearest quadratic weights, not the same objective.
* **Per orbit.** The gain belongs to the orbit it was designed on (its fingerprint is kept): on a
  forward orbit the error is taken against the advancing desired state, as every policy's is.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from fwuav_drake.orbit import HoverOrbit
from fwuav_drake.slope_policies import N_CHANNELS, N_SLOPES

__all__ = ["PeriodMapLQR", "period_map_lqr", "zero_sum_basis", "DEFAULT_SLOPE_EFFORT"]

#: ``R = lambda I`` [per (rad/s)^2]: the smooth-expert MPC's slope-effort weight.
DEFAULT_SLOPE_EFFORT = 1e-3
_E = 12


def zero_sum_basis() -> np.ndarray:
    """Orthonormal basis (60, 54) of the slopes whose 10 segments sum to zero per channel."""
    n_seg = N_SLOPES // N_CHANNELS
    P = np.eye(N_SLOPES) - np.kron(np.ones((n_seg, n_seg)) / n_seg, np.eye(N_CHANNELS))
    w, v = np.linalg.eigh(P)
    return v[:, w > 0.5]


class PeriodMapLQR:
    """``slopes = -K e`` for normalised errors ``e`` (B, 12); ``K`` (60, 12) [rad/s per unit error].

    Args:
        gain: ``K`` (60, 12), finite.
        name: label in messages and results.
        orbit_fingerprint: the orbit the gain was designed on (:meth:`HoverOrbit.fingerprint`).
        design: how it was designed (JSON-ready: weights, closed-loop spectral radius).
    """

    wants_state = False

    def __init__(self, *, gain: np.ndarray, name: str = "period-map-lqr",
                 orbit_fingerprint: dict[str, Any] | None = None, design: dict[str, Any] | None = None) -> None:
        K = np.array(gain, dtype=float)
        if K.shape != (N_SLOPES, _E) or not np.all(np.isfinite(K)):
            raise ValueError(f"LQR gain must be a finite ({N_SLOPES}, {_E}) matrix, got shape {K.shape}")
        K.setflags(write=False)
        self.gain = K
        self.name = name
        self.orbit_fingerprint = orbit_fingerprint
        self.design = dict(design or {})

    def __call__(self, errors: np.ndarray) -> np.ndarray:
        return -np.atleast_2d(np.asarray(errors, dtype=float)) @ self.gain.T

    def __repr__(self) -> str:
        return f"PeriodMapLQR(name={self.name!r})"


def period_map_lqr(orbit: HoverOrbit, *, model: Any = None, state_weight: float = 1.0,
                   slope_effort: float = DEFAULT_SLOPE_EFFORT, steps_per_period: int | None = None,
                   zero_sum: bool = True, name: str = "period-map-lqr") -> PeriodMapLQR:
    """The discrete LQR of ``orbit``'s period map (module docstring): ``Q = state_weight I_12``,
    ``R = slope_effort I`` on the zero-sum slopes (all 60 raw slopes with ``zero_sum=False``).

    ``model``/``steps_per_period``: the plant linearised (default: the orbit's). ``ValueError`` (one
    line) for a non-positive or non-finite weight. The period map costs ~10 s per orbit (cached
    in the process by :func:`fwuav_drake.systems.period_map.period_map_jacobians`)."""
    from pydrake.systems.controllers import DiscreteTimeLinearQuadraticRegulator

    from fwuav_drake.systems.period_map import period_map_system

    for label, v in (("state_weight", state_weight), ("slope_effort", slope_effort)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"LQR {label} must be positive and finite, got {v!r}")
    system = period_map_system(orbit, model=model, steps_per_period=steps_per_period)
    A, B = np.asarray(system.A()), np.asarray(system.B())
    Z = zero_sum_basis() if zero_sum else np.eye(N_SLOPES)
    Bz = B @ Z
    Kz, _ = DiscreteTimeLinearQuadraticRegulator(A, Bz, state_weight * np.eye(_E), slope_effort * np.eye(Bz.shape[1]))
    K = Z @ Kz
    rho_open = float(np.max(np.abs(np.linalg.eigvals(A))))
    rho_closed = float(np.max(np.abs(np.linalg.eigvals(A - B @ K))))
    design = {"state_weight": float(state_weight), "slope_effort": float(slope_effort), "zero_sum": bool(zero_sum),
              "steps_per_period": int(steps_per_period or orbit.steps_per_period),
              "open_loop_spectral_radius": rho_open, "closed_loop_spectral_radius": rho_closed}
    return PeriodMapLQR(gain=K, name=name, orbit_fingerprint=orbit.fingerprint(), design=design)
