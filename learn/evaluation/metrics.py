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
           "mark_diverged", "divergence_fraction", "error_distribution", "summarise_errors", "json_ready", "BOUND_START_PERIOD",
           "BoundStatistics", "bound_statistics", "bound_from_statistics", "ErrorStatistics", "error_statistics",
           "summarise_statistics", "MAX_DIVERGED_LINES"]  # fmt: skip

#: Diverged runs the performance figure draws one by one (evenly chosen when there are more), kept
#: in :class:`ErrorStatistics`.
MAX_DIVERGED_LINES = 200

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


def _inflate(b0: float, needed: float, factor: float) -> tuple[float, int]:
    """``(b, n)``: ``b = b0 * factor^n`` with the smallest ``n >= 1`` reaching ``needed``, by repeated
    multiplication as the reference does (``b0 <= 0``, all errors zero from the start period: ``needed``)."""
    if b0 <= 0:  # degenerate: no geometric inflation possible
        return needed, 0
    b, n = b0, 0
    while True:
        b *= factor
        n += 1
        if b >= needed:
            return b, n


@dataclass(frozen=True, eq=False)
class BoundStatistics:
    """What the bound rule needs of a set of runs that all stayed finite, per period (compact: three
    curves instead of the error matrix; :func:`bound_statistics`, :func:`bound_from_statistics`).

    Attributes:
        worst: (P+1,) ``max_i E[i, k]``; ``b0`` is its maximum over ``k >= start_period``.
        rising: (P,) ``max_i min(E[i, k], E[i, k+1])`` over the steps that rise (``-inf`` where none):
            every rising step must have an end at or below ``b``.
        decrement: (P,) ``min_i [ln E[i, k] - ln E[i, k+1]]`` over the steps with both ends above the
            rule's ``b`` (``inf`` where none). Only steps ``k < start_period - 1`` can have both ends
            above ``b > b0``, but ``b`` itself is the rule's, so this curve is computed with it.
        start_period, factor: the rule's settings these curves were made for.
    """

    worst: np.ndarray
    rising: np.ndarray
    decrement: np.ndarray
    start_period: int
    factor: float


def bound_statistics(errors: np.ndarray, *, start_period: int = BOUND_START_PERIOD,
                     factor: float = BOUND_FACTOR) -> BoundStatistics:
    """The :class:`BoundStatistics` of finite ``errors`` (runs, periods+1) with more than
    ``start_period`` periods."""
    E = _matrix(errors)
    if not np.all(np.isfinite(E)) or E.shape[1] <= start_period:
        raise ValueError("bound statistics need finite errors over more than start_period periods")
    a, c = E[:, :-1], E[:, 1:]
    rising = c > a
    rising_max = np.where(rising, np.minimum(a, c), -np.inf).max(axis=0)
    worst = E.max(axis=0)
    b, _ = _inflate(float(worst[start_period:].max()), float(np.max(rising_max, initial=0.0)), factor)
    above = (a > b) & (c > b)
    with np.errstate(divide="ignore", invalid="ignore"):
        step = np.log(np.where(above, a, 1.0)) - np.log(np.where(above, c, 1.0))
    decrement = np.where(above, step, np.inf).min(axis=0)
    return BoundStatistics(worst, rising_max, decrement, int(start_period), float(factor))


def bound_from_statistics(stats: BoundStatistics, *, cap: float | None = DEFAULT_BOUND_CAP) -> UltimateBound:
    """The ultimate bound of the runs behind ``stats`` (:func:`ultimate_bound` of a finite matrix)."""
    b0 = float(stats.worst[stats.start_period:].max())
    b, n = _inflate(b0, float(np.max(stats.rising, initial=0.0)), stats.factor)
    d = float(np.min(stats.decrement, initial=np.inf))
    worst = None if d == np.inf else d
    if cap is not None and b >= cap:
        return UltimateBound(None, b0, n, worst, b, f"bound {b:.4g} is not below the cap {cap:g}")
    return UltimateBound(b, b0, n, worst, b, "")


