"""The offset-free expert's orbit schedule: the orbit tracked for a commanded inertial velocity in a
scheduled steady wind, the shipped forward member nearest in air speed (:func:`scheduled_orbit`) or the
orbit at that air speed by Newton continuation (:class:`NewtonSchedule`), and the one home of a
period's scheduling (:func:`commanded_orbit`), used by :mod:`expert.offset_free`, the Drake expert
(:mod:`expert.command_system`) and the learned policies' loop (``learn.scheduled_policy``)."""
from __future__ import annotations

import time
from typing import Any

import numpy as np

from fwuav_drake.orbit import shipped_orbit, start_orbit_name
from fwuav_drake.orbit_families import FAMILY_DIRECTIONS, family_path, load_family
from fwuav_drake.periodic_orbit import HoverOrbit, changed_orbit, orbit_in_wind, turned_orbit
from fwuav_drake.validation import three_numbers

__all__ = ["NEWTON_RESOLUTION", "NEWTON_STEP", "scheduled_orbit", "NewtonSchedule", "commanded_orbit"]

#: Resolution of the Newton schedule's air speeds [m/s]: estimates within it share one orbit.
NEWTON_RESOLUTION = 0.01
#: Largest speed step of one Newton continuation solve [m/s] (the shipped families' step).
NEWTON_STEP = 0.1


def _member_speeds(start: str) -> np.ndarray:
    return np.array([m["record"]["speed_m_s"] for m in load_family(family_path(start_orbit_name(start), "forward"))["members"]])


def scheduled_orbit(start: str, velocity: Any, wind: Any) -> HoverOrbit:
    """The orbit for the commanded inertial ``velocity`` in the scheduled steady ``wind`` [m/s] (horizontal
    air-relative velocity): the forward family member of ``start`` (a shipped orbit or a variant)
    nearest in air speed, turned into the air, in the wind along the same line that makes its air
    speed exact (the hover orbit for air speeds nearer 0 than the first member)."""
    v, w = three_numbers(velocity, "velocity"), three_numbers(wind, "scheduled wind")
    a = v - w
    if abs(a[2]) > 1e-12:
        raise ValueError(f"the offset-free expert schedules horizontal air-relative velocities, got {a.tolist()} m/s")
    speeds = _member_speeds(start)
    speed = float(np.hypot(a[0], a[1]))
    if speed > speeds[-1] + 0.5 * (speeds[-1] - speeds[-2]):
        raise ValueError(f"air speed {speed:.3g} m/s is beyond the shipped forward family (ends at {speeds[-1]:.3g} m/s)")
    member = float(speeds[int(np.argmin(np.abs(speeds - speed)))])
    if member == 0.0:
        return shipped_orbit(start, velocity=v, wind=v)
    direction = a / speed if speed > 0 else np.asarray(FAMILY_DIRECTIONS["forward"])
    return shipped_orbit(start, velocity=v, wind=v - member * direction)


