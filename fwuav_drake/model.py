"""The flapping-wing model: morphology, nominal wing kinematics, variant, abdomen mode and wind.

``FlappingWingModel`` is the one entry point to the physics. It validates its inputs and calls
:func:`fwuav_drake.dynamics.evaluate_dynamics`; the integrators, Drake systems, expert and
evaluators all go through it.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any, Callable

import numpy as np

from ._fast_ops import to_batch
from .aerodynamics import blade_stations
from .dynamics import DynamicsTerms, evaluate_acceleration, evaluate_dynamics
from .kinematics import WingKinematics
from .morphology import VARIANTS, Morphology, monarch_morphology
from .so3 import rotation_derivative_components
from .state import as_state_batch, attitude_components, state_from_components, validate_state

__all__ = ["FlappingWingModel", "ABDOMEN_MODES", "MECHANICS"]

#: Equations of motion of each variant (see ``FlappingWingModel.mechanics``).
MECHANICS = {"consistent": "multibody", "reference": "published"}

ABDOMEN_MODES = ("oscillating", "fixed", "absent")

WindField = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True, eq=False)
class FlappingWingModel:
    """Monarch flapping-wing model of ``model.md``.

    Args:
        kinematics: nominal wing and abdomen kinematics (the orbit's).
        variant: ``"consistent"`` (default; blade velocity with ``Q^T Omega`` and the derived
            morphology) or ``"reference"`` (``Q Omega`` and the stored reference morphology).
        abdomen: ``"oscillating"``, ``"fixed"`` (held at ``theta_A_0``) or ``"absent"``.
        wind: inertial air velocity [m/s], a constant 3-vector or a callable ``v(t) -> (B,3)``
            of time [s]; it replaces ``xdot`` by ``xdot - v_wind`` in the blade velocity.
        morphology: overrides the variant's default morphology.
    """

    kinematics: WingKinematics
    variant: str = "consistent"
    abdomen: str = "oscillating"
    wind: Any = None
    morphology: Morphology | None = None
    _constants: Any = field(init=False, repr=False)
    _wind_is_zero: bool = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown model variant {self.variant!r}; expected one of {VARIANTS}")
        if self.abdomen not in ABDOMEN_MODES:
            raise ValueError(f"unknown abdomen mode {self.abdomen!r}; expected one of {ABDOMEN_MODES}")
        if self.morphology is None:
            object.__setattr__(self, "morphology", monarch_morphology(self.variant))
        wind = self.wind
        if wind is None:
            wind = np.zeros(3)
        if not callable(wind):
            wind = np.asarray(wind, dtype=float)
            if wind.shape != (3,) or not np.all(np.isfinite(wind)):
                raise ValueError(f"wind must be a finite 3-vector [m/s] or a callable, got {self.wind!r}")
        object.__setattr__(self, "wind", wind)
        object.__setattr__(self, "_wind_is_zero", (not callable(wind)) and not np.any(wind))
        object.__setattr__(self, "_constants", _constants(self.morphology, self.abdomen))

    # ------------------------------------------------------------------ properties
    @property
    def frequency(self) -> float:
        """Flapping frequency [Hz]."""
        return float(self.kinematics.f)

    @property
    def period(self) -> float:
        """Flapping period [s]."""
        return 1.0 / float(self.kinematics.f)

    @property
    def mechanics(self) -> str:
        """``"multibody"`` (consistent variant: the free-part Euler-Lagrange rows, equal to Newton-Euler
        multibody mechanics) or ``"published"`` (reference variant: ``model.md`` section 6, whose
        ``- C`` elimination applies each appendage's joint-torque reaction to the thorax twice)."""
        return MECHANICS[self.variant]

    @property
    def mass(self) -> float:
        """Total mass of the bodies present [kg]."""
        return float(self._constants.m)

    def replace(self, **changes: Any) -> "FlappingWingModel":
        """A copy with some fields changed (e.g. ``kinematics=...``)."""
        return dataclasses.replace(self, **changes)

    def wind_velocity(self, t: np.ndarray) -> np.ndarray:
        """Inertial wind velocity [m/s] at times ``t`` (B,), shape (B,3)."""
        if callable(self.wind):
            out = np.asarray(self.wind(t), dtype=float)
            return np.broadcast_to(out, np.shape(t) + (3,))
        return np.broadcast_to(self.wind, np.shape(t) + (3,))

    def describe(self) -> dict[str, Any]:
        """JSON-ready description of the model (variant, abdomen, wind, morphology, kinematics)."""
        return {
            "variant": self.variant,
            "abdomen": self.abdomen,
            "mechanics": self.mechanics,
            "wind": _describe_wind(self.wind),
            "morphology": self.morphology.to_dict(),
            "kinematics": self.kinematics.to_dict(),
        }

    # ------------------------------------------------------------------ physics
    def terms(self, t: Any, X: np.ndarray, delta: np.ndarray | None = None, *, validate: bool = True,
              wind: np.ndarray | None = None) -> DynamicsTerms:
        """All intermediate quantities of the right-hand side (see :class:`DynamicsTerms`);
        ``wind`` (3,) [m/s, inertial] replaces the model's wind when given."""
        Xb = self._check(X, delta) if validate else as_state_batch(X)[0]
        return evaluate_dynamics(self, t, Xb, delta, wind=None if wind is None else tuple(np.asarray(wind, float)))

    def acceleration(self, t: Any, X: np.ndarray, delta: np.ndarray | None = None, *, validate: bool = True) -> np.ndarray:
        """Thorax acceleration ``(xddot [m/s^2], Omegadot [rad/s^2])``: (6,) or (B,6).

        Args:
            t: time [s] since the orbit phase 0, scalar or (B,).
            X: state (18,) or (B,18) in the layout of :mod:`fwuav_drake.state`.
            delta: wing-kinematics deviations (6,) or (B,6) [rad], or None.
            validate: check finiteness, shapes and that ``R`` is a rotation (to 1e-6).
        """
        Xb, single = as_state_batch(X)
        if validate:
            self._check(Xb, delta)
        acc = evaluate_acceleration(self, t, Xb, delta)
        return acc[0] if single else acc

    def state_derivative(self, t: Any, X: np.ndarray, delta: np.ndarray | None = None, *, validate: bool = True) -> np.ndarray:
        """``dX/dt`` on the 18-vector: ``(xdot, vec(R hat(Omega)), xddot, Omegadot)``."""
        Xb, single = as_state_batch(X)
        acc = self.acceleration(t, Xb, delta, validate=validate)
        c = np.ascontiguousarray(Xb.T)
        Om = (c[15], c[16], c[17])
        Rdot = rotation_derivative_components(attitude_components(c), Om)
        out = to_batch(state_from_components((c[12], c[13], c[14]), Rdot, acc.T[0:3], acc.T[3:6]), Xb.shape[0])
        return out[0] if single else out

    def _check(self, X: np.ndarray, delta: np.ndarray | None) -> np.ndarray:
        Xb = validate_state(X)
        if delta is not None:
            d = np.asarray(delta, dtype=float)
            if d.shape not in ((6,), (Xb.shape[0], 6)):
                raise ValueError(f"wing deviation must have shape (6,) or ({Xb.shape[0]}, 6), got {d.shape}")
            if not np.all(np.isfinite(d)):
                raise ValueError("wing deviation contains non-finite values")
        return Xb


def _describe_wind(wind: Any) -> Any:
    """The wind in ``describe()``: the 3-vector, a callable's own ``to_dict()`` when it has one (a
    :class:`fwuav_drake.disturbances.WindField`, so fingerprints tell two gusts apart), else ``"callable"``."""
    if not callable(wind):
        return np.asarray(wind).tolist()
    to_dict = getattr(wind, "to_dict", None)
    return to_dict() if callable(to_dict) else "callable"


def _constants(morph: Morphology, abdomen: str) -> SimpleNamespace:
    """Per-model constants, stacked over appendages (right, left[, abdomen])."""
    names = ["R", "L"] + ([] if abdomen == "absent" else ["A"])
    m_i = np.array([getattr(morph, f"m_{k}") for k in names])[:, None, None]
    return SimpleNamespace(
        names=names,
        has_abdomen=abdomen != "absent",
        abdomen_fixed=abdomen == "fixed",
        m_i=m_i,
        m=float(morph.m_B + m_i.sum()),
        mu=np.stack([getattr(morph, f"mu_{k}") for k in names])[:, None, :],
        nu=np.stack([getattr(morph, f"nu_{k}") for k in names])[:, None, :],
        J=np.stack([getattr(morph, f"J_{k}") for k in names])[:, None, :, :],
        J_B=np.asarray(morph.J_B),
        g=float(morph.g),
        stations=blade_stations(morph),
        side_sign=np.array([1.0, -1.0])[:, None],
    )
