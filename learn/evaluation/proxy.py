"""The fast proxy of the full Monte-Carlo evaluation: a fixed subset of the evaluation set.

The full evaluation runs every kept initial condition (12291 for the shipped orbits) for 200
periods. Every run that diverged in the full evaluations of this project started far from the
orbit (initial W-error 0.29 and above, the set's limit being 1), so the proxy keeps the
``n_hardest`` kept conditions with the largest initial W-error, plus ``n_spread`` conditions spread
evenly (in the set's own order: scale-major, so every scale stays represented) over the rest. Its
runs are the full set's runs (same states, same closed loop; the batch composition changes only the
last bits, about 1e-14 relative after a few periods), so a run that diverges on the proxy diverges in
the full evaluation too, up to runs balanced on the edge where round-off decides; the converse is
what the proxy's validation (``docs/learning.md``) measures on the committed policies.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any, Mapping

import numpy as np

from fwuav_drake.orbit import HoverOrbit

from .closed_loop import ClosedLoopConfig
from .initial_conditions import InitialConditions
from .local_stability import closed_loop_stability
from .metrics import summarise_errors
from .runner import run_evaluation

__all__ = ["ProxySettings", "proxy_initial_conditions", "run_proxy"]


@dataclass(frozen=True)
class ProxySettings:
    """What the proxy runs.

    Attributes:
        n_hardest: kept initial conditions with the largest initial W-error.
        n_spread: further kept conditions spread evenly over the rest of the set.
        periods: closed-loop periods per run (the full evaluation's 200).
    """

    n_hardest: int = 500
    n_spread: int = 500
    periods: int = 200

    def __post_init__(self) -> None:
        for name in ("n_hardest", "n_spread", "periods"):
            v = getattr(self, name)
            if int(v) != v or v < 0:
                raise ValueError(f"proxy {name} must be a non-negative integer, got {v!r}")
        if self.n_hardest + self.n_spread == 0:
            raise ValueError("the proxy needs at least one initial condition (n_hardest + n_spread > 0)")
        if self.periods < 1:
            raise ValueError(f"proxy periods must be positive, got {self.periods}")


def proxy_initial_conditions(kept: InitialConditions, settings: ProxySettings = ProxySettings()) -> InitialConditions:
    """The proxy's subset of the kept evaluation set ``kept``, in the set's own order.

    ``ValueError`` when ``kept`` holds conditions outside the kept set or fewer conditions than asked.
    """
    if not np.all(kept.kept):
        raise ValueError("the proxy is drawn from the kept evaluation set: pass evaluation_initial_conditions(...).kept_only()")
    n = len(kept)
    want = settings.n_hardest + settings.n_spread
    if want > n:
        raise ValueError(f"the proxy asks for {want} initial conditions, the evaluation set has {n}")
    # Stable sort: ties keep the set's order, so the subset is the same on every machine.
    hardest = np.argsort(-kept.initial_error, kind="stable")[: settings.n_hardest]
    rest = np.setdiff1d(np.arange(n), hardest)
    spread = rest[np.unique(np.round(np.linspace(0, rest.size - 1, settings.n_spread)).astype(int))] \
        if settings.n_spread else np.empty(0, int)
    chosen = np.sort(np.concatenate([hardest, spread]))
    sub = kept.select(chosen)
    info = dict(sub.info, proxy={"n_hardest": settings.n_hardest, "n_spread": settings.n_spread,
                                 "min_hardest_initial_error": float(kept.initial_error[hardest].min())
                                 if hardest.size else None})
    return InitialConditions(X0=sub.X0, run_index=sub.run_index, base_index=sub.base_index,
                             scale_index=sub.scale_index, scale=sub.scale, initial_error=sub.initial_error,
                             kept=sub.kept, info=info)


def run_proxy(
    policies: Mapping[str, Any],
    orbit: HoverOrbit,
    kept: InitialConditions,
    *,
    settings: ProxySettings = ProxySettings(),
    config: ClosedLoopConfig | None = None,
    workers: int = 1,
    progress: bool = False,
) -> dict[str, Any]:
    """Evaluate each policy of ``policies`` (name -> policy) on the proxy subset of ``kept``.

    Returns, JSON-ready: the subset's description and, per name, the diverged count, the bound ``b``
    by the paper's rule (None when any run diverged), the bound over the runs that did not diverge,
    the worst final error, the wall time [s], and the spectral radius of the closed-loop period map
    at ``X_d`` (:func:`~learn.evaluation.local_stability.closed_loop_stability`; below 1: the orbit
    attracts nearby states).
    """
    if not policies:
        raise ValueError("run_proxy needs at least one policy")
    ics = proxy_initial_conditions(kept, settings)
    cfg = ClosedLoopConfig(periods=settings.periods) if config is None else config
    if cfg.periods != settings.periods:
        raise ValueError(f"config.periods {cfg.periods} differs from the proxy's {settings.periods}")
    out: dict[str, Any] = {"n_runs": len(ics), "periods": settings.periods, "subset": ics.info["proxy"],
                           "methods": {}}
    for name, policy in policies.items():
        t0 = time.perf_counter()
        res = run_evaluation(policy, orbit, ics, cfg, policy_id=f"proxy:{name}", workers=workers, progress=progress)
        wall = time.perf_counter() - t0
        s = summarise_errors(res.errors, frequency=orbit.frequency, divergence_threshold=cfg.divergence_threshold)
        diverged = int(round(s["divergence_fraction"] * s["n_runs"]))
        out["methods"][name] = {
            "diverged": diverged, "bound": s["bound"], "bound_reason": s["bound_detail"]["reason"],
            "bound_without_diverged": s["without_diverged"]["bound"],
            "worst_final_error": s["worst_case_final"], "wall_s": wall,
            "diverged_initial_error_min": float(res.initial_error[res.diverged].min()) if diverged else None,
            "spectral_radius_at_orbit": closed_loop_stability(policy, orbit, config=replace(cfg, periods=1))["spectral_radius"],
        }
    return out
