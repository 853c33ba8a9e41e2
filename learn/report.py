"""The comparison report: figures (matplotlib, Agg, PNG) and the Markdown table in the layout of the
paper's Table 1, with a legend defining every column (:data:`TABLE_LEGEND`).

One divergence rule everywhere: a run is diverged when an error is not finite or above the
evaluation's divergence threshold (``learn.evaluation.metrics.mark_diverged``), in the table, the
panel titles, the noise table and the figures alike; shares are printed by one formatter.

* :func:`plot_performance`: per method, the errors ``||X(kT) - X_d||_W`` on a log scale: the
  min-max band, median (bold) and worst case of the runs that did not diverge, the diverged runs
  one by one in grey (at most ``MAX_DIVERGED_LINES``) with red triangles at the top edge where they
  diverged, the ultimate bound ``b`` dashed (without a bound, the bound over the non-diverged runs
  dash-dotted) and the fitted envelope ``e0 exp(-gamma k)`` dotted; legends under the panels.
* :func:`plot_noise_boxes`: the noise test's box plot (min, quartiles, max per method; an infinite
  max is a triangle at the top edge with the count of diverged runs).
* :func:`plot_closed_loop`: one closed-loop run: the weighted error per period, position, velocity
  and attitude errors and the six wing-deviation channels over the transient, the initial
  perturbation in the title.
* :func:`plot_orthogonality`: ``||R^T R - I||_F`` of CG4 and RK4 against time (the paper's
  orthogonality figure).
* :func:`comparison_table`: the Markdown table (time split into training / expert / roll-out; ``b``;
  ``b`` over the non-diverged runs; ``t_T``; decay ``e0``, ``gamma``; ``||f(0)||``; MSE; N; diverged share).
* :func:`write_report`: all of the above into a folder, with ``report.md`` and ``results.json``.
* :func:`build_report`: the same from files (evaluation results, policy checkpoints, noise results,
  orthogonality histories); ``fwuav evaluate report`` on the command line. The files are read into
  a :class:`learn.report_data.ReportData` (error statistics instead of matrices), which
  :func:`write_report_data` turns into the same report, also after a round trip through its folder.

Inputs are plain dicts and arrays so the writer does not depend on how the results were produced.
A method entry (``methods[name]``) may hold:

``errors`` (runs, periods+1) array, or its ``statistics``
(:class:`learn.evaluation.metrics.ErrorStatistics`, all the table and figures need of it);
``divergence_threshold`` (entries above it count as diverged; the evaluation's setting);
``metrics`` (the dict of :func:`learn.evaluation.summarise_errors`, computed when absent);
``time_s`` = ``{"training", "expert", "rollout", "dataset_expert"}`` [s]; ``f0_norm``; ``mse``;
``n_pairs``; ``recipe``.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from fwuav_drake.fileio import atomic_write_text

from .report_data import compile_report_data, method_entry_from_policy  # noqa: F401  (re-exported)
from .report_figures import (MAX_DIVERGED_LINES, diverged_runs_text, method_metrics, method_statistics,  # noqa: F401
                             plot_closed_loop, plot_noise_boxes, plot_orthogonality, plot_performance, runs_text,
                             share_text)

__all__ = ["plot_performance", "plot_noise_boxes", "plot_closed_loop", "plot_orthogonality", "comparison_table", "write_report",
           "build_report", "write_report_data", "method_entry_from_policy", "PAPER_BOUNDS", "TABLE_COLUMNS", "TABLE_LEGEND"]  # fmt: skip

#: Ultimate bounds reported in the paper (BC: no bound).
PAPER_BOUNDS: dict[str, float | None] = {"BC": None, "DAgger": 0.0204, "DART": 0.0076, "COIL": 0.0074}

TABLE_COLUMNS = ("Method", "Training [min]", "Expert [min]", "Roll-out [min]", "Total [min]", "Data-set expert [min]", "b", "b (paper)",
                 "b (non-diverged runs)", "t_T [periods]", "e0", "gamma [1/period]", "gamma [1/s]", "‖f(0)‖", "MSE", "N", "Diverged")  # fmt: skip

#: The definition of every column of :data:`TABLE_COLUMNS`, written under the table in ``report.md``.
TABLE_LEGEND: tuple[tuple[str, str], ...] = (
    ("e_i(k)", "the weighted error ||X_i(kT) - X_d||_W of run i at the start of period k (W = 1/PV per "
               "state component), the quantity every column below is computed from."),
    ("Training [min]", "wall time of the network fits (every phase in the checkpoint's history except the "
                       "expert labelling and the roll-outs; for COIL also the Fisher matrix, projection and covariance)."),
    ("Expert [min]", "wall time of the MPC labels DAgger and DART asked for while training; the offline data set "
                     "all four share is not counted, as in the paper."),
    ("Roll-out [min]", "wall time of the DAgger/DART roll-outs of the learner's own policy."),
    ("Total [min]", "the sum of the three."),
    ("Data-set expert [min]", "the MPC time that made the offline data set the row trained on (for DAgger and "
                              "DART the set they started from): the sum of the per-solve wall times recorded in "
                              "the data set's shards, every solve of every finished run, also the rejected ones "
                              "(single-core time; the generation ran several processes at once). \"-\" when no "
                              "MPC made the data (the stand-in LQR set)."),
    ("b", "the ultimate bound, the paper's rule: b = b0 * 1.01^n, b0 = the largest e_i(k) over all runs and "
          "periods k >= 9, n the smallest count (>= 1) such that no one-period step with both ends above b "
          "rises. \"none\" when a run diverged (see Diverged) or when b would not be below 1, the size of the "
          "initial-condition set."),
    ("b (paper)", "b in the paper's Table 1 (BC: none), for the method of the row (also on a row of another "
                  "recipe, \"<method> (<recipe>)\")."),
    ("b (non-diverged runs)", "the same rule over the runs that did not diverge, with their number when that "
                              "is not all runs: how the rest behave when one diverged run makes b \"none\"."),
    ("t_T [periods]", "the first period from which every run stays below b (\"-\" without b)."),
    ("e0, gamma [1/period]", "the envelope e0 exp(-gamma k) fitted above the worst case M(k) = max_i e_i(k) "
                             "over k = 0..t_T (without b: up to the period with the smallest summed error), "
                             "minimising the sum over k of [ln(e0 exp(-gamma k)) - ln M(k)] / (k + 1) with "
                             "e0 >= 1 and gamma >= 0; gamma = 0 means the worst case does not decay over that range."),
    ("gamma [1/s]", "gamma times the flapping frequency."),
    ("‖f(0)‖", "the norm of the policy's 60 slopes [rad/s] at zero error, i.e. on the orbit itself "
               "(0: the policy leaves the orbit alone; COIL projects onto f(0) = 0)."),
    ("MSE", "the final fit's training error: the mean over pairs and outputs of (2 (y - t) / range_t)^2 "
            "(MATLAB's \"standard\" normalisation, range_t the output range of the data)."),
    ("N", "training pairs at the end (the data set plus the DAgger/DART labels)."),
    ("Diverged", "the share of runs that diverged: an error that is not finite or above the evaluator's "
                 "divergence threshold, at any period. The same rule counts diverged runs in the figures "
                 "and in the noise table."),
)

def _orthogonality_table(summary: Mapping[str, Any]) -> list[str]:
    """Markdown lines: the nominal trajectory's error at periods 1, 10, 100, ... per method."""
    methods = summary["methods"]
    periods = sorted({int(k) for s in methods.values() for k in s["nominal"]["error_at_period"]})
    head = "| method | " + " | ".join(f"period {k}" for k in periods) + " | largest | diverged in period |"
    lines = [head, "|" + "---|" * (len(periods) + 3)]
    for m, s in methods.items():
        n = s["nominal"]
        at = n["error_at_period"]
        cells = [_fmt(at.get(str(k)), ".2g") for k in periods]
        lines.append(f"| {m.upper()} | " + " | ".join(cells) + f" | {n['max_error']:.2g} | "
                     + ("-" if n["diverged_in_period"] is None else str(n["diverged_in_period"])) + " |")
    return lines


