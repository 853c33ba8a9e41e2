"""Closed-loop performance metrics, each a pure function of the error matrix
(``reference_learning.md`` sections 5.3-5.4, ``decisions.md`` "Evaluation").

The error matrix ``E`` has one row per run and one column per period end, ``E[i, k] =
||X_i(kT) - X_d||_W`` for ``k = 0..P``; ``inf`` (or NaN) marks a diverged run.

* :func:`ultimate_bound`: ``b`` = ``b0 * 1.01^n``, ``b0 = max_{i, k >= 9} E[i, k]``, with the
  smallest ``n >= 1`` such that every one-period step with both ends above ``b`` is non-increasing.
* :func:`time_to_bound`: ``t_T``, the first period index after which every run stays below ``b``.
* :func:`fit_envelope`: ``e0 exp(-gamma k)`` above the worst-case curve ``M(k) = max_i E[i, k]``
  for ``k = 0..k_fit``, minimising ``sum_k [ln e0 - gamma k - ln M(k)] / (k + 1)`` subject to the
  envelope being above ``M``, ``e0 >= 1`` and ``gamma >= 0``: a linear programme in
  ``(ln e0, gamma)``, solved exactly (HiGHS through ``scipy.optimize.linprog``).
* :func:`divergence_fraction`, :func:`error_distribution` (the noise-test box plot).

:func:`summarise_errors` also reports ``b`` and ``t_T`` over the runs that did not diverge
(``"without_diverged"``), since a single diverged run leaves ``b`` undefined.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.optimize import linprog

from fwuav_drake.fileio import json_ready  # noqa: F401  (re-exported: one home, the core)

__all__ = ["UltimateBound", "Envelope", "ultimate_bound", "time_to_bound", "fit_envelope", "worst_case_curve",
           "mark_diverged", "divergence_fraction", "error_distribution", "summarise_errors", "json_ready", "BOUND_START_PERIOD"]  # fmt: skip

#: ``b0`` is the maximum error over periods ``k >= 9`` (MATLAB columns 10..201).
BOUND_START_PERIOD = 9
BOUND_FACTOR = 1.01
#: A bound at or above the initial-condition threshold (``||X0 - X_d||_W < 1``) is no ultimate bound.
DEFAULT_BOUND_CAP = 1.0


def _matrix(errors: np.ndarray) -> np.ndarray:
    E = np.asarray(errors, dtype=float)
    if E.ndim != 2 or E.shape[0] == 0 or E.shape[1] < 2:
        raise ValueError(f"error matrix must be (runs, periods+1) with at least 2 columns, got shape {E.shape}")
    return E


@dataclass(frozen=True)
class UltimateBound:
    """Result of :func:`ultimate_bound`.

    Attributes:
        value: the bound ``b``, or None when none exists (see ``reason``).
        start: ``b0``, the maximum error over ``k >= start_period`` (None if not finite).
        inflations: ``n`` in ``b = b0 * 1.01^n``.
        worst_log_decrement: ``min [ln e(k) - ln e(k+1)]`` over steps with both ends above ``b``
            (the reference script's "decay_rate", per period), None if there is no such step.
        raw_value: the bound before the cap check (None if not finite).
        reason: why ``value`` is None, else "".
    """

    value: float | None
    start: float | None
    inflations: int
    worst_log_decrement: float | None
    raw_value: float | None
    reason: str = ""


def ultimate_bound(
    errors: np.ndarray,
    *,
    start_period: int = BOUND_START_PERIOD,
    factor: float = BOUND_FACTOR,
    cap: float | None = DEFAULT_BOUND_CAP,
) -> UltimateBound:
    """The ultimate bound ``b`` of the runs in ``errors`` (runs, periods+1).

    None when a run diverged (non-finite entries), when there are no periods ``>= start_period``,
    or when ``b`` would reach ``cap`` (default 1: not smaller than the initial-condition set).
    """
    E = _matrix(errors)
    if not (factor > 1):
        raise ValueError(f"inflation factor must exceed 1, got {factor}")
    if E.shape[1] <= start_period:
        return UltimateBound(None, None, 0, None, None, f"fewer than {start_period + 1} periods recorded")
    if not np.all(np.isfinite(E)):
        n_bad = int(np.sum(~np.all(np.isfinite(E), axis=1)))
        return UltimateBound(None, None, 0, None, None, f"{n_bad} run(s) diverged")
    b0 = float(E[:, start_period:].max())
    a, c = E[:, :-1], E[:, 1:]
    rising = c > a
    # Every rising step must have an end at or below b: b >= min(e(k), e(k+1)) of every rising step.
    needed = float(np.max(np.minimum(a, c)[rising], initial=0.0))
    b, n = b0, 0
    if b0 <= 0:  # all errors zero after start_period (degenerate): no geometric inflation possible
        b, n = needed, 0
    else:
        while True:  # repeated multiplication, as the reference does
            b *= factor
            n += 1
            if b >= needed:
                break
    above = (a > b) & (c > b)
    worst = float(np.min(np.log(a[above]) - np.log(c[above]))) if np.any(above) else None
    if cap is not None and b >= cap:
        return UltimateBound(None, b0, n, worst, b, f"bound {b:.4g} is not below the cap {cap:g}")
    return UltimateBound(b, b0, n, worst, b, "")


def worst_case_curve(errors: np.ndarray) -> np.ndarray:
    """``M(k) = max_i E[i, k]`` (periods+1,), NaN counted as ``inf``."""
    E = _matrix(errors)
    return np.where(np.isnan(E), np.inf, E).max(axis=0)


def time_to_bound(errors: np.ndarray, bound: float | None) -> int | None:
    """``t_T`` [periods]: the smallest ``k`` with ``E[i, j] < bound`` for every run and every ``j >= k``;
    None without a bound or when the runs never all stay below it."""
    if bound is None:
        return None
    M = worst_case_curve(errors)
    above = np.flatnonzero(~(M < bound))
    if above.size == 0:
        return 0
    t = int(above[-1]) + 1
    return t if t < M.size else None


@dataclass(frozen=True)
class Envelope:
    """An exponential envelope ``e0 exp(-gamma k)`` (k in periods) above the worst-case curve.

    Attributes:
        e0: envelope at ``k = 0`` (>= 1).
        gamma_per_period: decay rate per flapping period (>= 0).
        gamma_per_second: ``gamma_per_period * f`` [1/s] (None when no frequency was given).
        fit_periods: the curve was fitted over ``k = 0..fit_periods``.
        objective: the minimised ``sum_k [ln env(k) - ln M(k)] / (k+1)``.
        reason: non-empty when no rate could be fitted (``gamma_per_period`` is then None).
    """

    e0: float | None
    gamma_per_period: float | None
    gamma_per_second: float | None
    fit_periods: int
    objective: float | None
    reason: str = ""


def fit_envelope(worst_curve: np.ndarray, fit_periods: int, *, frequency: float | None = None) -> Envelope:
    """Fit ``e0 exp(-gamma k)`` to ``worst_curve`` (M(k), k = 0..) over ``k = 0..fit_periods``.

    Minimises ``sum_k w_k [ln e0 - gamma k - ln M(k)]``, ``w_k = 1/(k+1)``, subject to
    ``ln e0 - gamma k >= ln M(k)`` for those ``k``, ``ln e0 >= 0`` and ``gamma >= 0``; linear in
    ``(ln e0, gamma)``, so the optimum is exact.
    """
    M = np.asarray(worst_curve, dtype=float).ravel()
    K = int(fit_periods)
    if K < 0 or K >= M.size:
        raise ValueError(f"fit_periods must lie in 0..{M.size - 1}, got {fit_periods}")
    m = M[: K + 1]
    if not np.all(np.isfinite(m)) or np.any(m <= 0):
        return Envelope(None, None, None, K, None, "the worst-case curve is not finite and positive over the fit range")
    if K == 0:
        return Envelope(max(1.0, float(m[0])), None, None, 0, None, "one period only: the rate is undetermined")
    k = np.arange(K + 1, dtype=float)
    w = 1.0 / (k + 1.0)
    lnM = np.log(m)
    # variables z = (a = ln e0, gamma); minimise (sum w) a - (sum w k) gamma
    res = linprog(c=[w.sum(), -(w * k).sum()], A_ub=np.column_stack([-np.ones_like(k), k]), b_ub=-lnM,
                  bounds=[(0.0, None), (0.0, None)], method="highs")  # fmt: skip
    if res.status != 0:
        return Envelope(None, None, None, K, None, f"linear programme failed: {res.message}")
    a, g = (float(v) for v in res.x)
    obj = float(np.sum(w * (a - g * k - lnM)))
    return Envelope(float(np.exp(a)), g, None if frequency is None else g * float(frequency), K, obj, "")


def mark_diverged(errors: np.ndarray, threshold: float | None) -> np.ndarray:
    """A copy of ``errors`` with every entry above ``threshold`` (the evaluator's divergence
    threshold; None: none) set to ``inf``, so that a run that crossed it counts as diverged even
    when it did so in the last recorded period (its entry there is finite)."""
    E = np.array(_matrix(errors), dtype=float)
    if threshold is not None:
        with np.errstate(invalid="ignore"):
            E[E > threshold] = np.inf
    return E


def divergence_fraction(errors: np.ndarray, *, threshold: float | None = None) -> float:
    """Fraction of runs with a non-finite entry, or an entry above ``threshold`` when given."""
    E = _matrix(errors)
    bad = ~np.all(np.isfinite(E), axis=1)
    if threshold is not None:
        bad |= np.any(np.where(np.isfinite(E), E, 0.0) > threshold, axis=1)
    return float(np.mean(bad))


def error_distribution(errors: np.ndarray, *, start_period: int = 10, pooled: bool = True,
                       divergence_threshold: float | None = None) -> dict[str, float]:
    """Distribution of the errors after ``start_period`` (the noise test's box plot): min, quartiles,
    max, mean of the finite values, the fraction of non-finite entries, ``n_runs`` and
    ``diverged_runs`` (runs with a non-finite entry from ``start_period`` on), and
    ``max_non_diverged``, the largest error of the other runs.

    ``pooled=True`` takes every ``E[i, k]`` with ``k >= start_period``; ``False`` only ``E[:, start_period]``.
    Non-finite entries count as ``+inf`` in the quantiles. Entries above ``divergence_threshold``
    (the evaluator's) count as diverged too (:func:`mark_diverged`), the rule of
    :func:`summarise_errors`: a run stopped at the threshold in its last period is diverged here as well.
    """
    E = mark_diverged(errors, divergence_threshold)
    if start_period >= E.shape[1]:
        raise ValueError(f"start_period {start_period} is beyond the {E.shape[1] - 1} recorded periods")
    window = E[:, start_period:] if pooled else E[:, start_period:start_period + 1]
    ok = np.all(np.isfinite(window), axis=1)
    diverged_runs = int(np.sum(~ok))
    v = np.where(np.isnan(window), np.inf, window).ravel()
    with np.errstate(invalid="ignore"):  # inf - inf between two diverged entries: the quantile is inf
        q = np.quantile(v, [0.0, 0.25, 0.5, 0.75, 1.0])
    q = np.where(np.isnan(q), np.inf, q)
    fin = v[np.isfinite(v)]
    return {"min": float(q[0]), "q1": float(q[1]), "median": float(q[2]), "q3": float(q[3]), "max": float(q[4]),
            "mean": float(fin.mean()) if fin.size else float("nan"),
            "max_non_diverged": float(window[ok].max()) if ok.any() else float("nan"), "n": int(v.size),
            "nonfinite_fraction": float(np.mean(~np.isfinite(v))), "n_runs": int(E.shape[0]),
            "diverged_runs": diverged_runs, "start_period": int(start_period),
            "pooled": bool(pooled)}  # fmt: skip


def summarise_errors(
    errors: np.ndarray,
    *,
    frequency: float | None = None,
    divergence_threshold: float | None = None,
    bound_cap: float | None = DEFAULT_BOUND_CAP,
) -> dict[str, Any]:
    """All metrics of one error matrix, JSON-ready.

    Entries above ``divergence_threshold`` count as diverged (:func:`mark_diverged`). The envelope
    is fitted up to ``t_T`` when a bound exists; otherwise (as the reference does for BC) up to the
    period with the smallest summed error over the runs.
    """
    E = mark_diverged(errors, divergence_threshold)
    ub = ultimate_bound(E, cap=bound_cap)
    tT = time_to_bound(E, ub.value)
    M = worst_case_curve(E)
    if tT is not None:
        k_fit, rule = tT, "t_T"
    else:
        col = np.where(np.isfinite(E), E, np.inf).sum(axis=0)
        k_fit, rule = int(np.argmin(col)), "argmin_k sum_i e_i(k)"
    env = fit_envelope(M, k_fit, frequency=frequency)
    T = None if frequency is None else 1.0 / frequency
    # The same bound over the runs that did not diverge: one diverged run makes b "none", and this
    # says how the rest behave (applied to every method alike; never a replacement for "bound").
    kept = np.all(np.isfinite(E), axis=1)
    if kept.all():
        ub_kept = ub
    elif kept.any():
        ub_kept = ultimate_bound(E[kept], cap=bound_cap)
    else:
        ub_kept = UltimateBound(None, None, 0, None, None, "every run diverged")
    return {
        "n_runs": int(E.shape[0]),
        "periods": int(E.shape[1] - 1),
        "bound": ub.value,
        "bound_detail": asdict(ub),
        "t_T_periods": tT,
        "t_T_s": None if (tT is None or T is None) else tT * T,
        "envelope": asdict(env) | {"fit_rule": rule},
        "divergence_fraction": divergence_fraction(E),
        "without_diverged": {"n_runs": int(kept.sum()), "bound": ub_kept.value, "bound_detail": asdict(ub_kept),
                             "t_T_periods": time_to_bound(E[kept], ub_kept.value) if kept.any() else None},
        "worst_case_final": float(M[-1]),
        "final_error": error_distribution(E, start_period=E.shape[1] - 1, pooled=False),
    }
