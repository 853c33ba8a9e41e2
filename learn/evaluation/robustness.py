"""The robustness test: every condition of a disturbance set, every controller, a small
fixed subset of the evaluation set; the table per condition and controller.

The learned policies fly from the proxy's kind of subset (:func:`.proxy.proxy_initial_conditions`:
the ``n_hardest`` kept conditions with the largest initial W-error plus ``n_spread`` spread over the
rest) for ``periods`` periods. The MPC expert costs 1-3 s per state and period, so it flies from an
evenly spread subset of those runs (``expert_n_ics``, :meth:`InitialConditions.subsample`) for
``expert_periods`` periods; every learned policy is also summarised on the expert's runs at the
expert's last period (same runs, same plant: a like-for-like row).

Per condition and controller (:func:`final_error_summary`): the runs, the diverged runs (the
evaluator's rule: a non-finite error or one above the divergence threshold), the first period of a
divergence, the median of the final errors ``||X(PT) - X_d||_W`` over all runs (a diverged run
counts as ``+inf``, so the median is ``inf`` once half the runs diverged) and the worst final
error of the runs that did not diverge.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from fwuav_drake.fileio import read_json_file
from fwuav_drake.orbit import HoverOrbit

from .closed_loop import ClosedLoopConfig
from .disturbance_sets import DisturbanceCondition
from .initial_conditions import InitialConditions
from .metrics import mark_diverged
from .proxy import ProxySettings, proxy_initial_conditions
from .runner import run_evaluation

__all__ = ["RobustnessSettings", "robustness_initial_conditions", "final_error_summary", "run_robustness",
           "robustness_table", "load_robustness", "ROBUSTNESS_FORMAT", "LabelRejectionCounter"]

ROBUSTNESS_FORMAT = "fwuav-robustness"


@dataclass(frozen=True)
class RobustnessSettings:
    """Sizes of the robustness test.

    Attributes:
        n_hardest, n_spread: the learned policies' initial conditions (as the proxy's).
        periods: the learned policies' periods per run.
        expert_n_ics: the expert's runs, spread evenly over the policies' (0: no expert row).
        expert_periods: the expert's periods per run (at most ``periods``).
    """

    n_hardest: int = 10
    n_spread: int = 40
    periods: int = 40
    expert_n_ics: int = 10
    expert_periods: int = 20

    def __post_init__(self) -> None:
        ProxySettings(n_hardest=self.n_hardest, n_spread=self.n_spread, periods=self.periods)  # checks those
        for name in ("expert_n_ics", "expert_periods"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 0:
                raise ValueError(f"robustness {name} must be a non-negative integer, got {v!r}")
        if self.expert_n_ics > self.n_hardest + self.n_spread:
            raise ValueError(f"robustness expert_n_ics {self.expert_n_ics} exceeds the policies' "
                             f"{self.n_hardest + self.n_spread} initial conditions it is drawn from")
        if self.expert_n_ics and not 1 <= self.expert_periods <= self.periods:
            raise ValueError(f"robustness expert_periods must be 1..periods ({self.periods}), got {self.expert_periods}")

    def to_dict(self) -> dict[str, int]:
        return {k: int(getattr(self, k)) for k in ("n_hardest", "n_spread", "periods", "expert_n_ics", "expert_periods")}


def robustness_initial_conditions(kept: InitialConditions, settings: RobustnessSettings
                                  ) -> tuple[InitialConditions, InitialConditions | None, np.ndarray | None]:
    """``(policies' runs, expert's runs or None, the expert's rows within the policies' runs or None)``."""
    ics = proxy_initial_conditions(kept, ProxySettings(n_hardest=settings.n_hardest, n_spread=settings.n_spread,
                                                       periods=settings.periods))
    if settings.expert_n_ics == 0:
        return ics, None, None
    expert_ics = ics.subsample(settings.expert_n_ics)
    rows = np.searchsorted(ics.run_index, expert_ics.run_index)  # both in the set's (sorted) order
    if not np.array_equal(ics.run_index[rows], expert_ics.run_index):
        raise AssertionError("the expert's runs are not a subset of the policies' runs")
    return ics, expert_ics, rows


def final_error_summary(errors: np.ndarray, *, periods: int, divergence_threshold: float | None) -> dict[str, Any]:
    """The table's numbers of an error matrix (runs, >= periods+1) at period ``periods``."""
    E = mark_diverged(np.asarray(errors, dtype=float)[:, : periods + 1], divergence_threshold)
    finite = np.isfinite(E)
    diverged = ~np.all(finite, axis=1)
    first = np.argmax(~finite, axis=1)[diverged]
    final = np.where(diverged, np.inf, E[:, -1])
    return {
        "n_runs": int(E.shape[0]), "periods": int(periods), "diverged": int(diverged.sum()),
        "first_divergence_period": int(first.min()) if first.size else None,
        "median_final_error": float(np.median(final)),
        "worst_final_error_non_diverged": float(final[~diverged].max()) if np.any(~diverged) else None,
    }


