"""Metrics of the error matrix on constructed curves, against literal transcriptions of the
reference algorithms and brute force."""
from __future__ import annotations

import numpy as np
import pytest

from learn.evaluation.metrics import (
    divergence_fraction,
    error_distribution,
    fit_envelope,
    summarise_errors,
    time_to_bound,
    ultimate_bound,
    worst_case_curve,
)


def literal_bound(E: np.ndarray) -> tuple[float, int]:
    """``control_performance.m`` as written: inflate by 1.01 at least once until gamma_min >= 0."""
    b = E[:, 9:].max()
    n = 0
    while True:
        b = 1.01 * b
        n += 1
        a, c = E[:, :-1], E[:, 1:]
        S = (a > b) & (c > b)
        if not S.any() or np.min(np.log(a[S]) - np.log(c[S])) >= 0:
            return b, n


def decaying(n_runs: int, periods: int, rng: np.random.Generator) -> np.ndarray:
    k = np.arange(periods + 1)
    a = rng.uniform(0.1, 0.99, n_runs)[:, None]
    rate = rng.uniform(0.2, 0.6, n_runs)[:, None]
    floor = rng.uniform(1e-3, 5e-3, n_runs)[:, None]
    return np.maximum(a * np.exp(-rate * k), floor)


def test_monotone_curves_bound_is_one_inflation_of_the_late_maximum():
    E = decaying(50, 40, np.random.default_rng(0))
    ub = ultimate_bound(E)
    assert ub.start == pytest.approx(E[:, 9:].max(), rel=0, abs=0)
    assert ub.inflations == 1
    assert ub.value == 1.01 * E[:, 9:].max()


def test_early_rise_forces_many_inflations():
    E = decaying(5, 30, np.random.default_rng(1))
    E[0, :4] = [0.5, 0.6, 0.55, 0.3]  # rises 0.5 -> 0.6 at k = 0
    b0 = E[:, 9:].max()
    ub = ultimate_bound(E)
    n_expected = int(np.ceil(np.log(0.5 / b0) / np.log(1.01)))
    assert ub.inflations in (n_expected, n_expected + 1)  # round-off of repeated multiplication
    assert ub.value >= 0.5 and ub.value / 1.01 < 0.5
    assert (ub.value, ub.inflations) == literal_bound(E)


@pytest.mark.parametrize("seed", range(6))
def test_bound_matches_literal_reference_loop_on_noisy_curves(seed):
    rng = np.random.default_rng(seed)
    E = decaying(30, 60, rng) * np.exp(rng.normal(0, 0.3, (30, 61)))  # non-monotone everywhere
    E = np.minimum(E, 0.9)
    ub = ultimate_bound(E, cap=None)
    assert (ub.value, ub.inflations) == literal_bound(E)
    # and the defining property holds at b but not at b / 1.01 (unless n == 1)
    a, c = E[:, :-1], E[:, 1:]
    b = ub.value
    assert not np.any((a > b) & (c > b) & (c > a))
    if ub.inflations > 1:
        b_prev = b / 1.01
        assert np.any((a > b_prev) & (c > b_prev) & (c > a))


def test_worst_log_decrement_is_min_over_steps_above_bound():
    E = np.array([[0.9, 0.5, 0.45, 0.44] + [0.01] * 10])
    ub = ultimate_bound(E)
    b = ub.value
    steps = [(E[0, k], E[0, k + 1]) for k in range(E.shape[1] - 1) if E[0, k] > b and E[0, k + 1] > b]
    assert ub.worst_log_decrement == pytest.approx(min(np.log(x) - np.log(y) for x, y in steps))


def test_no_bound_for_diverged_runs_or_above_cap():
    E = decaying(10, 30, np.random.default_rng(2))
    E[3, 20:] = np.inf
    ub = ultimate_bound(E)
    assert ub.value is None and "diverged" in ub.reason
    E2 = decaying(10, 30, np.random.default_rng(2))
    E2[0, 15] = 5.0  # growing, finite run: a "bound" would be 5.05, not below the cap 1
    ub2 = ultimate_bound(E2)
    assert ub2.value is None and ub2.raw_value == pytest.approx(5.0 * 1.01) and "cap" in ub2.reason
    assert ultimate_bound(E2, cap=None).value == pytest.approx(5.05)
    E3 = E.copy()
    E3[3, 20:] = np.nan
    assert ultimate_bound(E3).value is None


