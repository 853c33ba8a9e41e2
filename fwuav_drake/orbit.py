"""Orbit files, the shipped orbits and the fingerprints artefacts store.

The orbit itself (``HoverOrbit``, its desired state, velocity and wind) lives in
:mod:`fwuav_drake.periodic_orbit`; its names stay importable from here. An orbit file is JSON
(``format: "fwuav-orbit"``) holding the model variant, the full model parameters (morphology,
abdomen mode, wind), the mean velocity ``velocity`` [m/s], the wing and abdomen kinematics, the
frequency, the initial state ``X0`` (18-vector, phase 0), the perturbation scales ``PV`` and, when it
was solved, the residuals, objective, solver, status and wall time. A file without ``velocity``
(written before orbits could move) is a hover in still air: ``v = 0``, and its ``model.wind`` must
be zero. :func:`load_orbit` also reads the reference implementation's hover-orbit JSON
(``../shared/reference/hover_orbit.json``). Orbits at a velocity are picked from the shipped
families by :func:`shipped_orbit` (:mod:`fwuav_drake.orbit_families`).
"""
from __future__ import annotations

import json
import os
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .fileio import atomic_write_text, read_json_file
from .morphology import VARIANTS
from .periodic_orbit import (FREQUENCY_RANGE_HZ, MAX_STEPS_PER_PERIOD, ORBIT_FORMAT, HoverOrbit, Orbit,  # noqa: F401
                             orbit_from_dict, orbit_in_wind)
from .validation import three_numbers  # noqa: F401 (importable from here)

__all__ = ["HoverOrbit", "Orbit", "load_orbit", "save_orbit", "default_orbit", "shipped_orbit", "SHIPPED_ORBITS",
           "DEFAULT_ORBITS", "ORBIT_FORMAT", "orbit_from_dict", "three_numbers", "packaged_orbit_path",
           "shipped_orbit_path", "shipped_orbit_name", "stored_orbit", "start_orbit_name",
           "fingerprint_difference", "describe_orbit_mismatch"]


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


def load_orbit(path: str | os.PathLike[str]) -> HoverOrbit:
    """Read an orbit file (this project's format or the reference hover-orbit JSON).

    Raises ``ValueError`` naming the file for unreadable, corrupt or incomplete content.
    """
    p = Path(path)
    return orbit_from_dict(read_json_file(p, "orbit file"), f"orbit file {p}", str(p))


def save_orbit(orbit: HoverOrbit, path: str | os.PathLike[str]) -> Path:
    """Write ``orbit`` atomically (temporary file, then rename) and return the path."""
    return atomic_write_text(path, json.dumps(orbit.to_dict(), indent=1))


#: Every orbit shipped with the package, by name (``docs/orbits.md``):
#:
#: * ``consistent``: the ``consistent`` variant's orbit (solved here), its default;
#: * ``reference-cg4``: the periodic orbit of the ``reference`` model nearest the verbatim reference
#:   orbit under this project's 100-step CG4, the ``reference`` variant's default;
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


def start_orbit_name(name: str) -> str:
    """A :data:`SHIPPED_ORBITS` name, or a variant (its default orbit), as a shipped orbit's name."""
    name = DEFAULT_ORBITS.get(name, name)
    if name not in SHIPPED_ORBITS:
        raise ValueError(f"no shipped orbit is named {name!r}; expected one of {sorted(SHIPPED_ORBITS)} "
                         f"or a variant ({', '.join(DEFAULT_ORBITS)})")
    return name


def shipped_orbit(name: str, *, velocity: Any = None, wind: Any = None) -> HoverOrbit:
    """A shipped orbit by name (:data:`SHIPPED_ORBITS`); with ``velocity`` and/or ``wind`` [m/s], the
    orbit of its shipped families flying at that mean velocity in that steady wind (``name`` may then
    also be a variant): the hover seen from the ground when the air-relative velocity ``v - w`` is 0,
    else :func:`fwuav_drake.orbit_families.family_orbit`. ``ValueError`` (one line) for a velocity or
    wind that is not three finite numbers, a speed outside the family or a family file that fails its
    hash check."""
    if velocity is None and wind is None:
        return load_orbit(shipped_orbit_path(name))
    from .orbit_families import SPEED_TOLERANCE, family_orbit

    start = start_orbit_name(name)
    v = three_numbers((0.0, 0.0, 0.0) if velocity is None else velocity, "velocity")
    w = three_numbers(wind, "wind")
    if np.all(np.abs(v - w) <= SPEED_TOLERANCE):
        return orbit_in_wind(load_orbit(shipped_orbit_path(start)), w)
    return family_orbit(start, velocity=v, wind=w)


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
