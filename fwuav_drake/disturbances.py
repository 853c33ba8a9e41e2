"""Disturbances of the plant: wind, gusts, turbulence and model-parameter errors.

A :class:`Disturbance` is the one description of how the *plant* differs from the nominal model
the controller and the orbit were made for. :meth:`Disturbance.plant_model` builds the perturbed
:class:`~fwuav_drake.model.FlappingWingModel` from the nominal one; the policy (or the MPC expert)
and the orbit stay nominal. Every field is checked on construction (one line naming the field),
and a disturbance round-trips through JSON (:meth:`Disturbance.to_dict` / :meth:`Disturbance.from_dict`).

Air motion (inertial frame: x forward, y right, z down; m/s), summed:

* ``wind``: a steady air velocity (3-vector);
* ``gusts``: :class:`OneCosineGust` discrete gusts, ``v(t) = peak (1 - cos(2 pi (t - start)/duration)) / 2``
  for ``start <= t <= start + duration`` and zero outside (the "1-cosine" gust of the airworthiness
  standards), peaking at ``peak`` at the window's middle;
* ``turbulence``: a :class:`SineTurbulence`, a sum of sines with log-spaced frequencies and phases
  drawn from its explicit ``seed``: each axis has the given root-mean-square speed.

Only a steady wind keeps the plant's wind a constant vector, which the compiled CG4 kernel runs in
one call per period; gusts or turbulence make it the callable :class:`WindField` (step-wise path).

Parameter errors (:class:`PlantPerturbation`, scale factors, 1 = nominal):

* ``thorax_mass``, ``abdomen_mass``, ``wing_mass``: the body is that much denser, shape unchanged:
  its mass and its inertia tensor (about any point) scale by the factor;
* ``thorax_inertia``, ``abdomen_inertia``, ``wing_inertia``: the inertia about the body's own centre
  of mass scales, mass and centre of mass unchanged (the stored appendage inertias are about their
  joints, ``model.md`` section 2: ``J' = k (J - m P(nu)) + m P(nu)``, ``P(nu) = |nu|^2 I - nu nu^T``);
* ``wing_size``: both wings scaled geometrically by ``s`` at fixed wing mass: span ``l`` and every
  length of the planform (chord, leading and trailing edges, so the blade-element chord
  ``c'(r) = s c(r/s)``), centre of mass ``nu`` and ``r_cp`` by ``s``, area ``S`` by ``s^2``, the
  root inertia by ``s^2``; the joints ``mu`` stay (combine with ``wing_mass = s^2`` for the same areal density);
* ``frequency``: the wings (and the abdomen) beat at ``k f``. The controller stays synchronised with
  the wing beat: it decides once per *actual* stroke, at the plant's phase 0, and applies its slopes
  [rad/s] over the actual period; its post-processing (the slope bound ``0.5 f``) keeps the nominal
  ``f`` it was built with. Period ``k`` of an evaluation is the plant's ``k``-th stroke.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from .model import FlappingWingModel
from .morphology import Morphology
from .validation import three_numbers

__all__ = ["OneCosineGust", "SineTurbulence", "WindField", "PlantPerturbation", "Disturbance", "BODIES",
           "DISTURBANCE_FORMAT"]

DISTURBANCE_FORMAT = "fwuav-disturbance"
#: The bodies a mass or inertia factor names.
BODIES = ("thorax", "abdomen", "wing")


#: the largest air speed a disturbance may give [m/s] (a steady wind, a gust peak, a turbulence
#: rms per axis): a storm's, far beyond what a hovering flapping MAV of ~0.5 m span can meet; a
#: larger value is a unit error, not an experiment
MAX_AIR_SPEED = 100.0
#: the most turbulence sines: the air velocity is a sum over them at every integration step
MAX_SINES = 10_000


def _air_speed(value: Any, name: str) -> tuple[float, float, float]:
    """A finite 3-vector whose norm is at most :data:`MAX_AIR_SPEED` [m/s]."""
    v = _vector(value, name)
    if math.hypot(*v) > MAX_AIR_SPEED:  # hypot scales: no overflow for 1e200 components
        raise ValueError(f"{name} must be at most {MAX_AIR_SPEED:g} m/s in magnitude, got {list(v)}")
    return v


def _vector(value: Any, name: str) -> tuple[float, float, float]:
    if value is None:  # three_numbers reads None as still air; a disturbance field must be given
        raise ValueError(f"{name} must be three finite numbers [m/s], got None")
    return tuple(float(x) for x in three_numbers(value, name))  # type: ignore[return-value]


def _number(value: Any, name: str, *, positive: bool = False, non_negative: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not math.isfinite(float(value)):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    v = float(value)
    if positive and not v > 0:
        raise ValueError(f"{name} must be positive, got {value!r}")
    if non_negative and v < 0:
        raise ValueError(f"{name} must be non-negative, got {value!r}")
    return v


def _fields_from(cls: type, data: Mapping[str, Any], what: str) -> dict[str, Any]:
    if not isinstance(data, Mapping):
        raise ValueError(f"{what} must be a JSON object, got {data!r}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{what} has unknown fields {unknown}; expected some of {sorted(names)}")
    return dict(data)


@dataclass(frozen=True)
class OneCosineGust:
    """A discrete 1-cosine gust: ``peak (1 - cos(2 pi (t - start)/duration)) / 2`` on
    ``[start, start + duration]``, zero outside.

    Attributes:
        start: start time [s] (``t = 0`` is the start of the run, the orbit's phase 0).
        duration: length of the window [s]; the peak is at ``start + duration / 2``.
        peak: the inertial air velocity at the peak [m/s] (3-vector).
    """

    start: float
    duration: float
    peak: tuple[float, float, float]

    def __post_init__(self) -> None:
        object.__setattr__(self, "start", _number(self.start, "gust start [s]", non_negative=True))
        object.__setattr__(self, "duration", _number(self.duration, "gust duration [s]", positive=True))
        object.__setattr__(self, "peak", _air_speed(self.peak, "gust peak"))

    def velocity(self, t: np.ndarray) -> np.ndarray:
        """Air velocity [m/s] at times ``t`` [s], shape ``t.shape + (3,)``."""
        t = np.asarray(t, dtype=float)
        tau = (t - self.start) / self.duration
        inside = (tau >= 0.0) & (tau <= 1.0)
        shape = np.where(inside, 0.5 * (1.0 - np.cos(2.0 * np.pi * np.where(inside, tau, 0.0))), 0.0)
        return shape[..., None] * np.asarray(self.peak)

    def to_dict(self) -> dict[str, Any]:
        return {"start": self.start, "duration": self.duration, "peak": list(self.peak)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "OneCosineGust":
        return cls(**_fields_from(cls, data, "gust"))


@dataclass(frozen=True)
class SineTurbulence:
    """Continuous turbulence as a sum of sines: on axis ``j``,
    ``v_j(t) = rms_j sqrt(2/n) sum_i sin(2 pi f_i t + phase_ij)``, with ``n`` frequencies ``f_i``
    log-spaced over ``[f_min, f_max]`` (equal power per log-frequency band) and phases uniform on
    ``[0, 2 pi)`` drawn from ``numpy.random.default_rng(seed)``. Each axis's mean square over a long
    time is ``rms_j^2``. (A Dryden spectrum needs a mean airspeed, which a hover does not have.)

    Attributes:
        rms: root-mean-square air speed per inertial axis [m/s] (non-negative, not all zero).
        f_min, f_max: the band [Hz], ``0 < f_min <= f_max``.
        n_sines: number of frequencies.
        seed: seed of the phases (explicit: the same seed gives the same air motion).
    """

    rms: tuple[float, float, float]
    f_min: float = 0.2
    f_max: float = 5.0
    n_sines: int = 20
    seed: int = 0
    _table: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        rms = _air_speed(self.rms, "turbulence rms")
        if min(rms) < 0 or max(rms) == 0:
            raise ValueError(f"turbulence rms must be non-negative and not all zero [m/s], got {self.rms!r}")
        object.__setattr__(self, "rms", rms)
        object.__setattr__(self, "f_min", _number(self.f_min, "turbulence f_min [Hz]", positive=True))
        object.__setattr__(self, "f_max", _number(self.f_max, "turbulence f_max [Hz]", positive=True))
        if self.f_max < self.f_min:
            raise ValueError(f"turbulence f_max {self.f_max} Hz is below f_min {self.f_min} Hz")
        for name, low, high in (("n_sines", 1, MAX_SINES), ("seed", 0, 2**32 - 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not low <= v <= high:
                raise ValueError(f"turbulence {name} must be an integer in {low} .. {high}, got {v!r}")
            object.__setattr__(self, name, int(v))
        freqs = np.geomspace(self.f_min, self.f_max, self.n_sines)
        phases = np.random.default_rng(self.seed).uniform(0.0, 2.0 * np.pi, (self.n_sines, 3))
        object.__setattr__(self, "_table", (2.0 * np.pi * freqs[:, None], phases, np.sqrt(2.0 / self.n_sines)
                                            * np.asarray(self.rms)))

    def components(self) -> tuple[np.ndarray, np.ndarray]:
        """``(frequencies (n,) [Hz], phases (n, 3) [rad])``."""
        omega, phases, _ = self._table
        return omega[:, 0] / (2.0 * np.pi), phases.copy()

    def velocity(self, t: np.ndarray) -> np.ndarray:
        """Air velocity [m/s] at times ``t`` [s], shape ``t.shape + (3,)``."""
        t = np.asarray(t, dtype=float)
        omega, phases, amplitude = self._table
        s = np.sin(t[..., None, None] * omega + phases)  # t.shape + (n, 3)
        return s.sum(-2) * amplitude

    def to_dict(self) -> dict[str, Any]:
        return {"rms": list(self.rms), "f_min": self.f_min, "f_max": self.f_max, "n_sines": self.n_sines,
                "seed": self.seed}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "SineTurbulence":
        return cls(**_fields_from(cls, data, "turbulence"))


@dataclass(frozen=True)
class WindField:
    """A time-varying inertial air velocity: ``steady + sum of gusts + turbulence`` [m/s].

    The plant model's ``wind`` when a disturbance has gusts or turbulence (a picklable callable
    ``v(t) -> (B,3)``, so evaluation workers get it); its :meth:`to_dict` makes the model's
    ``describe()`` (and so checkpoint and resume fingerprints) name it exactly.
    """

    steady: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gusts: tuple[OneCosineGust, ...] = ()
    turbulence: SineTurbulence | None = None

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        if t.size > 1 and t.ndim == 1 and t[0] == t.min() == t.max():  # a batch at one time (the evaluator's)
            return np.broadcast_to(self(t[:1]), t.shape + (3,))
        v = np.broadcast_to(np.asarray(self.steady), t.shape + (3,)).copy()
        for g in self.gusts:
            v += g.velocity(t)
        if self.turbulence is not None:
            v += self.turbulence.velocity(t)
        return v

    def to_dict(self) -> dict[str, Any]:
        return {"steady": list(self.steady), "gusts": [g.to_dict() for g in self.gusts],
                "turbulence": None if self.turbulence is None else self.turbulence.to_dict()}


_SCALE_FIELDS = ("thorax_mass", "abdomen_mass", "wing_mass", "thorax_inertia", "abdomen_inertia", "wing_inertia",
                 "wing_size", "frequency")


@dataclass(frozen=True)
class PlantPerturbation:
    """Model-parameter errors of the plant as scale factors (1 = nominal; see the module docstring
    for what each one changes). Every factor must be finite and positive."""

    thorax_mass: float = 1.0  #: thorax mass and inertia (a denser thorax)
    abdomen_mass: float = 1.0  #: abdomen mass and inertia
    wing_mass: float = 1.0  #: both wings' mass and inertia
    thorax_inertia: float = 1.0  #: thorax inertia about its centre of mass
    abdomen_inertia: float = 1.0  #: abdomen inertia about its centre of mass
    wing_inertia: float = 1.0  #: both wings' inertia about their centres of mass
    wing_size: float = 1.0  #: both wings scaled geometrically, at fixed mass
    frequency: float = 1.0  #: wing-beat frequency

    def __post_init__(self) -> None:
        for name in _SCALE_FIELDS:
            object.__setattr__(self, name, _number(getattr(self, name), f"{name.replace('_', ' ')} scale factor",
                                                   positive=True))

    @property
    def is_nominal(self) -> bool:
        """Every factor is exactly 1."""
        return all(getattr(self, k) == 1.0 for k in _SCALE_FIELDS)

    def changed(self) -> dict[str, float]:
        """The factors that are not 1."""
        return {k: getattr(self, k) for k in _SCALE_FIELDS if getattr(self, k) != 1.0}

    def morphology(self, nominal: Morphology) -> Morphology:
        """The perturbed morphology (``nominal`` itself when no mass, inertia or size factor is set)."""
        c = {k: v for k, v in self.changed().items() if k != "frequency"}
        if not c:
            return nominal
        m = {f.name: getattr(nominal, f.name) for f in dataclasses.fields(nominal)}
        s = self.wing_size
        if s != 1.0:
            for side in ("R", "L"):
                m[f"nu_{side}"] = m[f"nu_{side}"] * s
                m[f"J_{side}"] = m[f"J_{side}"] * s**2
            for poly in ("cr_poly", "cr_LE_poly", "cr_TE_poly"):  # c'(r) = s c(r/s), highest power first
                p = np.asarray(m[poly], dtype=float)
                m[poly] = p * s ** (1.0 - np.arange(p.size - 1, -1, -1))
            m.update(l=m["l"] * s, S=m["S"] * s**2, r_cp=m["r_cp"] * s)
        for body, keys in (("thorax", (("m_B", "J_B", None),)), ("abdomen", (("m_A", "J_A", "nu_A"),)),
                           ("wing", (("m_R", "J_R", "nu_R"), ("m_L", "J_L", "nu_L")))):
            k_mass, k_inertia = getattr(self, f"{body}_mass"), getattr(self, f"{body}_inertia")
            for mass, inertia, centre in keys:
                if k_mass != 1.0:  # denser: every inertia scales with the mass
                    m[mass], m[inertia] = m[mass] * k_mass, m[inertia] * k_mass
                if k_inertia != 1.0:  # about the body's own centre of mass
                    nu = np.zeros(3) if centre is None else np.asarray(m[centre], dtype=float)
                    shift = m[mass] * (np.dot(nu, nu) * np.eye(3) - np.outer(nu, nu))
                    m[inertia] = k_inertia * (m[inertia] - shift) + shift
        text = ", ".join(f"{k} x{v:g}" for k, v in c.items())
        m["source"] = f"{nominal.source}; perturbed: {text}"
        return Morphology(**m)

    def to_dict(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in _SCALE_FIELDS}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "PlantPerturbation":
        return cls(**_fields_from(cls, data, "plant parameters"))


@dataclass(frozen=True)
class Disturbance:
    """How the plant differs from the nominal model (see the module docstring).

    Attributes:
        wind: steady inertial air velocity [m/s] (x forward, y right, z down).
        gusts: discrete 1-cosine gusts, summed.
        turbulence: continuous sum-of-sines turbulence, or None.
        parameters: model-parameter errors.
    """

    wind: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gusts: tuple[OneCosineGust, ...] = ()
    turbulence: SineTurbulence | None = None
    parameters: PlantPerturbation = PlantPerturbation()

    def __post_init__(self) -> None:
        object.__setattr__(self, "wind", _air_speed(self.wind, "steady wind"))
        gusts = tuple(self.gusts) if isinstance(self.gusts, (list, tuple)) else None
        if gusts is None or not all(isinstance(g, OneCosineGust) for g in gusts):
            raise ValueError(f"gusts must be a sequence of OneCosineGust, got {self.gusts!r}")
        object.__setattr__(self, "gusts", gusts)
        if self.turbulence is not None and not isinstance(self.turbulence, SineTurbulence):
            raise ValueError(f"turbulence must be a SineTurbulence or None, got {self.turbulence!r}")
        if not isinstance(self.parameters, PlantPerturbation):
            raise ValueError(f"parameters must be a PlantPerturbation, got {self.parameters!r}")

    @classmethod
    def steady_wind(cls, speed: float, direction: Any, **others: Any) -> "Disturbance":
        """A steady wind of ``speed`` [m/s] along ``direction`` (a non-zero inertial 3-vector, normalised here)."""
        speed = _number(speed, "wind speed [m/s]", non_negative=True)
        if speed > MAX_AIR_SPEED:
            raise ValueError(f"wind speed must be at most {MAX_AIR_SPEED:g} m/s, got {speed:g}")
        d = np.asarray(_vector(direction, "wind direction"))
        big = float(np.max(np.abs(d)))
        if big == 0:
            raise ValueError("wind direction must be a non-zero 3-vector")
        d = d / big  # first: the norm of 1e200 components overflows (it made a zero wind)
        return cls(wind=tuple(speed * d / float(np.linalg.norm(d))), **others)

    @property
    def is_zero(self) -> bool:
        """No air motion and no parameter error: the plant is the nominal model."""
        return not any(self.wind) and not self.gusts and self.turbulence is None and self.parameters.is_nominal

    @property
    def time_varying(self) -> bool:
        """The air motion depends on time (gusts or turbulence): the plant's wind is a callable."""
        return bool(self.gusts) or self.turbulence is not None

    def wind_field(self) -> Any:
        """The plant model's ``wind``: the steady 3-vector (an array), or a :class:`WindField`."""
        if self.time_varying:
            return WindField(steady=self.wind, gusts=self.gusts, turbulence=self.turbulence)
        return np.asarray(self.wind, dtype=float)

    def plant_model(self, nominal: FlappingWingModel) -> FlappingWingModel:
        """The perturbed plant built from ``nominal`` (``nominal`` itself for a zero disturbance).

        A nominal model that already has a wind is refused: the disturbance is the one place the
        plant's air motion is set."""
        if not isinstance(nominal, FlappingWingModel):
            raise TypeError(f"nominal must be a FlappingWingModel, got {type(nominal).__name__}")
        if self.is_zero:
            return nominal
        if callable(nominal.wind) or np.any(nominal.wind):
            raise ValueError("the nominal model already has a wind; give the disturbance a still-air model")
        p = self.parameters
        kinematics = nominal.kinematics
        if p.frequency != 1.0:
            kinematics = kinematics.replace(f=float(kinematics.f) * p.frequency)
        return nominal.replace(kinematics=kinematics, morphology=p.morphology(nominal.morphology),
                               wind=self.wind_field())

    def describe(self) -> str:
        """A short human-readable label ("nominal" for a zero disturbance)."""
        parts = []
        if any(self.wind):
            parts.append(f"wind ({', '.join(f'{w:g}' for w in self.wind)}) m/s")
        for g in self.gusts:
            parts.append(f"1-cosine gust ({', '.join(f'{w:g}' for w in g.peak)}) m/s at {g.start:g} s for {g.duration:g} s")
        if self.turbulence is not None:
            tb = self.turbulence
            parts.append(f"turbulence rms ({', '.join(f'{w:g}' for w in tb.rms)}) m/s, {tb.f_min:g}-{tb.f_max:g} Hz")
        parts += [f"{k.replace('_', ' ')} x{v:g}" for k, v in self.parameters.changed().items()]
        return "; ".join(parts) if parts else "nominal"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready mapping that :meth:`from_dict` reads back exactly."""
        return {"format": DISTURBANCE_FORMAT, "wind": list(self.wind), "gusts": [g.to_dict() for g in self.gusts],
                "turbulence": None if self.turbulence is None else self.turbulence.to_dict(),
                "parameters": self.parameters.to_dict()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Disturbance":
        """Read :meth:`to_dict`'s mapping; missing fields are nominal, unknown ones are refused."""
        d = _fields_from(cls, {k: v for k, v in data.items() if k != "format"} if isinstance(data, Mapping) else data,
                         "disturbance")
        if isinstance(data, Mapping) and data.get("format", DISTURBANCE_FORMAT) != DISTURBANCE_FORMAT:
            raise ValueError(f"disturbance format {data['format']!r} is not {DISTURBANCE_FORMAT!r}")
        gusts = d.get("gusts", [])
        if not isinstance(gusts, (list, tuple)):
            raise ValueError(f"disturbance gusts must be a list, got {gusts!r}")
        return cls(wind=d.get("wind", (0.0, 0.0, 0.0)), gusts=tuple(OneCosineGust.from_dict(g) for g in gusts),
                   turbulence=None if d.get("turbulence") is None else SineTurbulence.from_dict(d["turbulence"]),
                   parameters=PlantPerturbation.from_dict(d.get("parameters", {})))
