"""Floquet analysis of an orbit: the monodromy matrix of the one-period map in the 12-dim error
coordinates of ``decisions.md`` and its multipliers.

The open-loop map's Jacobian has one home, :func:`fwuav_drake.systems.period_map.period_map_jacobians`
(exact, by ``AutoDiffXd`` through one period of the Drake plant and schedule, in the orbit's
normalised coordinates ``e = tracking_error / PV``); the monodromy matrix here is that Jacobian in
the unscaled error coordinates, ``M = diag(PV) A diag(PV)^-1`` (same eigenvalues). Its check is the
independent estimate :func:`~fwuav_drake.systems.period_map.differenced_period_map`: Richardson-
extrapolated central differences of the compiled integrator's period at steps ``rel_step * PV``.
The map has small jumps where a blade station's lift switches (``model.md`` section 4); the exact
derivative is that of the smooth piece the orbit lies on, which the differences reach only with
steps below the switches' spacing (on the reference variant, steps of ``4e-3 PV`` straddle switches
and gave a dominant modulus 14.96 against the derivative's 14.12; at ``3e-5 PV`` the two agree to
1e-9). A closed-loop map (``monodromy_matrix(period_map=...)``) has no ``AutoDiffXd`` path (a
torch policy): it is differenced by the same routine.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from fwuav_drake.integrators import simulate_model
from fwuav_drake.orbit import HoverOrbit
from fwuav_drake.systems.period_map import differenced_period_map, period_map_jacobians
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
        multipliers_check: the same from the independent check (Richardson differences, module
            docstring); their agreement shows the step is below the jumps.
        period: T [s]; steps_per_period; rel_step: the check's steps as a fraction of PV.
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
            "source": "exact: fwuav_drake.systems.period_map.period_map_jacobians (AutoDiffXd); check: "
                      "Richardson-extrapolated central differences (differenced_period_map)",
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

#: The open-loop check's steps [fraction of PV]: below the spacing of the lift switches (module docstring).
CHECK_STEP = 3e-5


def _open_loop_map(orbit: HoverOrbit, steps_per_period: int) -> PeriodMap:
    def period_map(Xp: np.ndarray) -> np.ndarray:
        return simulate_model(orbit.model(), Xp, periods=1, steps_per_period=steps_per_period).X[:, -1]

    return period_map


def _unscaled(orbit: HoverOrbit, A: np.ndarray) -> np.ndarray:
    """A Jacobian in normalised coordinates as one in the unscaled error coordinates."""
    pv = np.asarray(orbit.scales, dtype=float)
    return pv[:, None] * np.asarray(A) / pv[None, :]


def monodromy_matrix(orbit: HoverOrbit, *, steps_per_period: int = 100, rel_step: float = CHECK_STEP,
                     period_map: PeriodMap | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(M, M_check)`` in the unscaled error coordinates [m, rad, m/s, rad/s].

    Open loop (``period_map`` None): ``M`` is the one home's exact Jacobian
    (:func:`~fwuav_drake.systems.period_map.period_map_jacobians`, ``steps_per_period`` CG4 steps),
    ``M_check`` the Richardson differences of the integrator's period at steps ``rel_step * PV``.
    ``period_map`` (period-start states (n,18) -> period-end states (n,18), e.g. a closed loop): both
    from :func:`~fwuav_drake.systems.period_map.differenced_period_map`, ``M`` at steps ``rel_step``
    (and half), ``M_check`` at 4x smaller ones.
    """
    if period_map is None:
        f = _open_loop_map(orbit, steps_per_period)
        exact = period_map_jacobians(orbit, steps_per_period=steps_per_period)
        return _unscaled(orbit, exact.A), _unscaled(orbit, differenced_period_map(orbit, f, rel_step=rel_step).A)
    d = differenced_period_map(orbit, period_map, rel_step=rel_step)
    return _unscaled(orbit, d.A), _unscaled(orbit, d.A_check)


def multipliers_sorted(A: np.ndarray) -> np.ndarray:
    """Eigenvalues of ``A`` sorted by decreasing modulus."""
    w = np.linalg.eigvals(A)
    return w[np.argsort(-np.abs(w), kind="stable")]


def floquet_analysis(orbit: HoverOrbit, *, steps_per_period: int = 100, rel_step: float = CHECK_STEP) -> FloquetResult:
    """Monodromy matrix and Floquet multipliers of ``orbit`` (see the module docstring)."""
    steps_per_period = check_int(steps_per_period, "steps_per_period", minimum=1)
    M, M_check = monodromy_matrix(orbit, steps_per_period=steps_per_period, rel_step=rel_step)
    return FloquetResult(monodromy=M, multipliers=multipliers_sorted(M), multipliers_check=multipliers_sorted(M_check),
                         period=orbit.period, steps_per_period=steps_per_period, rel_step=rel_step)  # fmt: skip
