"""The periodic orbit: ``HoverOrbit`` (also ``Orbit``), its desired state, its symmetries and its
file content.

An orbit is periodic up to a translation: ``X(T) = X0`` but for the position, which advances by
``v T`` (``v`` the mean inertial velocity; ``v = 0`` is a hover), in a steady wind ``w`` (zero in
still air). The desired state at time ``t`` is ``x_d(t) = x_periodic(t mod T) + v t`` with the
rest periodic (:meth:`HoverOrbit.desired_state`, the one place every error against the orbit is
measured from). Heading is a symmetry of the model (:func:`turned_orbit`) and a steady wind is the
same orbit seen from the ground (:func:`orbit_in_wind`). Files, shipped orbits and fingerprints:
:mod:`fwuav_drake.orbit`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from .kinematics import WingKinematics
from .model import ABDOMEN_MODES, MECHANICS, FlappingWingModel
from .morphology import VARIANTS, Morphology
from .so3 import rot_z
from .state import pack_state, unpack_state, validate_state
from .tracking import perturbation_scales
from .validation import check_int, three_numbers

__all__ = ["HoverOrbit", "Orbit", "orbit_from_dict", "orbit_heading", "turned_orbit", "orbit_in_wind", "ORBIT_FORMAT",
           "ORBIT_FORMAT_VERSION", "FREQUENCY_RANGE_HZ", "MAX_STEPS_PER_PERIOD"]

ORBIT_FORMAT = "fwuav-orbit"
ORBIT_FORMAT_VERSION = 1
#: Flapping frequencies an orbit may have [Hz]: insects and flapping MAVs of the Monarch's size
#: flap at about 5-50 Hz (the shipped orbits: 11.8 Hz); outside 1-100 Hz the file is a mistake
#: (a unit error, a corrupt number), not a hover of this model (docs/orbits.md).
FREQUENCY_RANGE_HZ = (1.0, 100.0)
#: Largest ``steps_per_period`` of an orbit file (a period sampled at 1e5 steps is already 14 MB).
MAX_STEPS_PER_PERIOD = 100_000


@dataclass(frozen=True, eq=False)
class HoverOrbit:
    """A periodic orbit of the flapping-wing model: a hover, or flight at a mean velocity.

    Attributes:
        variant: model variant the orbit is periodic under.
        kinematics: nominal wing and abdomen kinematics (frequency included).
        X0: state at phase 0 (18,).
        morphology: the morphology the orbit was made with.
        abdomen: abdomen mode of the model.
        scales: perturbation scales ``PV`` (12,) [m, rad, m/s, rad/s]; computed from one
            sampled period by the reference rule when not given.
        steps_per_period: CG4 steps per period used to sample the orbit and compute ``PV``.
        info: provenance, residuals, objective, solver and status, wall time (JSON-ready).
        velocity: mean inertial velocity ``v`` [m/s] (3,): ``x(T) = x(0) + v T``; None is 0 (a hover).
        wind: the steady inertial wind ``w`` [m/s] (3,) the orbit is periodic in; None is still air.
            The air-relative mean velocity is ``v - w``.
    """

    variant: str
    kinematics: WingKinematics
    X0: np.ndarray
    morphology: Morphology
    abdomen: str = "oscillating"
    scales: np.ndarray | None = None
    steps_per_period: int = 100
    info: dict[str, Any] = field(default_factory=dict)
    velocity: Any = None
    wind: Any = None

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"orbit variant {self.variant!r} is not one of {VARIANTS}")
        if self.abdomen not in ABDOMEN_MODES:
            raise ValueError(f"orbit abdomen mode {self.abdomen!r} is not one of {ABDOMEN_MODES}")
        object.__setattr__(self, "steps_per_period", check_int(self.steps_per_period, "orbit steps_per_period",
                                                               minimum=1, maximum=MAX_STEPS_PER_PERIOD))
        f_low, f_high = FREQUENCY_RANGE_HZ
        if not (np.ndim(self.kinematics.f) == 0 and f_low <= float(self.kinematics.f) <= f_high):
            raise ValueError(f"orbit flapping frequency f = {self.kinematics.f!r} Hz is outside the accepted "
                             f"{f_low:g}..{f_high:g} Hz")
        X0 = validate_state(np.asarray(self.X0, dtype=float), name="orbit X0")[0].copy()
        X0.setflags(write=False)
        object.__setattr__(self, "X0", X0)
        for name in ("velocity", "wind"):
            object.__setattr__(self, name, three_numbers(getattr(self, name), f"orbit {name}"))
        if self.scales is None:  # in the air's frame, translation removed: neither is a perturbation scale
            air = self.periodic_samples - np.concatenate([np.zeros(12), self.wind, np.zeros(3)])
            object.__setattr__(self, "scales", perturbation_scales(air))
        pv = np.array(self.scales, dtype=float)
        if pv.shape != (12,) or np.any(~np.isfinite(pv)) or np.any(pv <= 0):
            raise ValueError(f"orbit perturbation scales must be 12 positive numbers, got {self.scales!r}")
        pv.setflags(write=False)
        object.__setattr__(self, "scales", pv)

    @property
    def frequency(self) -> float:
        """Flapping frequency [Hz]."""
        return float(self.kinematics.f)

    @property
    def period(self) -> float:
        """Flapping period [s]."""
        return 1.0 / self.frequency

    @property
    def is_moving(self) -> bool:
        """Whether the mean velocity is not zero (``False``: a hover, ``x(T) = x(0)``)."""
        return bool(np.any(self.velocity != 0))

    @property
    def air_velocity(self) -> np.ndarray:
        """Mean air-relative velocity ``v - w`` [m/s] (3,)."""
        return self.velocity - self.wind

    def model(self, *, variant: str | None = None, abdomen: str | None = None, wind: Any = None,
              **overrides: Any) -> FlappingWingModel:
        """The model this orbit belongs to, with optional changes.

        ``variant`` other than the orbit's brings that variant's own morphology (unless
        ``morphology=`` is given too); ``abdomen``, ``wind`` and any other ``FlappingWingModel``
        field (``kinematics``, ``morphology``) override the orbit's. None means "the orbit's".
        """
        kw: dict[str, Any] = dict(kinematics=self.kinematics, variant=self.variant, abdomen=self.abdomen,
                                  morphology=self.morphology)
        if variant is not None and variant != self.variant:
            kw.update(variant=variant, morphology=None)
        if abdomen is not None:
            kw["abdomen"] = abdomen
        if wind is not None:  # the whole inertial wind: it replaces the orbit's own
            kw["wind"] = wind
        elif np.any(self.wind != 0):
            kw["wind"] = self.wind
        kw.update(overrides)
        return FlappingWingModel(**kw)

    @cached_property
    def samples(self):
        """One period sampled at ``steps_per_period`` CG4 steps (a :class:`Trajectory`, K+1 rows)."""
        from .integrators import simulate_model

        return simulate_model(self.model(), self.X0, periods=1, steps_per_period=self.steps_per_period)

    @cached_property
    def periodic_samples(self) -> np.ndarray:
        """One period at ``steps_per_period`` CG4 steps with the translation removed, (K+1, 18):
        row ``k`` is the state at ``t_k = k T / K`` with ``x - v t_k``; row 0 is ``X0``."""
        return _periodic_part(self, self.samples.X, self.steps_per_period)

    def reference_states(self, steps_per_period: int | None = None, periods: int = 1) -> np.ndarray:
        """The desired states (:meth:`desired_state`) at every step of ``periods`` periods:
        (periods K + 1, 18); row ``K`` is ``X0`` again, translated by ``v T``."""
        K = self.steps_per_period if steps_per_period is None else check_int(steps_per_period, "steps_per_period",
                                                                                minimum=1)
        periods = check_int(periods, "periods", minimum=0)
        return self._desired_at_steps(np.arange(periods * K + 1), K)

    def desired_state(self, t: Any, *, steps_per_period: int | None = None) -> np.ndarray:
        """The desired state ``X_d(t)`` [(18,) for a scalar ``t``, else (N, 18)]: the orbit's state at
        phase ``t mod T``, its position advanced by ``v t`` (``x_d(t) = x_periodic(t) + v t``).

        Args:
            t: times [s] of a run that started at phase 0 at ``t = 0``, each on the CG4 grid
                ``k T / steps_per_period`` (period starts ``k T`` are on every grid).
            steps_per_period: the grid's CG4 steps per period (default: the orbit's).
        """
        K = int(steps_per_period or self.steps_per_period)
        tt = np.asarray(t, dtype=float)
        steps = tt.ravel() * K / self.period
        k = np.rint(steps)
        if np.any(np.abs(steps - k) > 1e-6 * np.maximum(1.0, np.abs(steps))):
            raise ValueError(f"desired_state needs times on the grid of {K} steps per period")
        X = self._desired_at_steps(k.astype(np.int64), K, tt.ravel())
        return X[0] if tt.ndim == 0 else X

    def _desired_at_steps(self, k: np.ndarray, K: int, t: np.ndarray | None = None) -> np.ndarray:
        phase = k % K
        if np.any(phase):
            one = self.periodic_samples if K == self.steps_per_period else _periodic_part(self, _sample(self, K), K)
            periodic = one[:-1].copy()
            periodic[0] = self.X0
            X = periodic[phase]
        else:  # period starts only: no sampling needed
            X = np.tile(self.X0, (k.size, 1))
        if self.is_moving:
            times = k * (self.period / K) if t is None else t
            X[:, 0:3] += self.velocity * times[:, None]
        return X

    def trajectory_error(self, t: np.ndarray, X: np.ndarray, *, steps_per_period: int | None = None) -> np.ndarray:
        """The weighted error ``||X(t) - X_d(t)||_W`` of a trajectory against this orbit at every
        recorded time, with the orbit taken at the same phase and translation (``X_d(t)`` from
        :meth:`desired_state`), not only at period starts.

        Args:
            t: times [s] (N,) of a run that started at phase 0 at ``t = 0``, each on the CG4 grid
                ``k T / steps_per_period`` (any sampling of it, e.g. ``record_every`` steps).
            X: the states at those times (N, 18) (or (B, N, 18) for B runs on the same times).
            steps_per_period: the run's CG4 steps per period (default: the orbit's).

        Returns:
            (N,) (or (B, N)) weighted errors (``W`` from the orbit's ``scales``), dimensionless.
        """
        from .tracking import weighted_error_norm

        K = int(steps_per_period or self.steps_per_period)
        t = np.asarray(t, dtype=float)
        if t.ndim != 1:
            raise ValueError(f"trajectory_error needs times (N,) on the grid of {K} steps per period")
        X = np.asarray(X, dtype=float)
        if X.shape[-2:] != (t.size, 18):
            raise ValueError(f"trajectory_error: X must be (N, 18) with N = {t.size} times, got shape {X.shape}")
        try:
            reference = self.desired_state(t, steps_per_period=K)
        except ValueError:
            raise ValueError(f"trajectory_error needs times (N,) on the grid of {K} steps per period") from None
        return weighted_error_norm(X, reference, self.scales)

    def normalised_error(self, t: Any, X: np.ndarray, *, steps_per_period: int | None = None) -> np.ndarray:
        """The policy input ``tracking_error(X, X_d(t)) / PV`` (..., 12) of states ``X`` at times ``t``
        (:meth:`desired_state`)."""
        from .tracking import normalised_error

        return normalised_error(X, self.desired_state(t, steps_per_period=steps_per_period), self.scales)

    def closure(self, steps_per_period: int | None = None) -> float:
        """Weighted closure ``||X(T) - X_d(T)||_W`` of one period simulated from ``X0`` at
        ``steps_per_period`` CG4 steps (default the orbit's), the translation ``v T`` removed."""
        from .tracking import weighted_error_norm

        K = int(steps_per_period or self.steps_per_period)
        X_T = self.samples.X[-1] if K == self.steps_per_period else _sample(self, K)[-1]
        return float(weighted_error_norm(X_T, self._desired_at_steps(np.array([K]), K)[0], self.scales))

    def fingerprint(self) -> dict[str, Any]:
        """What identifies the orbit in saved artefacts (variant, frequency, X0, PV; the velocity and
        wind when not zero, so a hover's fingerprint is the one artefacts stored before orbits moved)."""
        out = {
            "variant": self.variant,
            "abdomen": self.abdomen,
            "frequency": self.frequency,
            "X0": self.X0.tolist(),
            "scales": self.scales.tolist(),
        }
        for name in ("velocity", "wind"):
            if np.any(getattr(self, name) != 0):
                out[name] = getattr(self, name).tolist()
        return out

    def to_dict(self) -> dict[str, Any]:
        """The orbit file content. A hover in still air is written without ``velocity``, exactly as
        before orbits moved, so its file (and every pipeline stage key made from it) is unchanged; a
        moving orbit, or one in a steady wind, records ``velocity`` [m/s, inertial]."""
        moving = {"velocity": self.velocity.tolist()} if np.any(self.velocity != 0) or np.any(self.wind != 0) else {}
        return {
            "format": ORBIT_FORMAT,
            "format_version": ORBIT_FORMAT_VERSION,
            "variant": self.variant,
            "model": {"variant": self.variant, "mechanics": MECHANICS[self.variant], "abdomen": self.abdomen,
                      "wind": self.wind.tolist(), "morphology": self.morphology.to_dict()},
            **moving,
            "kinematics": self.kinematics.to_dict(),
            "frequency": self.frequency,
            "X0": self.X0.tolist(),
            "perturbation_scales": self.scales.tolist(),
            "steps_per_period": int(self.steps_per_period),
            **self.info,
        }  # fmt: skip


#: The name of the orbit class now that orbits move; ``HoverOrbit`` stays its name in the code base.
Orbit = HoverOrbit


def _periodic_part(orbit: HoverOrbit, X: np.ndarray, K: int) -> np.ndarray:
    """Sampled states (K+1, 18) on the grid ``k T / K`` with the translation ``v t_k`` removed."""
    if not orbit.is_moving:
        return X
    out = np.array(X, dtype=float)
    out[:, 0:3] -= orbit.velocity * (np.arange(out.shape[0]) * (orbit.period / K))[:, None]
    return out


def _sample(orbit: HoverOrbit, K: int) -> np.ndarray:
    from .integrators import simulate_model

    return simulate_model(orbit.model(), orbit.X0, periods=1, steps_per_period=K).X


def _from_reference_json(data: dict[str, Any], path: str) -> HoverOrbit:
    return HoverOrbit(
        variant="reference",
        kinematics=WingKinematics.from_dict(data["wing_kinematics"]),
        X0=np.asarray(data["X0"], dtype=float),
        morphology=Morphology.from_dict(data["morphology"], source=str(data.get("source", path))),
        info={"provenance": str(data.get("source", path)), "converted_from": str(path)},
    )


def orbit_from_dict(data: Any, what: str, source: str = "") -> HoverOrbit:
    """The orbit of an orbit file's content ``data`` (this project's format or the reference
    hover-orbit JSON); ``ValueError`` ``"{what} is invalid: ..."`` for bad content."""
    if not isinstance(data, dict):
        raise ValueError(f"{what} does not hold a JSON object")
    try:
        if data.get("format") == ORBIT_FORMAT:
            if int(data.get("format_version", 0)) > ORBIT_FORMAT_VERSION:
                raise ValueError(f"format_version {data['format_version']} is newer than this package reads")
            m = data["model"]
            if data["variant"] not in VARIANTS:
                raise ValueError(f"variant {data['variant']!r} is not one of {', '.join(VARIANTS)}")
            if m["variant"] != data["variant"]:
                raise ValueError("model.variant and variant disagree")
            wind = m.get("wind", [0.0, 0.0, 0.0])
            if "velocity" not in data:  # written before orbits moved: a hover in still air
                _check_still_air(wind)
            mech = m.get("mechanics")
            if mech != MECHANICS[data["variant"]]:
                raise ValueError(
                    f"it was made with {mech or 'unrecorded'} mechanics, but the {data['variant']!r} variant "
                    f"now uses {MECHANICS[data['variant']]!r} mechanics (docs/decisions.md); re-solve it with "
                    "`fwuav orbit solve`"
                )
            info = {k: v for k, v in data.items() if k not in _CORE_KEYS}
            return HoverOrbit(
                variant=data["variant"],
                kinematics=WingKinematics.from_dict(data["kinematics"]),
                X0=np.asarray(data["X0"], dtype=float),
                morphology=Morphology.from_dict(m["morphology"]),
                abdomen=m.get("abdomen", "oscillating"),
                scales=np.asarray(data["perturbation_scales"], dtype=float),
                steps_per_period=data.get("steps_per_period", 100),
                info=info,
                velocity=data.get("velocity"),
                wind=wind,
            )
        if "wing_kinematics" in data and "morphology" in data and "X0" in data:
            return _from_reference_json(data, source)
        raise ValueError("it is neither an fwuav orbit file nor a reference hover-orbit JSON")
    except (KeyError, TypeError, ValueError) as err:
        msg = f"missing field {err}" if isinstance(err, KeyError) else str(err)
        raise ValueError(f"{what} is invalid: {msg}") from None


def _check_still_air(wind: Any) -> None:
    """A file without ``velocity`` holds a hover in still air: its ``model.wind`` must be three zeros
    (a model with wind is made by ``orbit.model(wind=...)``; an orbit in wind records its velocity)."""
    w = three_numbers(wind, "model.wind")
    if np.any(w != 0):
        raise ValueError(f"model.wind is {w.tolist()} m/s, but an orbit is a hover in still air (wind [0, 0, 0]); "
                         "apply wind to the model instead (HoverOrbit.model(wind=...))")


_CORE_KEYS = {"format", "format_version", "variant", "model", "kinematics", "frequency", "X0",
              "perturbation_scales", "steps_per_period", "velocity"}  # fmt: skip


def orbit_heading(orbit: HoverOrbit) -> float:
    """The heading [rad] of an orbit: the direction of its phase-0 body ``x`` axis projected on the
    horizontal plane (0 for every shipped orbit not turned, :func:`turned_orbit` adds its angle)."""
    R = unpack_state(np.asarray(orbit.X0, dtype=float)).R
    return float(np.arctan2(R[1, 0], R[0, 0]))


def turned_orbit(orbit: HoverOrbit, heading: float) -> HoverOrbit:
    """``orbit`` turned about the vertical ``e3`` by ``heading`` [rad] (``x``, ``R``, ``xdot``, ``v`` and
    the wind rotated; ``Omega`` is in the body frame): an orbit too, with the same ``PV``."""
    if heading == 0.0:
        return orbit
    Rz = rot_z(np.asarray(float(heading)))
    s = unpack_state(orbit.X0)
    X0 = pack_state(Rz @ s.x, Rz @ s.R, Rz @ s.xdot, s.Omega)
    return changed_orbit(orbit, X0, Rz @ orbit.velocity, Rz @ orbit.wind, heading_deg=float(np.degrees(heading)))


def orbit_in_wind(orbit: HoverOrbit, wind: Any) -> HoverOrbit:
    """The still-air ``orbit`` seen from the ground in a steady ``wind`` [m/s]: ``xdot + w``, ``v + w``."""
    w = three_numbers(wind, "wind")
    if not np.any(w != 0):
        return orbit
    X0 = np.array(orbit.X0)
    X0[12:15] += w
    return changed_orbit(orbit, X0, orbit.velocity + w, orbit.wind + w)


def changed_orbit(orbit: HoverOrbit, X0: np.ndarray, velocity: Any, wind: Any, **info: Any) -> HoverOrbit:
    """``orbit`` with another ``X0``, velocity and wind (same kinematics, morphology and ``PV``), ``info`` added."""
    return HoverOrbit(variant=orbit.variant, kinematics=orbit.kinematics, X0=X0, morphology=orbit.morphology,
                      abdomen=orbit.abdomen, scales=orbit.scales, steps_per_period=orbit.steps_per_period,
                      info={**orbit.info, **info}, velocity=velocity, wind=wind)
