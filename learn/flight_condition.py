"""The flight condition of a conditioned policy and the envelope it was trained on.

A conditioned policy (:class:`learn.conditioned_policy.ConditionedPolicy`) takes, besides the 12
normalised errors ``e`` to the scheduled orbit, the flight condition ``c = [v, w_hat]`` (6,): the
commanded mean inertial velocity ``v`` [m/s] and the steady-wind estimate ``w_hat`` [m/s] (inertial
frame, the offset-free expert's estimate). The scheduled orbit flies the air-relative velocity
``a = v - w_hat`` with its heading ``psi = atan2(a_y, a_x)`` (heading 0 when ``a = 0``, the hover), as
:func:`fwuav_drake.orbit.shipped_orbit` schedules it.

How the condition enters the network (:func:`condition_features`): heading is a symmetry of the
model and ``PV`` is isotropic per block, so the inertial blocks of ``e`` (position and velocity
errors) and the condition are rotated into the heading frame (by ``R_z(-psi)``); the attitude and
angular-velocity errors are body-frame already. The rotated speeds are divided by
:data:`CONDITION_SPEED_SCALE` (1 m/s), then the network's own ``mapminmax``/PCA input scaling,
fixed from the training set as for the 12 errors, applies to all 18 inputs. On a heading-0 orbit
the features are the raw inputs themselves (the training sets store the features).

A steady wind is a translation of the air (``expert.offset_free.period_map_in_wind``): the expert's
label for a state relative to the orbit of air velocity ``a`` is the same whatever the inertial
``v`` and ``w`` with ``v - w = a``, which :func:`galilean_copies` uses to make wind demonstrations from
still-air ones without a single expert query.

:class:`FlightEnvelope` is what a conditioned checkpoint records instead of one orbit fingerprint,
and its :meth:`~FlightEnvelope.refusal` is the policy's answer to the core's belongs-check
(``accepts_orbit``, :func:`fwuav_drake.systems.controller.check_policy_belongs`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

__all__ = ["CONDITION_SIZE", "CONDITION_SPEED_SCALE", "HEADING_TOLERANCE", "SPEED_TOLERANCE", "FlightEnvelope",
           "condition_of_orbit", "orbit_features", "condition_heading", "condition_features", "galilean_copies"]

#: Entries of the condition ``[v, w_hat]`` [m/s].
CONDITION_SIZE = 6
#: The speed [m/s] the heading-frame condition is divided by before the network's input scaling.
CONDITION_SPEED_SCALE = 1.0
#: Largest difference [rad] between an orbit's heading and its air velocity's direction accepted.
HEADING_TOLERANCE = 1e-6
#: Speeds [m/s] within this of an envelope's bound are inside it (the families' own tolerance).
SPEED_TOLERANCE = 1e-6


def _rot_z_t(psi: np.ndarray) -> np.ndarray:
    """``R_z(-psi)`` (..., 3, 3) for headings ``psi`` (...,)."""
    c, s = np.cos(psi), np.sin(psi)
    z, o = np.zeros_like(psi), np.ones_like(psi)
    return np.stack([np.stack([c, s, z], -1), np.stack([-s, c, z], -1), np.stack([z, z, o], -1)], -2)


def condition_heading(condition: np.ndarray) -> np.ndarray:
    """The heading ``psi`` [rad] (B,) of conditions (B, 6): the direction of the horizontal air
    velocity ``v - w_hat``, 0 where it is below :data:`SPEED_TOLERANCE` (the hover's heading)."""
    c = np.atleast_2d(np.asarray(condition, dtype=float))
    a = c[:, 0:3] - c[:, 3:6]
    still = np.hypot(a[:, 0], a[:, 1]) <= SPEED_TOLERANCE
    return np.where(still, 0.0, np.arctan2(a[:, 1], a[:, 0]))


def condition_features(errors: np.ndarray, condition: np.ndarray) -> np.ndarray:
    """The network's inputs (B, 18) for normalised errors (B, 12) and conditions (B, 6) [m/s]: the
    position and velocity errors and ``v``, ``w_hat`` rotated into the heading frame, the speeds
    divided by :data:`CONDITION_SPEED_SCALE` (see the module docstring)."""
    e = np.atleast_2d(np.asarray(errors, dtype=float))
    c = np.atleast_2d(np.asarray(condition, dtype=float))
    if e.shape[1:] != (12,) or c.shape != (e.shape[0], CONDITION_SIZE):
        raise ValueError(f"condition_features needs errors (B, 12) and conditions (B, {CONDITION_SIZE}), "
                         f"got {e.shape} and {c.shape}")
    Rt = _rot_z_t(condition_heading(c))
    turn = lambda v: np.einsum("bij,bj->bi", Rt, v)  # noqa: E731
    out = np.array(e)
    out[:, 0:3], out[:, 6:9] = turn(e[:, 0:3]), turn(e[:, 6:9])
    cond = np.concatenate([turn(c[:, 0:3]), turn(c[:, 3:6])], 1) / CONDITION_SPEED_SCALE
    return np.concatenate([out, cond], 1)


def condition_of_orbit(orbit: Any, wind_estimate: Any = None) -> np.ndarray:
    """The condition ``[v, w_hat]`` (6,) of flying ``orbit``: its mean velocity and ``wind_estimate``
    [m/s] (default: the wind the orbit is scheduled on, the estimate of an offset-free expert that
    has converged)."""
    from fwuav_drake.validation import three_numbers

    w = orbit.wind if wind_estimate is None else three_numbers(wind_estimate, "wind estimate")
    return np.concatenate([np.asarray(orbit.velocity, float), w])


def orbit_features(errors: np.ndarray, orbit: Any) -> np.ndarray:
    """The network's inputs (B, 18) for normalised errors (B, 12) [B may be 0] to ``orbit``, flown in its
    own condition (:func:`condition_of_orbit`, the wind it is scheduled on)."""
    e = np.asarray(errors, dtype=float)
    return condition_features(e, np.broadcast_to(condition_of_orbit(orbit), (len(e), CONDITION_SIZE)))


@dataclass(frozen=True)
class FlightEnvelope:
    """The flight conditions a conditioned policy was trained on (recorded in its checkpoint).

    Attributes:
        variant: the model variant of every orbit.
        air_speeds: the air speeds [m/s] of the still-air orbits the expert was queried on (forward
            flight along the orbit's heading, 0 the hover), increasing.
        wind_max: largest horizontal steady-wind estimate [m/s] of the training conditions (made by
            :func:`galilean_copies`).

    An orbit is inside when it is of ``variant``, its air-relative velocity is horizontal with a
    speed of at most ``max(air_speeds)``, its heading is that velocity's direction (0 for a hover),
    its wind (and the wind estimate given) is horizontal and at most ``wind_max``.
    """

    variant: str
    air_speeds: tuple[float, ...]
    wind_max: float

    def __post_init__(self) -> None:
        from fwuav_drake.morphology import VARIANTS

        if self.variant not in VARIANTS:
            raise ValueError(f"flight envelope variant {self.variant!r} is not one of {VARIANTS}")
        speeds = tuple(float(s) for s in self.air_speeds)
        if not speeds or not all(np.isfinite(s) and s >= 0 for s in speeds) or list(speeds) != sorted(set(speeds)):
            raise ValueError(f"flight envelope air_speeds must be distinct non-negative speeds in increasing order, "
                             f"got {self.air_speeds!r}")
        object.__setattr__(self, "air_speeds", speeds)
        if not (np.isfinite(self.wind_max) and self.wind_max >= 0):
            raise ValueError(f"flight envelope wind_max must be a non-negative speed, got {self.wind_max!r}")
        object.__setattr__(self, "wind_max", float(self.wind_max))

    def to_dict(self) -> dict[str, Any]:
        return {"variant": self.variant, "air_speeds": list(self.air_speeds), "wind_max": self.wind_max}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "FlightEnvelope":
        if not isinstance(data, Mapping) or set(data) != {"variant", "air_speeds", "wind_max"}:
            raise ValueError(f"a flight envelope is {{'variant', 'air_speeds', 'wind_max'}}, got {data!r}"[:200])
        return cls(variant=data["variant"], air_speeds=tuple(data["air_speeds"]), wind_max=data["wind_max"])

    def refusal(self, orbit: Any, wind_estimate: Any = None) -> str | None:
        """Why ``orbit`` (flown with the condition :func:`condition_of_orbit`) is outside the envelope,
        as one clause, or None when it is inside."""
        if orbit.variant != self.variant:
            return f"the orbit is of the {orbit.variant!r} variant, the envelope of {self.variant!r}"
        c = condition_of_orbit(orbit, wind_estimate)
        tol = SPEED_TOLERANCE
        for name, vec in (("air velocity", orbit.velocity - orbit.wind), ("wind", orbit.wind), ("wind estimate", c[3:])):
            if abs(vec[2]) > tol:
                return f"the orbit's {name} {np.round(vec, 6).tolist()} m/s is not horizontal (the envelope holds none)"
        speed = float(np.hypot(*(orbit.velocity - orbit.wind)[:2]))
        if speed > self.air_speeds[-1] + tol:
            return f"its air speed {speed:.4g} m/s is beyond the envelope's {self.air_speeds[-1]:g} m/s"
        for name, vec in (("wind", orbit.wind), ("wind estimate", c[3:])):
            if np.linalg.norm(vec) > self.wind_max + tol:
                return f"its {name} {np.linalg.norm(vec):.4g} m/s is beyond the envelope's {self.wind_max:g} m/s"
        from fwuav_drake.periodic_orbit import orbit_heading

        have = orbit_heading(orbit)
        for name, cond in (("air velocity", np.concatenate([orbit.velocity, orbit.wind])),
                           ("condition's air velocity (v - w_hat)", c)):
            want = float(condition_heading(cond)[0])
            if abs(np.angle(np.exp(1j * (have - want)))) > HEADING_TOLERANCE:
                return (f"its heading {np.degrees(have):.4g} deg is not its {name}'s direction "
                        f"{np.degrees(want):.4g} deg (the envelope's orbits fly forward)")
        return None

    def __contains__(self, orbit: Any) -> bool:
        return self.refusal(orbit) is None


def galilean_copies(inputs: np.ndarray, *, wind_max: float, rng: np.random.Generator,
                    random_copies: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Copies of heading-frame inputs (N, 18) (:func:`condition_features`) of still-air demonstrations
    in steady winds, whose labels are the originals' (a steady wind is a translation of the air):
    first the copy holding its place (``w_hat = -a``, ``v = 0``: the air velocity met as a head wind, for
    air speeds up to ``wind_max``), then ``random_copies`` copies in winds drawn uniformly from the
    horizontal disc of radius ``wind_max`` (``v = a + w``). Returns ``(copies (M, 18), source rows
    (M,))``: each copy's row of ``inputs``, whose label it takes."""
    x = np.asarray(inputs, dtype=float)
    if x.ndim != 2 or x.shape[1] != 12 + CONDITION_SIZE:
        raise ValueError(f"galilean_copies needs heading-frame inputs (N, 18), got {x.shape}")
    s = CONDITION_SPEED_SCALE
    a = (x[:, 12:15] - x[:, 15:18]) * s
    if np.any(np.abs(x[:, 15:18]) > 0):
        raise ValueError("galilean_copies starts from still-air demonstrations (w_hat = 0)")
    hold = np.flatnonzero((np.linalg.norm(a, axis=1) > SPEED_TOLERANCE) & (np.linalg.norm(a, axis=1) <= wind_max + SPEED_TOLERANCE))
    held = x[hold].copy()
    held[:, 12:15], held[:, 15:18] = 0.0, -a[hold] / s
    out, rows = [held], [hold]
    for _ in range(int(random_copies)):
        r = wind_max * np.sqrt(rng.uniform(size=len(x)))
        phi = rng.uniform(0.0, 2 * np.pi, size=len(x))
        w = np.stack([r * np.cos(phi), r * np.sin(phi), np.zeros(len(x))], 1)
        c = x.copy()
        c[:, 12:15], c[:, 15:18] = (a + w) / s, w / s
        out.append(c)
        rows.append(np.arange(len(x)))
    return np.concatenate(out), np.concatenate(rows)
