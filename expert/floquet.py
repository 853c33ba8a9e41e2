"""Floquet analysis of a hover orbit: the monodromy matrix of the one-period map in the 12-dim error
coordinates of ``decisions.md`` and its multipliers.

The map is ``X0 + dX -> X(T)`` at ``steps_per_period`` CG4 steps, with the perturbation applied on
the manifold (``x + dx``, ``R0 exp(hat(d))``, ``xdot + dv``, ``Omega + dw``); both the perturbed
start and its image are measured by :func:`fwuav_drake.tracking.tracking_error` against ``X0``, and
the monodromy matrix is ``D_out D_in^-1`` (so it maps error coordinates to error coordinates; the
input chart differs from them in ``e_Omega = dw + d x Omega0``). Columns are central differences with
steps ``rel_step * PV`` (PV = the orbit's perturbation scales), all 24 perturbed copies integrated
as one batch. The one-period map has small jumps (``model.md`` section 4), so the steps are kept
well above the jump scale; a second batch at a 4x smaller step gives a consistency check.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from fwuav_drake.integrators import simulate_model
from fwuav_drake.orbit import HoverOrbit
from fwuav_drake.tracking import perturb_states, tracking_error
from fwuav_drake.validation import check_int

__all__ = ["FloquetResult", "monodromy_matrix", "floquet_analysis", "multipliers_sorted", "PeriodMap"]

COORDINATES = ("x", "y", "z", "R_roll", "R_pitch", "R_yaw", "xdot_x", "xdot_y", "xdot_z",
               "Omega_x", "Omega_y", "Omega_z")  # fmt: skip


@dataclass(frozen=True)
class FloquetResult:
    """Monodromy matrix (12,12) of the one-period map and its eigenvalues (the multipliers).

    Attributes:
        monodromy: d e(X(T)) / d e(X0) in error coordinates [m, rad, m/s, rad/s].
        multipliers: eigenvalues, sorted by decreasing modulus (complex).
        multipliers_check: the same from steps 4x smaller (agreement shows the jumps do not matter).
        period: T [s]; steps_per_period; rel_step: steps as a fraction of PV.
    """

    monodromy: np.ndarray
    multipliers: np.ndarray
    multipliers_check: np.ndarray
    period: float
    steps_per_period: int
    rel_step: float

    @property
    def spectral_radius(self) -> float:
        return float(np.max(np.abs(self.multipliers)))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary: moduli, the complex multipliers, how unstable."""
        mods = np.abs(self.multipliers)
        rho = float(mods[0])
        return {
            "steps_per_period": self.steps_per_period,
            "coordinates": list(COORDINATES),
            "rel_step_of_PV": self.rel_step,
            "multiplier_moduli": mods.tolist(),
            "multipliers_re_im": [[float(m.real), float(m.imag)] for m in self.multipliers],
            "multiplier_moduli_check": np.abs(self.multipliers_check).tolist(),
            "n_unstable": int(np.sum(mods > 1 + 1e-6)),
            "spectral_radius": rho,
            "growth_per_second": float(np.log(rho) / self.period) if rho > 0 else None,
            "e_folding_time_s": float(self.period / np.log(rho)) if rho > 1 else None,
            "monodromy": self.monodromy.tolist(),
        }


PeriodMap = Callable[[np.ndarray], np.ndarray]


def _open_loop_map(orbit: HoverOrbit, steps_per_period: int) -> PeriodMap:
    def period_map(Xp: np.ndarray) -> np.ndarray:
        return simulate_model(orbit.model(), Xp, periods=1, steps_per_period=steps_per_period).X[:, -1]

    return period_map


def _columns(orbit: HoverOrbit, steps: list[np.ndarray], period_map: PeriodMap) -> list[np.ndarray]:
    X0 = np.asarray(orbit.X0)
    dX = []
    for s in steps:
        for j in range(12):
            for sgn in (1.0, -1.0):
                d = np.zeros(12)
                d[j] = sgn * s[j]
                dX.append(d)
    Xp = perturb_states(X0, np.array(dX))
    # The image is measured against the desired state one period on (X0, translated by v T).
    E_out = tracking_error(period_map(Xp), orbit.desired_state(orbit.period))
    # The perturbation is applied on the manifold (additive Omega), so measure it in the same
    # error coordinates as the image (e_Omega = Omega - R^T R0 Omega0) and map one to the other.
    E_in = tracking_error(Xp, X0)
    mats = []
    for b, s in enumerate(steps):
        sl = slice(24 * b, 24 * (b + 1))
        D_out = ((E_out[sl][0::2] - E_out[sl][1::2]) / (2.0 * s[:, None])).T
        D_in = ((E_in[sl][0::2] - E_in[sl][1::2]) / (2.0 * s[:, None])).T
        mats.append(np.linalg.solve(D_in.T, D_out.T).T)  # D_out D_in^-1
    return mats


def monodromy_matrix(orbit: HoverOrbit, *, steps_per_period: int = 100, rel_step: float = 4e-3,
                     period_map: PeriodMap | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Monodromy matrices at steps ``rel_step * PV`` and ``rel_step/4 * PV`` (one batch of 48).

    ``period_map`` maps period-start states (n,18) to period-end states (n,18); by default the
    open-loop map of ``orbit`` (nominal wing motion) at ``steps_per_period`` CG4 steps. A closed-loop
    map (a policy deciding the slopes from each start state) gives the closed loop's multipliers.
    """
    pv = np.asarray(orbit.scales)
    f = _open_loop_map(orbit, steps_per_period) if period_map is None else period_map
    M, M_check = _columns(orbit, [rel_step * pv, 0.25 * rel_step * pv], f)
    return M, M_check


def multipliers_sorted(A: np.ndarray) -> np.ndarray:
    """Eigenvalues of ``A`` sorted by decreasing modulus."""
    w = np.linalg.eigvals(A)
    return w[np.argsort(-np.abs(w), kind="stable")]


def floquet_analysis(orbit: HoverOrbit, *, steps_per_period: int = 100, rel_step: float = 4e-3) -> FloquetResult:
    """Monodromy matrix and Floquet multipliers of ``orbit`` (see the module docstring)."""
    steps_per_period = check_int(steps_per_period, "steps_per_period", minimum=1)
    M, M_check = monodromy_matrix(orbit, steps_per_period=steps_per_period, rel_step=rel_step)
    return FloquetResult(monodromy=M, multipliers=multipliers_sorted(M), multipliers_check=multipliers_sorted(M_check),
                         period=orbit.period, steps_per_period=steps_per_period, rel_step=rel_step)  # fmt: skip