def _fmt(v: Any, spec: str = ".3g", none: str = "-") -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return none
    return format(v, spec)


def _kept_bound(m: Mapping[str, Any]) -> str:
    """``b`` over the runs that did not diverge, with their count when some did."""
    w = m.get("without_diverged")
    if not w:
        return "-"
    b = w.get("bound")
    text = "none" if b is None else f"{b:.4g}"
    return text if w.get("n_runs") == m.get("n_runs") else f"{text} ({runs_text(int(w['n_runs']))})"


def method_of_row(name: str) -> str:
    """The method of a report row: ``"COIL"`` for ``"COIL"`` and for ``"COIL (smooth-expert)"``."""
    return name.split(" (", 1)[0]


def comparison_table(methods: Mapping[str, Mapping[str, Any]], *, frequency: float | None = None,
                     paper_bounds: Mapping[str, float | None] = PAPER_BOUNDS) -> str:
    """The Markdown table of the comparison (columns :data:`TABLE_COLUMNS`, one row per method).

    Times are minutes; "-" marks a value that was not given; ``b`` is "none" when no bound exists
    (one diverged run suffices); "b (non-diverged runs)" is the same rule over the runs that did not
    diverge, with their number when that is not all of them."""
    rows = ["| " + " | ".join(TABLE_COLUMNS) + " |", "|" + "|".join("---" for _ in TABLE_COLUMNS) + "|"]
    for name, entry in methods.items():
        m = method_metrics(entry, frequency)
        ts = entry.get("time_s") or {}
        parts = [ts.get(k) for k in ("training", "expert", "rollout")]
        total = sum(p for p in parts if p is not None) if any(p is not None for p in parts) else None
        env = m.get("envelope") or {}
        has_errors = bool(m)
        b = m.get("bound") if has_errors else None
        pb = paper_bounds.get(method_of_row(name), "n/a") if paper_bounds else "n/a"
        data_s = ts.get("dataset_expert")
        cells = [
            name,
            *(_fmt(None if p is None else p / 60, ".2f") for p in parts),
            _fmt(None if total is None else total / 60, ".2f"),
            _fmt(None if data_s is None else data_s / 60, ".1f"),
            ("none" if b is None else f"{b:.4g}") if has_errors else "-",
            "-" if pb == "n/a" else ("none" if pb is None else f"{pb:g}"),
            _kept_bound(m) if has_errors else "-",
            _fmt(m.get("t_T_periods"), "d"),
            _fmt(env.get("e0"), ".3g"),
            _fmt(env.get("gamma_per_period"), ".3g"),
            _fmt(env.get("gamma_per_second"), ".3g"),
            _fmt(entry.get("f0_norm"), ".2e"),
            _fmt(entry.get("mse"), ".4g"),
            _fmt(entry.get("n_pairs"), "d"),
            share_text(m["divergence_fraction"]) if "divergence_fraction" in m else "-",
        ]  # fmt: skip
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"


