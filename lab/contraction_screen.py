"""The contraction screen: first-period error ratios on held-out draws of initial conditions.

The paper's bound rule turns any rising step of any run into the bound (``metrics.bound_statistics``:
every rising step needs an end at or below ``b``), so a policy's ``b`` on the 12291 evaluation
conditions is decided by rare events, a few runs in 10^4 whose error grows in the first period.
Choosing a remedy by counting them on the evaluation set would tune to it. The screen counts them
instead on *held-out* draws: the evaluation set's own rule (:func:`learn.evaluation.initial_conditions.evaluation_initial_conditions`,
the same 1500 draws x 13 scales kept below W-error 1) with other seeds of its stream, many of them
(three seeds: about 37 000 conditions), over a few periods (2 by default: 20 s per policy on two
cores). ``docs/learning.md`` ("Recipes") and ``lab/NOTES.md`` record what it chose.

Per policy it reports, over the runs with ``E0 > min_initial_error`` (the rule's floor region is
not the question here): the first-period rises (``E1 > E0``), the near-rises (``E1/E0`` above each
of ``near_ratios``), the largest ``E1/E0`` and where it is, the rises in later periods (``E[k+1] >
E[k] > min_initial_error``, ``k >= 1``) and the diverged runs.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from fwuav_drake.orbit import HoverOrbit

from learn.evaluation.closed_loop import ClosedLoopConfig
from learn.evaluation.initial_conditions import N_BASE_DRAWS, evaluation_initial_conditions
from learn.evaluation.runner import run_evaluation

__all__ = ["ScreenSettings", "EVALUATION_SET_SEED", "contraction_screen"]

#: The stream seed of the evaluation set itself (the paper's 12291 conditions): not a held-out draw.
EVALUATION_SET_SEED = 1


@dataclass(frozen=True)
class ScreenSettings:
    """What the screen runs.

    Attributes:
        seeds: stream seeds of the held-out draws (each gives the evaluation set's rule with that seed).
        periods: closed-loop periods per run (at least 2: the first-period ratio and a later rise).
        min_initial_error: runs with ``E0`` at or below it are not counted (W-norm, dimensionless).
        near_ratios: thresholds of ``E1/E0`` counted as near-rises.
        n_base: base draws per seed (the evaluation set's 1500).
    """

    seeds: tuple[int, ...] = (2, 3, 4)
    periods: int = 2
    min_initial_error: float = 0.01
    near_ratios: tuple[float, ...] = (0.7, 0.5)
    n_base: int = N_BASE_DRAWS

    def __post_init__(self) -> None:
        if not self.seeds or len(set(self.seeds)) != len(self.seeds) or any(
                isinstance(s, bool) or int(s) != s or s < 0 for s in self.seeds):
            raise ValueError(f"screen seeds must be distinct non-negative integers, got {self.seeds!r}")
        if isinstance(self.periods, bool) or int(self.periods) != self.periods or self.periods < 2:
            raise ValueError(f"screen periods must be an integer >= 2, got {self.periods!r}")
        if not (np.isfinite(self.min_initial_error) and self.min_initial_error >= 0):
            raise ValueError(f"min_initial_error must be a finite number >= 0, got {self.min_initial_error!r}")
        if not self.near_ratios or any(not (0 < r < 1) for r in self.near_ratios):
            raise ValueError(f"near_ratios must be numbers in (0, 1), got {self.near_ratios!r}")
        if isinstance(self.n_base, bool) or int(self.n_base) != self.n_base or self.n_base < 1:
            raise ValueError(f"n_base must be a positive integer, got {self.n_base!r}")


def _ratio_summary(E: np.ndarray, seed_of: np.ndarray, run_of: np.ndarray, s: ScreenSettings) -> dict[str, Any]:
    """The screen's counts of one policy from its error matrix ``E`` (runs, periods+1)."""
    finite = np.all(np.isfinite(E), axis=1)
    E0, E1 = E[:, 0], E[:, 1]
    counted = finite & (E0 > s.min_initial_error)
    ratio = np.where(counted, E1 / np.where(counted, E0, 1.0), -np.inf)
    later = (E[:, 2:] > E[:, 1:-1]) & (E[:, 1:-1] > s.min_initial_error)
    worst = int(np.argmax(ratio))
    return {
        "n_runs": int(E.shape[0]), "n_counted": int(counted.sum()), "diverged": int((~finite).sum()),
        "rises": int(np.sum(ratio > 1)),
        "near_rises": {f"{r:g}": int(np.sum(ratio > r)) for r in s.near_ratios},
        "max_ratio": float(ratio[worst]) if counted.any() else None,
        "max_ratio_at": {"seed": int(seed_of[worst]), "run": int(run_of[worst]), "initial_error": float(E0[worst])}
        if counted.any() else None,
        "later_rises": int(np.sum(np.any(later & finite[:, None], axis=1))),
    }


def contraction_screen(policies: Mapping[str, Any], orbit: HoverOrbit, settings: ScreenSettings = ScreenSettings(),
                       *, workers: int = 1, progress: bool = False) -> dict[str, Any]:
    """Screen each policy of ``policies`` (name -> policy) on the held-out draws of ``settings``.

    Returns, JSON-ready: the draws (seeds, conditions per seed, whether the evaluation set's own seed
    is among them) and, per name, the counts of :func:`_ratio_summary` and the wall time [s].
    """
    if not policies:
        raise ValueError("the screen needs at least one policy")
    draws = [(s, evaluation_initial_conditions(orbit, n_base=settings.n_base, seed=s).kept_only()) for s in settings.seeds]
    seed_of = np.concatenate([np.full(len(ics), s) for s, ics in draws])
    run_of = np.concatenate([np.arange(len(ics)) for _, ics in draws])
    cfg = ClosedLoopConfig(periods=settings.periods)
    out: dict[str, Any] = {"seeds": list(settings.seeds), "conditions": {str(s): len(ics) for s, ics in draws},
                           "includes_evaluation_set": EVALUATION_SET_SEED in settings.seeds,
                           "periods": settings.periods, "min_initial_error": settings.min_initial_error,
                           "methods": {}}
    for name, policy in policies.items():
        t0 = time.perf_counter()
        E = np.concatenate([run_evaluation(policy, orbit, ics, cfg, policy_id=f"screen:{name}:{s}", workers=workers,
                                           progress=progress).errors for s, ics in draws])
        out["methods"][name] = {**_ratio_summary(E, seed_of, run_of, settings), "wall_s": time.perf_counter() - t0}
    return out