class NewtonSchedule:
    """Orbits at any horizontal air-relative velocity by Newton continuation (one home for the
    offset-free expert's exact scheduling): still-air orbits at heading 0 with a signed body-``x`` air
    speed ``s`` (``s < 0``: flying backward), solved by :func:`expert.orbit_continuation.solve_step`
    from the nearest orbit known (the hover, the shipped forward members, and those solved before),
    in steps of at most ``NEWTON_STEP``; then turned to the heading and seen in the wind.
    ``forward_only``: never fly backward (turn into a tailwind at ``max_turn``, flying the hover turned while
    the air comes from behind), as a conditioned policy's training orbits do."""

    def __init__(self, start: str, *, forward_only: bool = False) -> None:
        from .orbit_variables import variables_from_orbit

        self._variables = variables_from_orbit
        self.start = start_orbit_name(start)
        self.forward_only = bool(forward_only)
        self.hover = shipped_orbit(self.start)
        self.known: dict[int, HoverOrbit] = {0: self.hover}
        self._speeds = {}
        for speed in _member_speeds(self.start)[1:]:  # the shipped members on the grid, loaded on demand
            k = int(round(speed / NEWTON_RESOLUTION))
            if abs(speed / NEWTON_RESOLUTION - k) < 1e-6:
                self.known[k], self._speeds[k] = None, float(speed)
        self.solves = 0
        self.solve_s = 0.0

    def _still(self, key: int) -> HoverOrbit:
        if self.known.get(key) is None and key in self.known:
            self.known[key] = shipped_orbit(self.start, velocity=self._speeds[key] * np.array([1.0, 0.0, 0.0]))
        if key not in self.known:
            near = min(self.known, key=lambda k: abs(k - key))
            step = int(round(NEWTON_STEP / NEWTON_RESOLUTION))
            nxt = near + int(np.clip(key - near, -step, step))
            base = self._still(near)
            tic = time.process_time()
            from .orbit_continuation import _orbit_from, solve_step

            speed = nxt * NEWTON_RESOLUTION
            res = solve_step(self.hover, self._variables(base.kinematics, base.X0), (speed, 0.0, 0.0))
            self.solves += 1
            self.solve_s += time.process_time() - tic
            if not res.converged:
                raise RuntimeError(f"no orbit at air speed {speed:+.3g} m/s along b_x by Newton continuation "
                                   f"from {near * NEWTON_RESOLUTION:+.3g} m/s ({res.message})")
            self.known[nxt] = _orbit_from(self.hover, res.x[:20], np.array([speed, 0.0, 0.0]), np.zeros(3),
                                          {"schedule": "newton", "newton": res.message})
            return self._still(key)
        return self.known[key]

    def orbit(self, velocity: np.ndarray, wind: np.ndarray, heading: float,
              max_turn: float = np.pi) -> tuple[HoverOrbit, float]:
        """The orbit for the inertial ``velocity`` in the ``wind`` [m/s] and its heading [rad], forward or
        backward, whichever heading is nearer ``heading``, turned from ``heading`` by at most
        ``max_turn`` [rad] (flying the air-relative velocity's component along it)."""
        a = velocity - wind
        if abs(a[2]) > 1e-12:
            raise ValueError(f"the offset-free expert schedules horizontal air-relative velocities, got {a.tolist()} m/s")
        speed = float(np.hypot(a[0], a[1]))
        psi = float(np.arctan2(a[1], a[0])) if speed > 0.5 * NEWTON_RESOLUTION else heading
        back = abs(np.angle(np.exp(1j * (psi + np.pi - heading)))) < abs(np.angle(np.exp(1j * (psi - heading))))
        if back and not self.forward_only:
            psi = float(np.angle(np.exp(1j * (psi + np.pi))))
        turn = float(np.angle(np.exp(1j * (psi - heading))))
        psi = heading + float(np.clip(turn, -max_turn, max_turn))
        direction = np.array([np.cos(psi), np.sin(psi), 0.0])
        key = int(round(float(a @ direction) / NEWTON_RESOLUTION))
        if self.forward_only:
            key = max(key, 0)
        still = self._still(key)
        w_exact = velocity - key * NEWTON_RESOLUTION * direction  # the scheduled wind on the resolution's grid
        moved = orbit_in_wind(turned_orbit(still, psi), w_exact)
        return changed_orbit(moved, moved.X0, velocity, w_exact), psi


def commanded_orbit(start: str, newton: NewtonSchedule | None, velocity: np.ndarray, wind: np.ndarray,
                    told: np.ndarray, heading: float, offset_free: "OffsetFreeConfig") -> tuple[HoverOrbit, np.ndarray, float]:
    """``(orbit, model wind [m/s], heading [rad])`` of a period commanded ``velocity`` with the scheduled
    ``wind`` and the wind ``told`` to the model (the Newton schedule's): the orbit tracked (by
    ``offset_free.schedule``; ``newton`` the run's :class:`NewtonSchedule`, None for ``"nearest"``), the
    wind of the MPC's prediction model, and the reference's heading. The one home of the scheduling,
    for :func:`run_offset_free` and the Drake expert (:mod:`expert.command_system`)."""
    if newton is None:
        orbit = scheduled_orbit(start, velocity, wind)
    else:
        orbit, heading = newton.orbit(velocity, wind, heading, np.radians(offset_free.max_turn_deg))
    model_wind = np.round(told, 3) if newton is not None else orbit.wind  # the MPC's model: the estimate at once
    return orbit, model_wind, heading