def _bound_unless(n_columns: int, n_diverged: int, start_period: int) -> UltimateBound | None:
    """The bound when the rule cannot apply (too few periods, or diverged runs), else None."""
    if n_columns <= start_period:
        return UltimateBound(None, None, 0, None, None, f"fewer than {start_period + 1} periods recorded")
    if n_diverged:
        return UltimateBound(None, None, 0, None, None, f"{n_diverged} run(s) diverged")
    return None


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
    none = _bound_unless(E.shape[1], int(np.sum(~np.all(np.isfinite(E), axis=1))), start_period)
    if none is not None:
        return none
    return bound_from_statistics(bound_statistics(E, start_period=start_period, factor=factor), cap=cap)


def worst_case_curve(errors: np.ndarray) -> np.ndarray:
    """``M(k) = max_i E[i, k]`` (periods+1,), NaN counted as ``inf``."""
    E = _matrix(errors)
    return np.where(np.isnan(E), np.inf, E).max(axis=0)


def time_to_bound(errors: np.ndarray, bound: float | None) -> int | None:
    """``t_T`` [periods]: the smallest ``k`` with ``E[i, j] < bound`` for every run and every ``j >= k``;
    None without a bound or when the runs never all stay below it."""
    return _time_below(worst_case_curve(errors), bound)


def _time_below(M: np.ndarray, bound: float | None) -> int | None:
    """:func:`time_to_bound` from the worst-case curve ``M``."""
    if bound is None:
        return None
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
    return _window_distribution(window, start_period=start_period, pooled=pooled)


def _window_distribution(window: np.ndarray, *, start_period: int, pooled: bool) -> dict[str, float]:
    """:func:`error_distribution` of the (marked) entries ``window`` (runs, columns)."""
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
            "nonfinite_fraction": float(np.mean(~np.isfinite(v))), "n_runs": int(window.shape[0]),
            "diverged_runs": diverged_runs, "start_period": int(start_period),
            "pooled": bool(pooled)}  # fmt: skip


@dataclass(frozen=True, eq=False)
class ErrorStatistics:
    """All that :func:`summarise_statistics` and the report's performance figure need of an error
    matrix ``E`` (runs, periods+1), after the divergence rule (:func:`mark_diverged`): per run and per
    period, about (3 N + 8 P) numbers instead of N (P+1), plus the few diverged runs the figure
    draws one by one (:func:`error_statistics`; saved by ``learn.report_data``).

    Attributes:
        divergence_threshold: the threshold ``E`` was marked with (None: none).
        initial, final: (N,) ``E[:, 0]`` and ``E[:, -1]`` (the final-error distribution).
        diverged_at: (N,) the first period with a non-finite entry, -1 for a run that did not diverge.
        worst: (P+1,) ``max_i E[i, k]``, NaN counted as inf (:func:`worst_case_curve`).
        column_sum: (P+1,) ``sum_i E[i, k]``, non-finite as inf (the envelope's fit range without ``b``).
        kept_min, kept_median, kept_max: (P+1,) over the runs that did not diverge (NaN when every run
            diverged).
        kept_bound: the bound rule's :class:`BoundStatistics` of those runs (their ``worst`` is their
            per-period maximum); None when every run diverged or too few periods were recorded.
        shown_runs, shown_errors: the diverged runs drawn one by one (at most
            :data:`MAX_DIVERGED_LINES`, evenly chosen) and their rows of ``E``.
    """

    divergence_threshold: float | None
    initial: np.ndarray
    final: np.ndarray
    diverged_at: np.ndarray
    worst: np.ndarray
    column_sum: np.ndarray
    kept_min: np.ndarray
    kept_median: np.ndarray
    kept_max: np.ndarray
    kept_bound: BoundStatistics | None
    shown_runs: np.ndarray
    shown_errors: np.ndarray

    @property
    def n_runs(self) -> int:
        return int(self.diverged_at.size)

    @property
    def periods(self) -> int:
        return int(self.worst.size - 1)

    @property
    def kept(self) -> np.ndarray:
        """(N,) the runs that did not diverge."""
        return self.diverged_at < 0


