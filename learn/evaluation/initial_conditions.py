"""The evaluation set of initial conditions (``reference_learning.md`` section 5.1, ``decisions.md``
"Evaluation").

1500 base draws from the MATLAB-compatible stream (``numpy.random.RandomState(1).random_sample``
equals MATLAB's ``rng(1); rand``), each a 12-vector of four 3-blocks ``x, theta, xdot, Omega`` of
radius ``r ~ U(0,1)`` along the normalised direction of ``c ~ U([-1,1]^3)``
(:func:`fwuav_drake.tracking.sample_unit_blocks`), times 13 scales ``logspace(1, -2, 13)``: 19500
candidates ``X0 = X_d (+) s PV block`` about the orbit's phase-0 state. Those with
``||X0 - X_d||_W < 1`` are kept (12291 for the reference orbit).

Run index convention: candidate ``j * n_base + i`` is base draw ``i`` at scale ``j`` (scale-major,
largest scale first). The index is kept with every result so subsets stay traceable.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from fwuav_drake.orbit import HoverOrbit
from fwuav_drake.tracking import perturb_states, sample_unit_blocks, weighted_error_norm
from fwuav_drake.validation import SEED_MAX, check_int

__all__ = ["InitialConditions", "evaluation_initial_conditions", "EVALUATION_SCALES", "N_BASE_DRAWS", "MAX_N_BASE",
           "DEFAULT_TRAJECTORY_RUN"]

#: Number of base perturbation draws of the reference evaluation.
N_BASE_DRAWS = 1500
#: Largest ``n_base``: 13 scales x 1e5 draws are 1.3 million candidate states (0.19 GB each copy).
MAX_N_BASE = 100_000
#: The 13 perturbation scales ``logspace(1, -2, 13)``.
EVALUATION_SCALES = np.logspace(1.0, -2.0, 13)
#: The evaluation run of the closed-loop trajectory figure: base draw 0 at scale 0.1 (run index convention below).
DEFAULT_TRAJECTORY_RUN = int(np.flatnonzero(np.isclose(EVALUATION_SCALES, 0.1))[0]) * N_BASE_DRAWS


@dataclass(frozen=True, eq=False)
class InitialConditions:
    """A set of closed-loop initial conditions about a hover orbit.

    Attributes:
        X0: initial states (n,18) in the 18-vector layout.
        run_index: index of each state in the full candidate set (n,) (``scale_index * n_base + base_index``).
        base_index: which base draw (n,).
        scale_index: which scale (n,).
        scale: the perturbation scale ``s`` (n,).
        initial_error: ``||X0 - X_d||_W`` (n,).
        kept: whether ``initial_error < keep_below`` (n,).
        info: how the set was made (seed, n_base, scales, threshold, orbit fingerprint), JSON-ready.
    """

    X0: np.ndarray
    run_index: np.ndarray
    base_index: np.ndarray
    scale_index: np.ndarray
    scale: np.ndarray
    initial_error: np.ndarray
    kept: np.ndarray
    info: dict[str, Any]

    def __len__(self) -> int:
        return int(self.X0.shape[0])

    def select(self, mask_or_index: np.ndarray) -> "InitialConditions":
        """The subset given by a boolean mask or an index array (order kept)."""
        sel = np.asarray(mask_or_index)
        pick = (lambda a: a[sel])
        return InitialConditions(
            X0=pick(self.X0), run_index=pick(self.run_index), base_index=pick(self.base_index),
            scale_index=pick(self.scale_index), scale=pick(self.scale), initial_error=pick(self.initial_error),
            kept=pick(self.kept), info=dict(self.info),
        )  # fmt: skip

    def kept_only(self) -> "InitialConditions":
        """The conditions that enter the metrics (``||X0 - X_d||_W < keep_below``)."""
        return self.select(self.kept)

    def subsample(self, n: int) -> "InitialConditions":
        """``n`` conditions spread evenly over this (ordered) set, so every scale stays represented.

        Used for reduced runs; ``n == len(self)`` returns the set unchanged, more is refused.
        """
        n = check_int(n, "number of initial conditions", minimum=1)
        if n > len(self):
            raise ValueError(f"{n} initial conditions asked for, but the set holds only {len(self)}")
        if n == len(self):
            return self
        idx = np.unique(np.round(np.linspace(0, len(self) - 1, n)).astype(int))
        return self.select(idx)

    def per_scale_counts(self) -> list[int]:
        """How many kept conditions each scale has (over the scales of ``info``)."""
        n_scales = len(self.info["scales"])
        return np.bincount(self.scale_index[self.kept], minlength=n_scales).astype(int).tolist()


def evaluation_initial_conditions(
    orbit: HoverOrbit,
    *,
    n_base: int = N_BASE_DRAWS,
    scales: np.ndarray = EVALUATION_SCALES,
    seed: int = 1,
    keep_below: float = 1.0,
) -> InitialConditions:
    """All ``n_base * len(scales)`` candidate initial conditions about ``orbit``'s phase-0 state.

    Args:
        orbit: the hover orbit (its ``X0`` is ``X_d`` and its ``scales`` are ``PV``).
        n_base: number of base draws.
        scales: perturbation scales ``s`` (dimensionless multiples of ``PV``).
        seed: seed of the MATLAB-compatible stream (``numpy.random.RandomState(seed)``).
        keep_below: the kept set is ``||X0 - X_d||_W < keep_below``.

    Returns:
        Every candidate (use :meth:`InitialConditions.kept_only` for the evaluation set).
    """
    n_base = check_int(n_base, "n_base (base perturbation draws)", minimum=1, maximum=MAX_N_BASE)
    seed = check_int(seed, "seed of the evaluation set", minimum=0, maximum=SEED_MAX)
    s = np.asarray(scales, dtype=float).ravel()
    if s.size == 0 or not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise ValueError(f"scales must be positive finite numbers, got {scales!r}")
    if not (keep_below > 0):
        raise ValueError(f"keep_below must be positive, got {keep_below}")
    blocks = sample_unit_blocks(np.random.RandomState(seed), int(n_base))  # (n_base, 12)
    pv = np.asarray(orbit.scales)
    dX = (s[:, None, None] * pv[None, None, :] * blocks[None, :, :]).reshape(-1, 12)
    X0 = perturb_states(orbit.X0, dX)
    err = weighted_error_norm(X0, orbit.X0, pv)
    n = X0.shape[0]
    scale_index = np.repeat(np.arange(s.size), n_base)
    info = {
        "seed": int(seed),
        "stream": "numpy.random.RandomState.random_sample (MATLAB rng(seed); rand)",
        "n_base": int(n_base),
        "scales": s.tolist(),
        "keep_below": float(keep_below),
        "orbit": orbit.fingerprint(),
    }
    return InitialConditions(
        X0=X0, run_index=np.arange(n), base_index=np.tile(np.arange(n_base), s.size), scale_index=scale_index,
        scale=s[scale_index], initial_error=err, kept=err < keep_below, info=info,
    )  # fmt: skip