def test_time_to_bound_is_first_period_after_which_all_stay_below():
    M = np.array([0.9, 0.5, 0.3, 0.2, 0.05, 0.04, 0.21, 0.03, 0.02, 0.02, 0.02])
    E = np.vstack([M, M * 0.5])
    assert time_to_bound(E, 0.1) == 7  # M(6) = 0.21 is the last excursion
    assert time_to_bound(E, 0.95) == 0
    assert time_to_bound(E, 0.01) is None  # never below
    assert time_to_bound(E, None) is None
    ub = ultimate_bound(E)
    assert time_to_bound(E, ub.value) <= 9  # b exceeds every error from period 9 on


def test_envelope_recovers_an_exact_exponential():
    k = np.arange(30)
    env = fit_envelope(2.0 * np.exp(-0.3 * k), 20, frequency=10.0)
    assert env.e0 == pytest.approx(2.0, rel=1e-9)
    assert env.gamma_per_period == pytest.approx(0.3, rel=1e-9)
    assert env.gamma_per_second == pytest.approx(3.0, rel=1e-9)
    assert env.objective == pytest.approx(0.0, abs=1e-9)


def brute_force_envelope(M: np.ndarray, K: int) -> tuple[float, float, float]:
    k = np.arange(K + 1.0)
    lnM, w = np.log(M[: K + 1]), 1 / (k + 1)
    best = (np.inf, None, None)
    for a in np.linspace(max(0.0, lnM[0]), 3.0, 30001):
        g = min(np.min((a - lnM[1:]) / k[1:]), np.inf)
        if g < 0:
            continue
        obj = np.sum(w * (a - g * k - lnM))
        if obj < best[0]:
            best = (obj, a, g)
    return best


@pytest.mark.parametrize("seed", range(3))
def test_envelope_is_the_constrained_optimum(seed):
    rng = np.random.default_rng(seed)
    k = np.arange(25)
    M = 0.8 * np.exp(-0.25 * k) * np.exp(rng.uniform(-0.3, 0.3, k.size))  # M(0) < 1: e0 >= 1 binds
    env = fit_envelope(M, 15)
    a, g = np.log(env.e0), env.gamma_per_period
    assert env.e0 >= 1.0 and g >= 0
    assert np.all(a - g * k[:16] >= np.log(M[:16]) - 1e-12)  # envelope above the curve
    obj_bf, _, _ = brute_force_envelope(M, 15)
    assert env.objective <= obj_bf + 1e-9
    assert env.objective == pytest.approx(obj_bf, abs=1e-3)


def test_envelope_degenerate_and_nonfinite_cases():
    assert fit_envelope(np.array([0.5, 0.1]), 0).gamma_per_period is None
    bad = fit_envelope(np.array([0.5, np.inf, 0.1]), 2)
    assert bad.gamma_per_period is None and bad.reason
    with pytest.raises(ValueError):
        fit_envelope(np.array([0.5, 0.1]), 5)


def test_divergence_fraction_and_worst_curve():
    E = decaying(8, 12, np.random.default_rng(3))
    E[1, 5:] = np.inf
    E[2, 7:] = np.nan
    E[4, 3] = 2e3
    assert divergence_fraction(E) == pytest.approx(2 / 8)
    assert divergence_fraction(E, threshold=1e3) == pytest.approx(3 / 8)
    M = worst_case_curve(E)
    assert np.isinf(M[7]) and M[0] == E[:, 0].max()


def test_error_distribution_quartiles():
    E = np.zeros((4, 12))
    E[:, 10:] = np.arange(1.0, 9.0).reshape(4, 2)
    d = error_distribution(E, start_period=10)
    assert (d["min"], d["median"], d["max"], d["n"]) == (1.0, 4.5, 8.0, 8)
    assert d["q1"] == pytest.approx(np.quantile(np.arange(1.0, 9.0), 0.25))
    single = error_distribution(E, start_period=10, pooled=False)
    assert single["n"] == 4 and single["max"] == 7.0
    E[0, 11] = np.nan
    E[2, 3] = np.inf  # before the window: not counted
    d = error_distribution(E, start_period=10)
    assert d["nonfinite_fraction"] == pytest.approx(1 / 8)
    assert (d["n_runs"], d["diverged_runs"]) == (4, 1)
    assert d["max"] == np.inf and d["max_non_diverged"] == 8.0
    E[0, 10] = 50.0  # a finite entry of the diverged run does not count
    assert error_distribution(E, start_period=10)["max_non_diverged"] == 8.0
    assert error_distribution(E, start_period=10, pooled=False)["diverged_runs"] == 0  # only period 10