class LabelRejectionCounter:
    """Wraps an expert policy that reports its last batch's ``last_labels`` (``accepted`` flags,
    as :class:`expert.expert_policy.ExpertPolicy` does) and counts the labels it rejected (a
    non-strict expert then applies zero slopes for that state and period)."""

    def __init__(self, expert: Callable[[np.ndarray], np.ndarray]) -> None:
        self.expert = expert
        self.wants_state = bool(getattr(expert, "wants_state", False))
        self.name = getattr(expert, "name", type(expert).__name__)
        self.labels = 0
        self.rejected = 0

    def __call__(self, inputs: np.ndarray) -> np.ndarray:
        out = self.expert(inputs)
        labels = getattr(self.expert, "last_labels", None)
        if labels is not None:
            self.labels += int(np.size(labels.accepted))
            self.rejected += int(np.sum(~np.asarray(labels.accepted, bool)))
        return out


def run_robustness(
    policies: Mapping[str, Callable[[np.ndarray], np.ndarray]],
    orbit: HoverOrbit,
    kept: InitialConditions,
    conditions: Sequence[DisturbanceCondition],
    *,
    settings: RobustnessSettings = RobustnessSettings(),
    expert: Callable[[np.ndarray], np.ndarray] | None = None,
    expert_name: str = "MPC expert",
    config: ClosedLoopConfig = ClosedLoopConfig(),
    workers: int = 1,
    progress: bool = False,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Every condition for every policy (name -> policy) and the ``expert`` (evaluated in this
    process: give it its own executor to label in parallel); JSON-ready (``robustness_table`` renders it).

    ``config`` gives the closed loop's other settings (its ``periods`` is replaced by the settings').
    """
    if not policies and expert is None:
        raise ValueError("the robustness test needs at least one policy or the expert")
    if expert is not None and settings.expert_n_ics == 0:
        raise ValueError("an expert was given but expert_n_ics is 0")
    conditions = tuple(conditions)
    if not conditions:
        raise ValueError("the robustness test needs at least one disturbance condition")
    ics, expert_ics, expert_rows = robustness_initial_conditions(kept, settings)
    thr = config.divergence_threshold
    counted = None if expert is None else LabelRejectionCounter(expert)
    out: dict[str, Any] = {
        "format": ROBUSTNESS_FORMAT, "settings": settings.to_dict(), "variant": orbit.variant,
        "orbit": orbit.fingerprint(), "divergence_threshold": thr,
        "controllers": list(policies) + ([expert_name] if expert is not None else []),
        "expert": expert_name if expert is not None else None,
        "initial_conditions": {"policies": ics.run_index.tolist(),
                               "expert": None if expert_ics is None else expert_ics.run_index.tolist()},
        "conditions": [],
    }
    for cond in conditions:
        entry: dict[str, Any] = {**cond.to_dict(), "results": {}}
        for name, policy in policies.items():
            t0 = time.perf_counter()
            res = run_evaluation(policy, orbit, ics, replace(config, periods=settings.periods),
                                 policy_id=f"robustness:{name}", disturbance=cond.disturbance, workers=workers,
                                 progress=progress)  # fmt: skip
            row = final_error_summary(res.errors, periods=settings.periods, divergence_threshold=thr)
            row["wall_s"] = time.perf_counter() - t0
            if expert_rows is not None:
                row["on_expert_runs"] = final_error_summary(res.errors[expert_rows], periods=settings.expert_periods,
                                                            divergence_threshold=thr)
            entry["results"][name] = row
            if log:
                log(f"{cond.name}: {name} diverged {row['diverged']}/{row['n_runs']} ({row['wall_s']:.0f} s)")
        if counted is not None:
            t0 = time.perf_counter()
            before = (counted.labels, counted.rejected)
            res = run_evaluation(counted, orbit, expert_ics, replace(config, periods=settings.expert_periods),
                                 policy_id=f"robustness:{expert_name}", disturbance=cond.disturbance, workers=1,
                                 progress=progress)  # fmt: skip
            row = final_error_summary(res.errors, periods=settings.expert_periods, divergence_threshold=thr)
            row.update(wall_s=time.perf_counter() - t0, labels=counted.labels - before[0],
                       rejected_labels=counted.rejected - before[1])
            entry["results"][expert_name] = row
            if log:
                log(f"{cond.name}: {expert_name} diverged {row['diverged']}/{row['n_runs']} ({row['wall_s']:.0f} s)")
        out["conditions"].append(entry)
    return out


def _g(v: Any) -> str:
    if v is None:
        return "-"
    return "inf" if v == float("inf") else f"{v:.3g}"


def robustness_table(result: Mapping[str, Any]) -> str:
    """The markdown table (with its legend) of a :func:`run_robustness` result."""
    s = result["settings"]
    expert = result.get("expert")
    lines = [
        f"Robustness ({result.get('variant', '?')} orbit): each controller flies the nominal orbit's policy on the "
        f"disturbed plant. Learned policies: {s['n_hardest'] + s['n_spread']} initial conditions "
        f"({s['n_hardest']} hardest + {s['n_spread']} spread) x {s['periods']} periods"
        + (f"; {expert}: {s['expert_n_ics']} of them x {s['expert_periods']} periods, and each policy again on "
           f"those runs (\"on the expert's runs\")." if expert else "."),
        "Diverged: runs with a non-finite error or one above the divergence threshold "
        f"({_g(result.get('divergence_threshold'))}); first divergence: the earliest period at which a run diverged; "
        "median final error: the median of ||X(PT) - X_d||_W over all runs, a diverged run counting as inf; "
        "worst final error: the largest of the runs that did not diverge.",
        "",
        "| Condition | Controller | Runs x periods | Diverged | First divergence [period] | Median final error | Worst final error (non-diverged) |",
        "|---|---|---|---|---|---|---|",
    ]

    def row(cond: str, name: str, r: Mapping[str, Any]) -> str:
        extra = f" ({r['rejected_labels']} of {r['labels']} labels rejected)" if r.get("rejected_labels") else ""
        return (f"| {cond} | {name} | {r['n_runs']} x {r['periods']} | {r['diverged']}{extra} | "
                f"{_g(r['first_divergence_period'])} | {_g(r['median_final_error'])} | "
                f"{_g(r['worst_final_error_non_diverged'])} |")

    for c in result["conditions"]:
        label = c["name"]
        for name, r in c["results"].items():
            lines.append(row(label, name, r))
        if expert:
            for name, r in c["results"].items():
                if "on_expert_runs" in r:
                    lines.append(row(label, f"{name} (on the expert's runs)", r["on_expert_runs"]))
    lines += ["", "Conditions (inertial axes: x forward, y right, z down):", ""]
    lines += [f"- {c['name']}: {c.get('label', c['name'])}" for c in result["conditions"]]
    return "\n".join(lines) + "\n"


def load_robustness(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A result written by ``fwuav evaluate robustness --out`` (``ValueError`` for another file)."""
    p = Path(path)
    data = read_json_file(p, "robustness result")
    if not isinstance(data, dict) or data.get("format") != ROBUSTNESS_FORMAT:
        raise ValueError(f"{p} is not a robustness result (expected \"format\": {ROBUSTNESS_FORMAT!r})")
    return data
