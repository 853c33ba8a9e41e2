"""Random steady disturbances for training: the plants DAgger flies with ``disturbances=``
(:class:`learn.interactive_learners.DAgger`), as for the shipped robust policy (nominal teacher).
They are not the evaluation's conditions (``learn.evaluation``)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from fwuav_drake.disturbances import Disturbance, PlantPerturbation
from fwuav_drake.validation import check_float

__all__ = ["SteadyDisturbanceBox"]


_BOX_FIELDS = ("horizontal_wind_max", "vertical_wind_max", "thorax_mass_range", "frequency_range")


@dataclass(frozen=True)
class SteadyDisturbanceBox:
    """Random steady disturbances for training (not the evaluation's conditions): a horizontal
    wind of speed uniform in ``[0, horizontal_wind_max]`` [m/s] in a uniform direction, a vertical
    wind uniform in ``[-vertical_wind_max, vertical_wind_max]`` [m/s] (z down), a thorax mass
    factor uniform in ``[1 - thorax_mass_range, 1 + thorax_mass_range]``, and a wing-beat frequency
    factor uniform in ``[1 - frequency_range, 1 + frequency_range]`` (``frequency_range > 0`` only:
    the draw of a box without it is unchanged).

    The default (0.15 m/s, still vertical air, +-4 %, nominal frequency) covers the evaluation's
    0.05 and 0.1 m/s winds inside and leaves its 0.2 m/s and +-5 % as extrapolation.
    """

    horizontal_wind_max: float = 0.15
    vertical_wind_max: float = 0.0
    thorax_mass_range: float = 0.04
    frequency_range: float = 0.0

    def __post_init__(self) -> None:
        for name in _BOX_FIELDS:
            object.__setattr__(self, name, check_float(getattr(self, name), name, minimum=0.0))
        for name in ("thorax_mass_range", "frequency_range"):  # the factors stay positive
            if getattr(self, name) >= 1:
                raise ValueError(f"{name} must be below 1, got {getattr(self, name)}")

    def draw(self, rng: np.random.Generator, n: int) -> tuple[Disturbance, ...]:
        """``n`` disturbances drawn from ``rng`` (per draw: speed, angle, vertical wind, mass factor,
        and with a ``frequency_range`` the frequency factor)."""
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        u = rng.uniform(size=(int(n), 5 if self.frequency_range else 4))
        speed, angle = self.horizontal_wind_max * u[:, 0], 2.0 * math.pi * u[:, 1]
        vertical = self.vertical_wind_max * (2.0 * u[:, 2] - 1.0)
        mass = 1.0 + self.thorax_mass_range * (2.0 * u[:, 3] - 1.0)
        frequency = 1.0 + self.frequency_range * (2.0 * u[:, 4] - 1.0) if self.frequency_range else np.ones(len(u))
        return tuple(Disturbance(wind=(s * math.cos(a), s * math.sin(a), w),
                                 parameters=PlantPerturbation(thorax_mass=m, frequency=f))
                     for s, a, w, m, f in zip(speed, angle, vertical, mass, frequency))

    def to_dict(self) -> dict[str, float]:
        out = {"horizontal_wind_max": self.horizontal_wind_max, "vertical_wind_max": self.vertical_wind_max,
               "thorax_mass_range": self.thorax_mass_range}
        if self.frequency_range:  # only then: a box without it keeps its records (and DAgger's resume key)
            out["frequency_range"] = self.frequency_range
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "SteadyDisturbanceBox":
        unknown = set(data) - set(_BOX_FIELDS)
        if unknown:
            raise ValueError(f"unknown training-disturbance fields {sorted(unknown)}")
        return cls(**data)
