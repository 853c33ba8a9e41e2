"""Measurement noise on the policy input (``reference_learning.md`` section 5.5, ``decisions.md``):
the one implementation, used by the batched closed-loop period
(:mod:`fwuav_drake.closed_loop_period`, hence the evaluator) and by the Drake
``PeriodicPolicyController``.

Each period a fresh perturbation ``derr = scale * PV * n`` is drawn, with ``n`` (12,) either
bounded radial-uniform per 3-block (the reference: ``r c/|c|``, ``|block| <= 1``, as the initial
conditions) or standard Gaussian (the paper's text). The *measured* state is ``X (+) derr``
(:func:`fwuav_drake.tracking.perturb_states`): additive on ``x, xdot, Omega`` and
``R exp(hat(derr_theta))`` on the attitude. Only the policy sees it; the true state is propagated
unchanged.

Streams: the noise of period ``k`` of a run seeded ``s`` is drawn from ``default_rng((s, k))``, so it
depends neither on how runs are batched nor on restarts; :func:`run_noise_seed` derives a run's seed
from an evaluation seed and the run's index.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .tracking import perturb_states, sample_unit_blocks

__all__ = ["NOISE_KINDS", "MeasurementNoise", "run_noise_seed", "period_noise", "measured_states"]

#: Noise models: bounded radial-uniform per 3-block (the reference) or Gaussian.
NOISE_KINDS = ("radial", "gaussian")


@dataclass(frozen=True)
class MeasurementNoise:
    """Noise on the measured state that the policy sees.

    Attributes:
        kind: ``"radial"`` (bounded radial-uniform, the reference; every normalised block has norm <= ``scale``) or
            ``"gaussian"`` (every normalised component has standard deviation ``scale``).
        scale: size in normalised units (multiples of ``PV``); 1e-3 in the reference.
    """

    kind: str = "radial"
    scale: float = 1e-3

    def __post_init__(self) -> None:
        if self.kind not in NOISE_KINDS:
            raise ValueError(f"noise kind {self.kind!r} is not one of {NOISE_KINDS}")
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"noise scale must be positive and finite, got {self.scale}")

    def draw_normalised(self, rng: np.random.Generator, n: int = 1) -> np.ndarray:
        """``n`` normalised perturbations (n,12) (multiply by ``PV`` for physical units)."""
        if self.kind == "radial":
            return self.scale * sample_unit_blocks(rng, n)
        return self.scale * rng.standard_normal((n, 12))

    def to_dict(self) -> dict:
        return {"kind": self.kind, "scale": float(self.scale)}


def run_noise_seed(seed: int, run_index: int) -> int:
    """The noise seed of one run, derived from an evaluation's ``seed`` and the run's index: the
    noise a run sees does not depend on how runs are split into chunks or workers."""
    return int(np.random.SeedSequence([int(seed), int(run_index)]).generate_state(1, np.uint64)[0])


def period_noise(noise: MeasurementNoise, run_seed: int, period_index: int) -> np.ndarray:
    """The normalised noise (12,) of period ``period_index`` of the run seeded ``run_seed``, drawn
    from ``default_rng((run_seed, period_index))``."""
    return noise.draw_normalised(np.random.default_rng((int(run_seed), int(period_index))), 1)[0]


def measured_states(X: np.ndarray, noise: MeasurementNoise, run_seeds: Sequence[int], period_index: int,
                    scales: np.ndarray) -> np.ndarray:
    """The states (B,18) the policy measures at the start of period ``period_index``: ``X (+)
    period_noise * PV`` row by row, row ``i`` with the stream of ``run_seeds[i]``; ``scales`` is
    ``PV`` (12,) [m, rad, m/s, rad/s]."""
    X = np.asarray(X, dtype=float)
    if len(run_seeds) != X.shape[0]:
        raise ValueError(f"need one noise seed per state: {len(run_seeds)} seeds for {X.shape[0]} states")
    dn = np.stack([period_noise(noise, s, period_index) for s in run_seeds]) if len(run_seeds) else np.zeros((0, 12))
    return perturb_states(X, dn * np.asarray(scales, dtype=float))
