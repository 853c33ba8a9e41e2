"""Orbits: the periodic reference motion every controller tracks, and its files.

An orbit is periodic up to a translation: ``X(T) = X0`` but for the position, which advances by
``v T`` (``v`` the mean inertial velocity; ``v = 0`` is a hover), in a steady wind ``w`` (zero in
still air). The desired state at time ``t`` is ``x_d(t) = x_periodic(t mod T) + v t`` with the
rest periodic (:meth:`HoverOrbit.desired_state`, the one place every error against the orbit is
measured from).

An orbit file is JSON (``format: "fwuav-orbit"``) holding the model variant, the full model
parameters (morphology, abdomen mode, wind), the mean velocity ``velocity`` [m/s], the wing and
abdomen kinematics, the frequency, the initial state ``X0`` (18-vector, phase 0), the perturbation
scales ``PV`` and, when it was solved, the residuals, objective, solver, status and wall time. A file
without ``velocity`` (written before orbits could move) is a hover in still air: ``v = 0``, and its
``model.wind`` must be zero. :func:`load_orbit` also reads the reference implementation's
hover-orbit JSON (``../shared/reference/hover_orbit.json``).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .fileio import atomic_write_text, read_json_file
from .kinematics import WingKinematics
from .model import ABDOMEN_MODES, MECHANICS, FlappingWingModel
from .morphology import VARIANTS, Morphology
from .state import validate_state
from .tracking import perturbation_scales
from .validation import check_int

__all__ = ["HoverOrbit", "Orbit", "load_orbit", "save_orbit", "default_orbit", "shipped_orbit", "SHIPPED_ORBITS", "DEFAULT_ORBITS",
           "ORBIT_FORMAT", "orbit_from_dict", "three_numbers", "packaged_orbit_path", "shipped_orbit_path", "shipped_orbit_name", "stored_orbit",
           "fingerprint_difference", "describe_orbit_mismatch"]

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
        """The orbit file content."""
        return {
            "format": ORBIT_FORMAT,
            "format_version": ORBIT_FORMAT_VERSION,
            "variant": self.variant,
            "model": {"variant": self.variant, "mechanics": MECHANICS[self.variant], "abdomen": self.abdomen,
                      "wind": self.wind.tolist(), "morphology": self.morphology.to_dict()},
            "velocity": self.velocity.tolist(),
            "kinematics": self.kinematics.to_dict(),
            "frequency": self.frequency,
            "X0": self.X0.tolist(),
            "perturbation_scales": self.scales.tolist(),
            "steps_per_period": int(self.steps_per_period),
            **self.info,
        }  # fmt: skip


def fingerprint_difference(stored: dict[str, Any], given: dict[str, Any]) -> tuple[str, Any, Any] | None:
    """The first entry (in sorted key order) in which two orbit fingerprints
    (:meth:`HoverOrbit.fingerprint`, possibly read back from JSON) differ, as ``(key, stored value,
    given value)``; ``None`` if they agree. Numbers and lists of numbers agree to a relative 1e-12
    (a JSON round trip keeps them exact; the tolerance only forgives a re-solved orbit's last bit)."""
    for key in sorted(set(stored) | set(given)):
        a, b = stored.get(key), given.get(key)
        if isinstance(a, (list, float, int)) and isinstance(b, (list, float, int)) and not isinstance(a, bool):
            aa, bb = np.asarray(a, float), np.asarray(b, float)
            same = aa.shape == bb.shape and np.allclose(aa, bb, rtol=1e-12, atol=0.0)
        else:
            same = a == b
        if not same:
            return key, a, b
    return None


def describe_orbit_mismatch(stored: dict[str, Any], given: dict[str, Any]) -> str | None:
    """One clause saying how two orbit fingerprints differ (``None`` if they agree): the first
    differing entry (:func:`fingerprint_difference`; a vector by its largest difference) and, when
    either is a shipped orbit, its name (e.g. an artefact made on ``reference-verbatim`` met with
    the ``reference-cg4`` default)."""
    diff = fingerprint_difference(stored, given)
    if diff is None:
        return None
    key, a, b = diff
    if isinstance(a, list) and isinstance(b, list) and np.shape(a) == np.shape(b):
        text = f"its orbit {key} differs from the given orbit's by up to {np.max(np.abs(np.subtract(a, b))):.3g}"
    else:
        text = f"its orbit {key} is {a!r}, the given orbit's is {b!r}"
    mine, theirs = shipped_orbit_name(stored), shipped_orbit_name(given)
    if mine or theirs:
        text += (f" (made on {f'the shipped orbit {mine!r}' if mine else 'an orbit that is not shipped'}; "
                 f"the given orbit is {f'the shipped {theirs!r}' if theirs else 'not a shipped one'})")
    return text


#: The name of the orbit class now that orbits move; ``HoverOrbit`` stays its name in the code base.
Orbit = HoverOrbit


def three_numbers(value: Any, name: str) -> np.ndarray:
    """``value`` as a read-only 3-vector [m/s] (None is zeros); ``ValueError`` (one line) unless it is
    three finite numbers."""
    if value is None:
        out = np.zeros(3)
    else:
        try:
            out = np.array(value, dtype=float)
        except (TypeError, ValueError):
            out = None
        if out is None or out.shape != (3,) or not np.all(np.isfinite(out)):
            raise ValueError(f"{name} must be three finite numbers [m/s], got {value!r}")
    out = out + 0.0  # no negative zeros
    out.setflags(write=False)
    return out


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


def load_orbit(path: str | os.PathLike[str]) -> HoverOrbit:
    """Read an orbit file (this project's format or the reference hover-orbit JSON).

    Raises ``ValueError`` naming the file for unreadable, corrupt or incomplete content.
    """
    p = Path(path)
    return orbit_from_dict(read_json_file(p, "orbit file"), f"orbit file {p}", str(p))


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
    try:
        w = three_numbers(wind, "model.wind")
    except ValueError:
        raise ValueError(f"model.wind must be a finite 3-vector [m/s], got {wind!r}") from None
    if np.any(w != 0):
        raise ValueError(f"model.wind is {w.tolist()} m/s, but an orbit is a hover in still air (wind [0, 0, 0]); "
                         "apply wind to the model instead (HoverOrbit.model(wind=...))")


_CORE_KEYS = {"format", "format_version", "variant", "model", "kinematics", "frequency", "X0",
              "perturbation_scales", "steps_per_period", "velocity"}  # fmt: skip


def save_orbit(orbit: HoverOrbit, path: str | os.PathLike[str]) -> Path:
    """Write ``orbit`` atomically (temporary file, then rename) and return the path."""
    return atomic_write_text(path, json.dumps(orbit.to_dict(), indent=1))


#: Every orbit shipped with the package, by name (``docs/orbits.md``):
#:
#: * ``consistent``: the ``consistent`` variant's orbit (solved here), its default;
#: * ``reference-cg4``: the periodic orbit of the ``reference`` model nearest the verbatim reference
#:   orbit under this project's 100-step CG4, the ``reference`` variant's default (since issue 18);
#: * ``reference-verbatim``: the reference implementation's stored orbit, converted verbatim; it
#:   closes only to the reference's ode45 accuracy (weighted drift 0.0149 per CG4 period). The
#:   conformance tests against ``../shared/reference``, the orbit finder's default initial guess and
#:   the committed ``*-verbatim-orbit`` artefacts use it.
SHIPPED_ORBITS = {"consistent": "consistent.json", "reference-cg4": "reference_cg4.json",
                  "reference-verbatim": "reference.json"}
#: The shipped orbit (a :data:`SHIPPED_ORBITS` name) each variant uses when no orbit is given.
DEFAULT_ORBITS = {"consistent": "consistent", "reference": "reference-cg4"}


def shipped_orbit_path(name: str) -> Path:
    """Path of the shipped orbit ``name`` (:data:`SHIPPED_ORBITS`)."""
    if name not in SHIPPED_ORBITS:
        raise ValueError(f"no shipped orbit is named {name!r}; expected one of {sorted(SHIPPED_ORBITS)}")
    return Path(str(resources.files("fwuav_drake.data").joinpath("orbits", SHIPPED_ORBITS[name])))


def packaged_orbit_path(variant: str) -> Path:
    """Path of the default orbit shipped with the package for ``variant`` (:data:`DEFAULT_ORBITS`)."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown model variant {variant!r}; expected one of {VARIANTS}")
    return shipped_orbit_path(DEFAULT_ORBITS[variant])


def shipped_orbit(name: str, *, velocity: Any = None, wind: Any = None) -> HoverOrbit:
    """A shipped orbit by name (:data:`SHIPPED_ORBITS`); with ``velocity`` and/or ``wind`` [m/s], the
    member of its shipped families flying at that mean velocity in that steady wind
    (:func:`fwuav_drake.orbit_families.family_orbit`; ``name`` may then also be a variant)."""
    if velocity is None and wind is None:
        return load_orbit(shipped_orbit_path(name))
    from .orbit_families import family_orbit

    return family_orbit(name, velocity=(0.0, 0.0, 0.0) if velocity is None else velocity, wind=wind)


def default_orbit(variant: str = "consistent") -> HoverOrbit:
    """The default shipped hover orbit of ``variant`` (:data:`DEFAULT_ORBITS`): ``consistent`` for
    the consistent variant, ``reference-cg4`` (periodic under 100 CG4 steps) for the reference one."""
    p = packaged_orbit_path(variant)
    if not p.exists():
        raise FileNotFoundError(f"no orbit is shipped for the {variant!r} variant yet ({p})")
    return load_orbit(p)


def shipped_orbit_name(fingerprint: dict[str, Any] | None) -> str | None:
    """The name of the shipped orbit whose :meth:`HoverOrbit.fingerprint` is ``fingerprint`` (as
    stored in a data set or checkpoint), or ``None`` if no shipped orbit has it."""
    if not fingerprint:
        return None
    for name in SHIPPED_ORBITS:
        if fingerprint_difference(fingerprint, shipped_orbit(name).fingerprint()) is None:
            return name
    return None


def stored_orbit(fingerprint: dict[str, Any] | None, *, variant: str | None, what: str) -> HoverOrbit:
    """The orbit an artefact was made on, for a caller that was given no orbit: the shipped orbit
    whose fingerprint the artefact stores (``fingerprint``; e.g. ``reference-verbatim`` for a data set
    or policy made before the reference default changed), never another orbit of the same variant.

    Args:
        fingerprint: the artefact's stored orbit fingerprint; ``None`` (an artefact that records no
            orbit) gives the default orbit of ``variant``.
        variant: the artefact's model variant (checked against the stored orbit's).
        what: the artefact, for the error message (e.g. ``"data set data/expert/x"``).

    Raises ``ValueError`` (one line) when the stored orbit is not a shipped one: the caller must
    then be given the orbit file.
    """
    if fingerprint is None:
        if variant is None:
            raise ValueError(f"{what} records neither an orbit nor a model variant; give its orbit file (--orbit)")
        return default_orbit(variant)
    name = shipped_orbit_name(fingerprint)
    if name is None:
        raise ValueError(f"{what} was made on an orbit that is not shipped (variant {fingerprint.get('variant')!r}, "
                         f"f = {fingerprint.get('frequency')!r} Hz); give its orbit file (--orbit)")
    orbit = shipped_orbit(name)
    if variant is not None and orbit.variant != variant:
        raise ValueError(f"{what} is for the {variant!r} variant but stores the {orbit.variant!r} orbit {name!r}")
    return orbit
