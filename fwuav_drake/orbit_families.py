"""Shipped orbit families: periodic flight at a commanded velocity, picked by speed and heading.

A family file (``format: "fwuav-orbit-family"``, package data ``fwuav_drake/data/orbits/families/``)
holds the orbits of one variant continued from its shipped hover orbit along one direction in
still air (``forward`` along the body's ``b_x`` at heading 0, i.e. ``+e1``; ``climb`` along
``-e3``, since ``e3`` points down; ``descent`` along ``+e3``), each with its closure, Floquet
multipliers and mean aerodynamic power, and the family's end record. Every member carries the
SHA-256 of its content and the file the SHA-256 of all of it; both are checked before a member is used.

:func:`family_orbit` picks a member by the air-relative velocity ``a = v - w`` (the orbit in a
steady wind ``w`` is the still-air orbit seen from the ground: position ``+ w t``, velocity ``+ w``):

* ``a = 0``: the hover orbit;
* ``a`` horizontal: the ``forward`` member at ``|a|``, turned to the heading ``atan2(a_y, a_x)``
  (heading is a symmetry of the model): sideways flight and crosswind are met by turning into the
  air's motion, never by flying sideways;
* ``a`` vertical: the ``climb`` (``a_z < 0``) or ``descent`` member at ``|a_z|``.

Speeds must be members' speeds (to 1e-9 m/s); anything else is refused with the family's speeds.
The picked orbit keeps the member's perturbation scales ``PV`` (they describe the same motion).
"""
from __future__ import annotations

import hashlib
import json
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .fileio import read_json_file
from .periodic_orbit import HoverOrbit, changed_orbit, orbit_from_dict, orbit_in_wind, turned_orbit
from .validation import three_numbers

__all__ = ["FAMILY_FORMAT", "FAMILY_DIRECTIONS", "family_path", "load_family", "family_orbit", "content_hash",
           "SPEED_TOLERANCE"]

FAMILY_FORMAT = "fwuav-orbit-family"
#: The shipped families and the unit direction of their (still-air) mean velocity.
FAMILY_DIRECTIONS = {"forward": (1.0, 0.0, 0.0), "climb": (0.0, 0.0, -1.0), "descent": (0.0, 0.0, 1.0)}
#: How close a requested speed must be to a member's [m/s].
SPEED_TOLERANCE = 1e-9


def content_hash(obj: Any) -> str:
    """SHA-256 of the canonical JSON of ``obj`` (sorted keys, no spaces)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def family_path(start: str, family: str) -> Path:
    """Path of the shipped family ``family`` (:data:`FAMILY_DIRECTIONS`) of the shipped orbit ``start``
    (a :data:`fwuav_drake.orbit.SHIPPED_ORBITS` name)."""
    if family not in FAMILY_DIRECTIONS:
        raise ValueError(f"no orbit family is named {family!r}; expected one of {sorted(FAMILY_DIRECTIONS)}")
    return Path(str(resources.files("fwuav_drake.data").joinpath("orbits", "families", f"{start}_{family}.json")))


def load_family(path: str | Path) -> dict[str, Any]:
    """A family file's content after both hash checks; ``ValueError`` (one line) naming the file for
    a tampered, corrupt or incomplete one."""
    p = Path(path)
    data = read_json_file(p, "orbit family file")
    what = f"orbit family file {p}"
    if not isinstance(data, dict) or data.get("format") != FAMILY_FORMAT:
        raise ValueError(f"{what} is not an {FAMILY_FORMAT} file")
    try:
        for i, m in enumerate(data["members"]):
            if content_hash({"orbit": m["orbit"], "record": m["record"]}) != m["sha256"]:
                raise ValueError(f"member {i} does not match its sha256 (tampered or corrupt)")
        body = {k: v for k, v in data.items() if k != "sha256"}
        if content_hash(body) != data["sha256"]:
            raise ValueError("its content does not match its sha256 (tampered or corrupt)")
    except (KeyError, TypeError) as err:
        raise ValueError(f"{what} is invalid: missing field {err}") from None
    except ValueError as err:
        raise ValueError(f"{what} is invalid: {err}") from None
    return data


def family_orbit(start: str, *, velocity: Any, wind: Any = None) -> HoverOrbit:
    """The member of the shipped families of the shipped orbit ``start`` flying at the mean inertial
    ``velocity`` [m/s] in the steady ``wind`` [m/s] (default still air), the air-relative velocity
    ``v - w`` not zero (:func:`fwuav_drake.orbit.shipped_orbit` is the entry point); see the module
    docstring. ``ValueError`` (one line) for a velocity or wind that is not three finite numbers, a
    speed outside the shipped family, or a family file that fails its hash check."""
    v = three_numbers(velocity, "velocity")
    w = three_numbers(wind, "wind")
    a = v - w
    horizontal, vertical = float(np.hypot(a[0], a[1])), float(a[2])
    if horizontal <= SPEED_TOLERANCE and abs(vertical) <= SPEED_TOLERANCE:
        raise ValueError("the air-relative velocity is zero: that is the hover orbit (shipped_orbit)")
    if horizontal > SPEED_TOLERANCE and abs(vertical) > SPEED_TOLERANCE:
        raise ValueError(f"air-relative velocity {a.tolist()} m/s is both horizontal and vertical: no shipped family "
                         "holds it (solve it with `fwuav orbit solve --velocity`)")
    family = "forward" if horizontal > SPEED_TOLERANCE else ("climb" if vertical < 0 else "descent")
    speed = horizontal if family == "forward" else abs(vertical)
    path = family_path(start, family)
    data = load_family(path)
    speeds = [m["record"]["speed_m_s"] for m in data["members"]]
    i = int(np.argmin(np.abs(np.subtract(speeds, speed))))
    if abs(speeds[i] - speed) > SPEED_TOLERANCE:
        end = data.get("end")
        ended = f"; the family ends there ({end['summary']})" if end else ""
        raise ValueError(f"speed {speed:.6g} m/s is outside the shipped {start!r} {family} family (speeds "
                         f"{', '.join(f'{s:g}' for s in speeds)} m/s{ended})")
    orbit = orbit_from_dict(data["members"][i]["orbit"], f"member {i} of orbit family file {path}")
    orbit = changed_orbit(orbit, orbit.X0, orbit.velocity, orbit.wind, family=f"{start}_{family}", family_member=i)
    heading = float(np.arctan2(a[1], a[0])) if family == "forward" else 0.0
    moved = orbit_in_wind(turned_orbit(orbit, heading), w)
    return changed_orbit(moved, moved.X0, v, w)  # v and w as asked, not their rotated round-off
