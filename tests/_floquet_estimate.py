"""An independent estimate of an orbit's Floquet multipliers for the tests: Richardson-extrapolated
central differences of the compiled integrator's period (no AutoDiffXd), in the orbit's own
coordinates (``fwuav_drake.systems.period_map.differenced_period_map``)."""
from __future__ import annotations

import numpy as np

from expert.floquet import multipliers_sorted
from fwuav_drake.integrators import simulate_model
from fwuav_drake.systems.period_map import differenced_period_map


def richardson_moduli(orbit, rel_step: float = 3e-5, steps_per_period: int = 100) -> np.ndarray:
    """Multiplier moduli (12,), by decreasing size, from Richardson differences at ``rel_step * PV``."""
    def period(X):
        return simulate_model(orbit.model(), X, periods=1, steps_per_period=steps_per_period).X[:, -1]

    return np.abs(multipliers_sorted(differenced_period_map(orbit, period, rel_step=rel_step).A))