def error_statistics(errors: np.ndarray, *, divergence_threshold: float | None = None) -> ErrorStatistics:
    """The :class:`ErrorStatistics` of ``errors`` (runs, periods+1) under ``divergence_threshold``."""
    E = mark_diverged(errors, divergence_threshold)
    finite = np.isfinite(E)
    kept = np.all(finite, axis=1)
    K = E[kept]
    with np.errstate(all="ignore"):
        if K.size:
            curves = (K.min(axis=0), np.median(K, axis=0), K.max(axis=0))
        else:
            curves = tuple(np.full(E.shape[1], np.nan) for _ in range(3))
    bound = bound_statistics(K) if K.size and E.shape[1] > BOUND_START_PERIOD else None
    bad = np.flatnonzero(~kept)
    shown = bad[np.unique(np.linspace(0, bad.size - 1, min(bad.size, MAX_DIVERGED_LINES)).round().astype(int))]
    return ErrorStatistics(
        divergence_threshold=None if divergence_threshold is None else float(divergence_threshold),
        initial=E[:, 0].copy(), final=E[:, -1].copy(),
        diverged_at=np.where(kept, -1, np.argmax(~finite, axis=1)).astype(np.int64),
        worst=worst_case_curve(E), column_sum=np.where(finite, E, np.inf).sum(axis=0),
        kept_min=curves[0], kept_median=curves[1], kept_max=curves[2], kept_bound=bound, shown_runs=shown, shown_errors=E[shown])


def _bound_of(stats: ErrorStatistics, n_diverged: int, cap: float | None) -> UltimateBound:
    none = _bound_unless(stats.periods + 1, n_diverged, BOUND_START_PERIOD)
    if none is not None:
        return none
    return bound_from_statistics(stats.kept_bound, cap=cap)


def summarise_statistics(stats: ErrorStatistics, *, frequency: float | None = None,
                         bound_cap: float | None = DEFAULT_BOUND_CAP) -> dict[str, Any]:
    """All metrics of the error matrix behind ``stats``, JSON-ready (:func:`summarise_errors`)."""
    kept = stats.kept
    n_bad = int(np.sum(~kept))
    ub = _bound_of(stats, n_bad, bound_cap)
    tT = _time_below(stats.worst, ub.value)
    if tT is not None:
        k_fit, rule = tT, "t_T"
    else:
        k_fit, rule = int(np.argmin(stats.column_sum)), "argmin_k sum_i e_i(k)"
    env = fit_envelope(stats.worst, k_fit, frequency=frequency)
    T = None if frequency is None else 1.0 / frequency
    # The same bound over the runs that did not diverge: one diverged run makes b "none", and this
    # says how the rest behave (applied to every method alike; never a replacement for "bound").
    if kept.all():
        ub_kept = ub
    elif kept.any():
        ub_kept = _bound_of(stats, 0, bound_cap)
    else:
        ub_kept = UltimateBound(None, None, 0, None, None, "every run diverged")
    kept_tT = None
    if kept.any() and ub_kept.value is not None:
        kept_tT = _time_below(stats.kept_max, ub_kept.value)
    return {
        "n_runs": stats.n_runs,
        "periods": stats.periods,
        "bound": ub.value,
        "bound_detail": asdict(ub),
        "t_T_periods": tT,
        "t_T_s": None if (tT is None or T is None) else tT * T,
        "envelope": asdict(env) | {"fit_rule": rule},
        "divergence_fraction": float(np.mean(~kept)),
        "without_diverged": {"n_runs": int(kept.sum()), "bound": ub_kept.value, "bound_detail": asdict(ub_kept),
                             "t_T_periods": kept_tT},
        "worst_case_final": float(stats.worst[-1]),
        "final_error": _window_distribution(stats.final[:, None], start_period=stats.periods, pooled=False),
    }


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
    period with the smallest summed error over the runs. Computed from the matrix's
    :class:`ErrorStatistics`, which is all the rules need.
    """
    return summarise_statistics(error_statistics(errors, divergence_threshold=divergence_threshold),
                                frequency=frequency, bound_cap=bound_cap)