def _jsonable(obj: Any) -> Any:
    from learn.evaluation.metrics import json_ready

    if isinstance(obj, dict):  # error matrices stay in their .npz files
        obj = {k: v for k, v in obj.items() if not isinstance(v, np.ndarray) or v.ndim < 2}
        return {str(k): _jsonable(v) for k, v in obj.items()}
    return json_ready(obj)


def write_report(
    out_dir: str | os.PathLike[str],
    *,
    methods: Mapping[str, Mapping[str, Any]],
    noise: Mapping[str, Mapping[str, float]] | None = None,
    trajectory: Any = None,
    trajectory_label: str = "COIL",
    trajectory_run: int | None = None,
    frequency: float | None = None,
    variant: str | None = None,
    notes: str = "",
    orthogonality: tuple[Mapping[str, Any], Mapping[str, Any]] | None = None,
    panel_columns: int | None = None,
    robustness: Mapping[str, Any] | None = None,
) -> dict[str, Path]:
    """Write the figures, ``report.md`` (table + figures + notes) and ``results.json`` to ``out_dir``.

    ``panel_columns``: panels per line of the performance figure (None: one line; the pipeline
    gives one line per recipe). ``orthogonality`` is ``(histories, summary)`` of
    :func:`fwuav_drake.orthogonality.compare_orthogonality`; ``robustness`` a result of
    :func:`learn.evaluation.robustness.run_robustness` (its table is added). Returns the paths written, keyed
    ``performance``, ``noise``, ``trajectory``, ``orthogonality``, ``report``, ``results`` (figures
    whose inputs were not given are skipped)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    full = {}
    for n, e in methods.items():  # an error matrix is reduced to its statistics once, here
        e = dict(e)
        if e.get("statistics") is None and e.get("errors") is not None:
            e["statistics"] = method_statistics(e)
        e.pop("errors", None)
        full[n] = dict(e, metrics=method_metrics(e, frequency))
    tag = f" ({variant} model)" if variant else ""
    paths: dict[str, Path] = {}
    if any(e.get("statistics") is not None for e in full.values()):
        paths["performance"] = plot_performance(full, out / "performance.png", frequency=frequency,
                                                title=f"Closed-loop errors{tag}", columns=panel_columns)  # fmt: skip
    if noise:
        paths["noise"] = plot_noise_boxes(noise, out / "noise_boxplot.png", title=f"Measurement noise test{tag}")
    if trajectory is not None:
        if frequency is None:
            raise ValueError("plotting a trajectory needs the flapping frequency")
        paths["trajectory"] = plot_closed_loop(trajectory, out / "closed_loop.png", period=1.0 / frequency,
                                               title=f"{trajectory_label} closed loop"
                                                     + (f", evaluation run {trajectory_run}" if trajectory_run is not None else "")
                                                     + tag)  # fmt: skip
    lines = [f"# Comparison of the imitation-learning methods{tag}", "", comparison_table(full, frequency=frequency), "",
             "Columns:", "", *(f"- **{c}**: {text}" for c, text in TABLE_LEGEND), ""]
    if "performance" in paths:
        lines += ["![performance](performance.png)", ""]
    if noise:
        lines += ["## Noise test", "", "| Method | min | q1 | median | q3 | max | max (non-diverged runs) | diverged runs |",
                  "|---|---|---|---|---|---|---|---|"]
        lines += [f"| {n} | " + " | ".join(_fmt(d.get(k), ".3g") for k in ("min", "q1", "median", "q3", "max", "max_non_diverged"))
                  + f" | {diverged_runs_text(d)} |" for n, d in noise.items()]  # fmt: skip
        lines += ["", "![noise](noise_boxplot.png)", ""]
    if "trajectory" in paths:
        lines += ["## Closed-loop trajectory", "", "![closed loop](closed_loop.png)", ""]
    if orthogonality is not None:
        hist, summ = orthogonality
        paths["orthogonality"] = plot_orthogonality(
            hist, out / "orthogonality.png", period=float(summ["period_s"]),
            title=f"Orthogonality error, open-loop hover{tag}, {summ['steps_per_period']} steps per period")  # fmt: skip
        lines += ["## Orthogonality error (CG4 against RK4)", "",
                  f"`||R^T R - I||_F` from the orbit's `X0`, open loop, {summ['periods_requested']} periods requested.", "",
                  *_orthogonality_table(summ), "", "![orthogonality](orthogonality.png)", ""]  # fmt: skip
    if robustness is not None:
        from learn.evaluation.robustness import robustness_table

        lines += ["## Robustness (disturbed plant, nominal controllers)", "", robustness_table(robustness), ""]
    if notes:
        lines += ["## Notes", "", notes.strip(), ""]
    paths["report"] = out / "report.md"
    atomic_write_text(paths["report"], "\n".join(lines))
    results = {"variant": variant, "frequency": frequency,
               "methods": {n: {k: v for k, v in e.items() if k != "statistics"} for n, e in full.items()},
               "noise": dict(noise or {}),
               "orthogonality": None if orthogonality is None else dict(orthogonality[1])}  # fmt: skip
    if robustness is not None:  # the key only when given: reports without one keep their bytes
        results["robustness"] = dict(robustness)
    paths["results"] = out / "results.json"
    atomic_write_text(paths["results"], json.dumps(_jsonable(results), indent=1))
    return paths


def build_report(out_dir: str | os.PathLike[str], **inputs: Any) -> dict[str, Path]:
    """The report from files: the keywords of :func:`learn.report_data.compile_report_data`
    (evaluation results per method, policy checkpoints, noise-test results, a closed-loop
    trajectory, orthogonality histories, a robustness result, row extras). The files are read into a
    :class:`learn.report_data.ReportData` first, so :func:`write_report_data` writes the same report
    from its saved folder."""
    return write_report_data(out_dir, compile_report_data(**inputs))


def write_report_data(out_dir: str | os.PathLike[str], data: Any) -> dict[str, Path]:
    """The report of a :class:`learn.report_data.ReportData` (figures, ``report.md``, ``results.json``)."""
    return write_report(out_dir, **data.write_kwargs())