def test_summary_uses_argmin_rule_without_bound():
    k = np.arange(41)
    E = np.vstack([0.9 * np.exp(-0.2 * k) + 1e-3 * np.exp(0.25 * np.maximum(k - 20, 0)) for _ in range(3)])
    E[0, 35:] = np.inf  # diverges: no bound
    s = summarise_errors(E, frequency=11.7575)
    assert s["bound"] is None and s["t_T_periods"] is None
    finite_sum = np.where(np.isfinite(E), E, np.inf).sum(0)
    assert s["envelope"]["fit_periods"] == int(np.argmin(finite_sum))
    assert s["envelope"]["fit_rule"].startswith("argmin")
    assert s["divergence_fraction"] == pytest.approx(1 / 3)
    good = summarise_errors(decaying(20, 40, np.random.default_rng(4)), frequency=11.7575)
    assert good["bound"] is not None and good["envelope"]["fit_periods"] == good["t_T_periods"]
    assert good["envelope"]["gamma_per_second"] == pytest.approx(good["envelope"]["gamma_per_period"] * 11.7575)


def test_bound_without_diverged_runs_is_the_bound_of_the_others():
    E = decaying(12, 40, np.random.default_rng(5))
    with_bad = np.vstack([E, np.r_[0.5 * np.exp(0.3 * np.arange(30)), np.full(11, np.inf)]])  # diverges
    s = summarise_errors(with_bad)
    assert s["bound"] is None and s["divergence_fraction"] == pytest.approx(1 / 13)
    w = s["without_diverged"]
    b, n = literal_bound(E)
    assert w["n_runs"] == 12 and w["bound"] == pytest.approx(b, rel=1e-12) and w["bound_detail"]["inflations"] == n
    assert w["t_T_periods"] == time_to_bound(E, b)
    clean = summarise_errors(E)  # nothing diverged: the same numbers as the main bound
    assert clean["without_diverged"]["bound"] == clean["bound"] and clean["without_diverged"]["n_runs"] == 12
    dead = summarise_errors(np.full((3, 12), np.inf))
    assert dead["without_diverged"] == {"n_runs": 0, "bound": None, "t_T_periods": None,
                                        "bound_detail": dead["without_diverged"]["bound_detail"]}
    assert dead["without_diverged"]["bound_detail"]["reason"] == "every run diverged"


def test_a_crossing_of_the_divergence_threshold_in_the_last_period_counts_as_diverged():
    from learn.evaluation.metrics import mark_diverged

    E = decaying(10, 12, np.random.default_rng(6))
    late = np.vstack([E, np.r_[np.full(12, 0.5), 2e3]])  # crossed 1e3 at the last period: finite there
    s = summarise_errors(late, divergence_threshold=1e3)
    assert s["divergence_fraction"] == pytest.approx(1 / 11) and s["bound"] is None
    assert s["without_diverged"]["n_runs"] == 10
    assert s["without_diverged"]["bound"] == pytest.approx(literal_bound(E)[0], rel=1e-12)
    assert np.isinf(mark_diverged(late, 1e3)[-1, -1]) and np.array_equal(mark_diverged(late, None), late)
    assert summarise_errors(late)["without_diverged"]["n_runs"] == 11  # no threshold: only non-finite entries


@pytest.mark.parametrize("seed", range(4))
def test_statistics_hold_all_the_rules_need(seed):
    """The metrics from :class:`ErrorStatistics` (what a committed report keeps instead of the error
    matrix) are those of the matrix, and the bound's worst log-decrement is the brute-force minimum
    over every step with both ends above ``b``."""
    from learn.evaluation.metrics import error_statistics, summarise_statistics
    from learn.report_data import _statistics_arrays, _statistics_from

    rng = np.random.default_rng(100 + seed)
    E = decaying(80, 30, rng) * rng.uniform(0.95, 1.05, (80, 31))
    E[:3, 12] = E[:3, 11] * 1.5  # late rising steps: the rule must find b above them
    ub = ultimate_bound(E, cap=None)
    assert (ub.value, ub.inflations) == literal_bound(E)
    steps = [np.log(E[i, k]) - np.log(E[i, k + 1]) for i in range(80) for k in range(30)
             if E[i, k] > ub.value and E[i, k + 1] > ub.value]
    assert steps and ub.worst_log_decrement == pytest.approx(min(steps), rel=1e-14)
    with_bad = np.vstack([E, np.full((2, 31), np.inf)])
    with_bad[-1, :5] = 0.5
    for M, thr in ((E, None), (with_bad, 1e3)):
        stats = error_statistics(M, divergence_threshold=thr)
        back = _statistics_from(_statistics_arrays(stats), thr)  # the saved arrays, read back
        assert summarise_statistics(back, frequency=11.7) == summarise_errors(M, frequency=11.7, divergence_threshold=thr)
