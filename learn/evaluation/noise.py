"""Measurement noise on the policy input (``reference_learning.md`` section 5.5, ``decisions.md``).

Each period a fresh perturbation ``derr = scale * PV * n`` is drawn, with ``n`` (12,) either
bounded radial-uniform per 3-block (the reference: ``r c/|c|``, ``|block| <= 1``, as the initial
conditions) or standard Gaussian (the paper's text). The *measured* state is ``X (+) derr``: additive
on ``x, xdot, Omega`` and ``R exp(hat(derr_theta))`` on the attitude. Only the policy sees it; the
true state is propagated unchanged.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fwuav_drake.so3 import expm_so3
from fwuav_drake.state import pack_state, unpack_state
from fwuav_drake.tracking import sample_unit_blocks

__all__ = ["MeasurementNoise", "oplus", "run_noise_seed", "period_noise", "NOISE_KINDS"]

#: Same names as ``fwuav_drake.systems.PeriodicPolicyController``'s ``noise`` option.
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


def oplus(X: np.ndarray, dX: np.ndarray) -> np.ndarray:
    """``X (+) dX`` for states (B,18) and physical perturbations (B,12) [m, rad, m/s, rad/s]:
    additive on ``x, xdot, Omega``, ``R exp(hat(dtheta))`` on the attitude."""
    s = unpack_state(np.asarray(X, dtype=float))
    d = np.asarray(dX, dtype=float)
    return pack_state(s.x + d[:, 0:3], s.R @ expm_so3(d[:, 3:6]), s.xdot + d[:, 6:9], s.Omega + d[:, 9:12])


def run_noise_seed(seed: int, run_index: int) -> int:
    """The noise seed of one run, derived from the evaluation's ``seed`` and the run's index: the
    noise a run sees does not depend on how runs are split into chunks or workers."""
    return int(np.random.SeedSequence([int(seed), int(run_index)]).generate_state(1, np.uint64)[0])


def period_noise(noise: MeasurementNoise, run_seed: int, period_index: int) -> np.ndarray:
    """The normalised noise (12,) of period ``period_index`` of the run seeded ``run_seed``; drawn from
    ``default_rng((run_seed, period_index))`` exactly as ``PeriodicPolicyController`` does with
    ``rng=run_seed``, so a batched run and a Diagram run see the same noise."""
    return noise.draw_normalised(np.random.default_rng((int(run_seed), int(period_index))), 1)[0]
