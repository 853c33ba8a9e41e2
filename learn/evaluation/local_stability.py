"""Is the orbit locally attracting under a policy? The closed loop's period map at ``X_d``.

The closed-loop period map takes a period-start state ``X`` to the state one period later when the
policy decides that period's slopes from ``X`` (the evaluator's loop: the core's
:func:`fwuav_drake.closed_loop_period.advance_period`, zero wing deviation at the start, which is
where a zero-sum policy's deviation returns every period). Its Jacobian at the orbit's phase-0 state
``X_d``, in the 12-dim error coordinates, is computed exactly like the open-loop monodromy matrix
(:func:`expert.floquet.monodromy_matrix`: central differences at two step sizes, the second a check).
Its spectral radius below 1 means ``X_d`` attracts nearby states; above 1, every run eventually
leaves. A policy with ``f(0) != 0`` moves the closed loop's fixed point off ``X_d``; the Jacobian at
``X_d`` still says how a neighbourhood contracts, and :func:`closed_loop_stability` reports the
offset (one period from ``X_d``).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from expert.floquet import COORDINATES, monodromy_matrix, multipliers_sorted
from fwuav_drake.closed_loop_period import OK, advance_period
from fwuav_drake.orbit import HoverOrbit
from fwuav_drake.slope_policies import N_CHANNELS, SlopePolicy
from fwuav_drake.tracking import weighted_error_norm

from .closed_loop import ClosedLoopConfig

__all__ = ["closed_loop_period_map", "closed_loop_stability"]


def closed_loop_period_map(policy: SlopePolicy, orbit: HoverOrbit, config: ClosedLoopConfig = ClosedLoopConfig()):
    """The map ``X (n,18) -> X after one closed-loop period (n,18)`` from zero deviation at ``t = 0``;
    ``RuntimeError`` if a run of the map diverges (the map is then not differentiable there)."""
    if config.noise is not None:
        raise ValueError("the period map is deterministic: use a config without measurement noise")
    model = orbit.model()
    settings = config.period_settings()

    def period_map(X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        out = advance_period(model, X, np.zeros((X.shape[0], N_CHANNELS)), period_index=0, settings=settings,
                             reference_state=orbit.X0, scales=orbit.scales, policy=policy)
        if np.any(out.status != OK):
            raise RuntimeError("a run of the closed-loop period map diverged")
        return out.X

    return period_map


def closed_loop_stability(policy: SlopePolicy, orbit: HoverOrbit, *, config: ClosedLoopConfig = ClosedLoopConfig(),
                          rel_step: float = 1e-4) -> dict[str, Any]:
    """Multipliers of the closed-loop period map at ``X_d`` (JSON-ready).

    The map is differenced by the one home (:func:`expert.floquet.monodromy_matrix` with
    ``period_map``: Richardson-extrapolated central differences at ``rel_step * PV`` and half, the
    check at 4x smaller steps); the default ``1e-4`` lies below the reference variant's lift-switch
    scale, where steps of ``4e-3`` straddle switches and miss the radius by up to 50 %.

    Returns the moduli sorted by decreasing size (and those of the check step), the
    spectral radius, whether ``X_d`` is locally attracting (radius < 1), and ``offset``: the weighted
    error after one closed-loop period from exactly ``X_d`` (zero for a policy with ``f(0) = 0`` on a
    periodic orbit).
    """
    f = closed_loop_period_map(policy, orbit, config)
    M, M_check = monodromy_matrix(orbit, period_map=f, rel_step=rel_step)
    w, w_check = multipliers_sorted(M), multipliers_sorted(M_check)
    offset = float(weighted_error_norm(f(np.asarray(orbit.X0)[None])[0], orbit.X0, orbit.scales))
    rho = float(np.abs(w[0]))
    return {"coordinates": list(COORDINATES), "multiplier_moduli": np.abs(w).tolist(),
            "multiplier_moduli_check": np.abs(w_check).tolist(), "spectral_radius": rho,
            "spectral_radius_check": float(np.abs(w_check[0])), "locally_attracting": rho < 1.0,
            "offset_after_one_period": offset, "rel_step_of_PV": rel_step,
            "monodromy": M.tolist()}
