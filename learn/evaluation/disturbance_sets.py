"""Named lists of plant disturbances for the robustness test.

A *disturbance set* is an ordered list of :class:`DisturbanceCondition` (a name and a
:class:`fwuav_drake.disturbances.Disturbance`). It is either one of the sets shipped here
(:data:`DISTURBANCE_SETS`: ``default``, ``quick``) or a JSON file::

    {"format": "fwuav-disturbance-set",
     "conditions": [{"name": "wind x 0.1 m/s", "disturbance": {"wind": [0.1, 0, 0]}}, ...]}

where each ``disturbance`` is :meth:`Disturbance.to_dict`'s mapping (missing fields nominal).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from fwuav_drake.disturbances import Disturbance, OneCosineGust, PlantPerturbation
from fwuav_drake.fileio import atomic_write_text, read_json_file

__all__ = ["DisturbanceCondition", "DISTURBANCE_SETS", "DISTURBANCE_SET_FORMAT", "disturbance_set",
           "load_disturbance_set", "save_disturbance_set", "disturbance_set_to_dict"]

DISTURBANCE_SET_FORMAT = "fwuav-disturbance-set"


@dataclass(frozen=True)
class DisturbanceCondition:
    """One condition of a robustness test: a short unique ``name`` and its ``disturbance``."""

    name: str
    disturbance: Disturbance

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise ValueError(f"a disturbance condition needs a non-empty name, got {self.name!r}")
        if not isinstance(self.disturbance, Disturbance):
            raise ValueError(f"condition {self.name!r}: disturbance must be a Disturbance, got {self.disturbance!r}")

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "label": self.disturbance.describe(), "disturbance": self.disturbance.to_dict()}


def _wind(axis: int, speed: float) -> Disturbance:
    w = [0.0, 0.0, 0.0]
    w[axis] = speed
    return Disturbance(wind=tuple(w))


def _parameters(**factors: float) -> Disturbance:
    return Disturbance(parameters=PlantPerturbation(**factors))


def _default_set() -> tuple[DisturbanceCondition, ...]:
    c = [DisturbanceCondition("nominal", Disturbance())]
    for axis, label in ((0, "x"), (1, "y")):
        c += [DisturbanceCondition(f"wind {label} {v:g} m/s", _wind(axis, v)) for v in (0.05, 0.1, 0.2)]
    c.append(DisturbanceCondition("gust x 0.1 m/s", Disturbance(gusts=(OneCosineGust(start=0.5, duration=0.5,
                                                                                       peak=(0.1, 0.0, 0.0)),))))
    for sign, k in (("+", 1.05), ("-", 0.95)):
        c.append(DisturbanceCondition(f"thorax mass {sign}5 %", _parameters(thorax_mass=k)))
    for sign, k in (("+", 1.10), ("-", 0.90)):
        c.append(DisturbanceCondition(f"inertia {sign}10 %", _parameters(thorax_inertia=k, abdomen_inertia=k,
                                                                          wing_inertia=k)))
    for sign, k in (("+", 1.05), ("-", 0.95)):
        c.append(DisturbanceCondition(f"wing size {sign}5 %", _parameters(wing_size=k)))
    for sign, k in (("+", 1.02), ("-", 0.98)):
        c.append(DisturbanceCondition(f"frequency {sign}2 %", _parameters(frequency=k)))
    return tuple(c)


def _quick_set() -> tuple[DisturbanceCondition, ...]:
    by_name = {c.name: c for c in _default_set()}
    return tuple(by_name[n] for n in ("nominal", "wind x 0.1 m/s", "thorax mass +5 %", "gust x 0.1 m/s"))


#: The shipped sets. ``default``: nominal; steady wind 0.05, 0.1, 0.2 m/s along x and along y; a
#: 1-cosine gust of 0.1 m/s along x from 0.5 s to 1 s; thorax mass +-5 %; the inertia of every body
#: about its own centre of mass +-10 %; wing size +-5 %; wing-beat frequency +-2 %.
#: ``quick``: nominal, wind x 0.1 m/s, thorax mass +5 %, the gust.
DISTURBANCE_SETS = {"default": _default_set, "quick": _quick_set}


def _check_names(conditions: Sequence[DisturbanceCondition], where: str) -> tuple[DisturbanceCondition, ...]:
    conditions = tuple(conditions)
    if not conditions:
        raise ValueError(f"{where} holds no conditions")
    names = [c.name for c in conditions]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"{where} names conditions more than once: {dup}")
    return conditions


def disturbance_set(name: str) -> tuple[DisturbanceCondition, ...]:
    """A shipped set by name (:data:`DISTURBANCE_SETS`)."""
    if name not in DISTURBANCE_SETS:
        raise ValueError(f"unknown disturbance set {name!r}; shipped sets: {sorted(DISTURBANCE_SETS)} (or give a JSON file)")
    return DISTURBANCE_SETS[name]()


def disturbance_set_to_dict(conditions: Sequence[DisturbanceCondition]) -> dict[str, Any]:
    """The JSON mapping of a set (what :func:`load_disturbance_set` reads)."""
    return {"format": DISTURBANCE_SET_FORMAT, "conditions": [c.to_dict() for c in conditions]}


def save_disturbance_set(path: str | os.PathLike[str], conditions: Sequence[DisturbanceCondition]) -> Path:
    """Write a set as JSON (atomically)."""
    conditions = _check_names(conditions, "the disturbance set")
    p = Path(path)
    atomic_write_text(p, json.dumps(disturbance_set_to_dict(conditions), indent=1) + "\n")
    return p


def load_disturbance_set(spec: str | os.PathLike[str]) -> tuple[DisturbanceCondition, ...]:
    """A shipped set's name, or a JSON file of conditions (module docstring); errors name the file and condition."""
    text = str(spec)
    if text in DISTURBANCE_SETS:
        return disturbance_set(text)
    p = Path(text)
    if not p.is_file():
        raise ValueError(f"disturbance set {text!r} is neither a shipped set {sorted(DISTURBANCE_SETS)} nor a file")
    data = read_json_file(p, "disturbance set")
    if not isinstance(data, dict) or data.get("format") != DISTURBANCE_SET_FORMAT:
        raise ValueError(f"{p} is not a disturbance set (expected \"format\": {DISTURBANCE_SET_FORMAT!r})")
    items = data.get("conditions")
    if not isinstance(items, list):
        raise ValueError(f"disturbance set {p}: \"conditions\" must be a list")
    out = []
    for i, item in enumerate(items):
        if not isinstance(item, dict) or set(item) - {"name", "label", "disturbance"} or "name" not in item:
            raise ValueError(f"disturbance set {p}, condition {i}: expected {{\"name\": ..., \"disturbance\": {{...}}}}")
        try:
            out.append(DisturbanceCondition(item["name"], Disturbance.from_dict(item.get("disturbance", {}))))
        except (ValueError, TypeError) as err:
            raise ValueError(f"disturbance set {p}, condition {item.get('name', i)!r}: {err}") from None
    return _check_names(out, f"disturbance set {p}")
