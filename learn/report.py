"""The comparison report: figures (matplotlib, Agg, PNG) and the Markdown table in the layout of the
paper's Table 1.

* :func:`plot_performance`: per method, the errors ``||X(kT) - X_d||_W`` on a log scale: the
  min-max band, median and worst case of the runs that did not diverge, the diverged runs one by
  one in grey (at most ``MAX_DIVERGED_LINES``), the ultimate bound ``b`` dashed (without a bound,
  the bound over the non-diverged runs dash-dotted) and the fitted envelope ``e0 exp(-gamma k)`` dotted.
* :func:`plot_noise_boxes`: the noise test's box plot (min, quartiles, max per method).
* :func:`plot_closed_loop`: one closed-loop run: position, velocity and attitude errors and the six
  wing-deviation channels.
* :func:`plot_orthogonality`: ``||R^T R - I||_F`` of CG4 and RK4 against time (the paper's
  orthogonality figure).
* :func:`comparison_table`: the Markdown table (time split into training / expert / roll-out; ``b``;
  ``b`` over the non-diverged runs; ``t_T``; decay ``e0``, ``gamma``; ``||f(0)||``; MSE; N; diverged fraction).
* :func:`write_report`: all of the above into a folder, with ``report.md`` and ``results.json``.
* :func:`build_report`: the same from files (evaluation results, policy checkpoints, noise results,
  orthogonality histories); ``fwuav evaluate report`` on the command line.

Inputs are plain dicts and arrays so the writer does not depend on how the results were produced.
A method entry (``methods[name]``) may hold:

``errors`` (runs, periods+1) array; ``divergence_threshold`` (entries above it count as diverged;
the evaluation's setting); ``metrics`` (the dict of :func:`learn.evaluation.summarise_errors`,
computed from ``errors`` when absent); ``time_s`` = ``{"training", "expert", "rollout"}`` [s];
``f0_norm``; ``mse``; ``n_pairs``.
"""
from __future__ import annotations

import io
import json
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from fwuav_drake.fileio import atomic_write_bytes, atomic_write_text

if TYPE_CHECKING:
    from fwuav_drake.orthogonality import OrthogonalityHistory

__all__ = ["plot_performance", "plot_noise_boxes", "plot_closed_loop", "plot_orthogonality", "comparison_table", "write_report",
           "build_report", "method_entry_from_policy", "PAPER_BOUNDS", "TABLE_COLUMNS"]  # fmt: skip

#: Ultimate bounds reported in the paper (BC: no bound).
PAPER_BOUNDS: dict[str, float | None] = {"BC": None, "DAgger": 0.0204, "DART": 0.0076, "COIL": 0.0074}

TABLE_COLUMNS = ("Method", "Training [min]", "Expert [min]", "Roll-out [min]", "Total [min]", "b", "b (paper)",
                 "b (non-diverged runs)", "t_T [periods]", "e0", "gamma [1/period]", "gamma [1/s]", "‖f(0)‖", "MSE", "N", "Diverged")  # fmt: skip

#: Diverged runs drawn one by one in the performance figure (evenly chosen when there are more).
MAX_DIVERGED_LINES = 200

_COLOURS = ("tab:red", "tab:orange", "tab:green", "tab:blue", "tab:purple", "tab:brown", "tab:gray")


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: str | os.PathLike[str]) -> Path:
    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    finally:
        _plt().close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def _metrics(entry: Mapping[str, Any], frequency: float | None) -> dict[str, Any]:
    if entry.get("metrics") is not None:
        return dict(entry["metrics"])
    if entry.get("errors") is None:
        return {}
    from learn.evaluation import summarise_errors

    return summarise_errors(np.asarray(entry["errors"]), frequency=frequency,
                            divergence_threshold=entry.get("divergence_threshold"))  # fmt: skip


def plot_performance(
    methods: Mapping[str, Mapping[str, Any]],
    path: str | os.PathLike[str],
    *,
    frequency: float | None = None,
    title: str | None = None,
) -> Path:
    """The performance comparison: one panel per method (shared log axis) with the band of the runs
    that did not diverge, their median and worst case, ``b`` dashed and the fitted envelope dotted.
    Diverged runs are drawn one by one in grey up to their last finite error (at most
    ``MAX_DIVERGED_LINES``, evenly chosen); the panel title gives the diverged fraction. Without a
    bound, the bound over the non-diverged runs is drawn dash-dotted when it exists."""
    plt = _plt()
    names = [n for n in methods if methods[n].get("errors") is not None]
    if not names:
        raise ValueError("plot_performance needs at least one method with an error matrix")
    fig, axes = plt.subplots(1, len(names), figsize=(3.6 * len(names), 3.4), sharey=True, squeeze=False)
    for ax, name, colour in zip(axes[0], names, _COLOURS * 3):
        from learn.evaluation.metrics import mark_diverged

        E = mark_diverged(methods[name]["errors"], methods[name].get("divergence_threshold"))
        m = _metrics(methods[name], frequency)
        k = np.arange(E.shape[1])
        kept = np.all(np.isfinite(E), axis=1)
        bad = np.flatnonzero(~kept)
        if bad.size:
            shown = bad[np.unique(np.linspace(0, bad.size - 1, min(bad.size, MAX_DIVERGED_LINES)).round().astype(int))]
            for j, i in enumerate(shown):
                ax.plot(k, np.where(np.isfinite(E[i]), E[i], np.nan), color="0.45", lw=0.4, alpha=0.6,
                        label=f"diverged runs ({bad.size})" if j == 0 else None)  # fmt: skip
        if kept.any():
            with np.errstate(all="ignore"), _quiet():
                lo, hi, med = E[kept].min(0), E[kept].max(0), np.median(E[kept], 0)
            label = "all runs" if kept.all() else "runs that did not diverge"
            ax.fill_between(k, lo, hi, color=colour, alpha=0.25, lw=0, label=label)
            ax.plot(k, med, color=colour, lw=1.0, label="median")
            ax.plot(k, hi, color="k", lw=0.8, label="worst case" if kept.all() else "worst case (non-diverged)")
        b = m.get("bound")
        b_kept = (m.get("without_diverged") or {}).get("bound")
        if b is not None:
            ax.axhline(b, color=colour, ls="--", lw=1.2, label=f"b = {b:.3g}")
        elif b_kept is not None:
            ax.axhline(b_kept, color=colour, ls="-.", lw=1.2, label=f"b, non-diverged = {b_kept:.3g}")
        env = m.get("envelope") or {}
        if env.get("gamma_per_period") is not None and env.get("e0") is not None:
            kk = np.arange(0, int(env["fit_periods"]) + 1)
            ax.plot(kk, env["e0"] * np.exp(-env["gamma_per_period"] * kk), color="k", ls=":", lw=1.2,
                    label=f"{env['e0']:.2f} exp(-{env['gamma_per_period']:.3g} k)")
        div = m.get("divergence_fraction", float(np.mean(~np.all(np.isfinite(E), axis=1))))
        ax.set_yscale("log")
        ax.set_title(f"{name}" + (f"  (diverged {100 * div:.1f}%)" if div else ""), fontsize=10)
        ax.set_xlabel("flapping periods k")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    axes[0][0].set_ylabel(r"$\|X(kT) - X_d\|_W$")
    if title:
        fig.suptitle(title, fontsize=11)
    return _save(fig, path)


class _quiet:
    def __enter__(self):
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc):
        self._w.__exit__(*exc)


def _diverged(d: Mapping[str, Any]) -> bool:
    return bool(d.get("diverged_runs", 0) or d.get("nonfinite_fraction", 0.0) > 0)


def _diverged_runs(d: Mapping[str, Any], *, compact: bool = False) -> str:
    """The runs with a non-finite error in the noise window as "k of N (p %)" ("k runs" when
    ``compact``); the fraction of entries for distributions without the run counts."""
    if "diverged_runs" not in d:
        nf = float(d.get("nonfinite_fraction", 0.0))
        return f"{100 * nf:.2g} % of entries"
    k, n = int(d["diverged_runs"]), int(d["n_runs"])
    if compact:
        return f"{k} runs"
    return f"{k} of {n} ({100 * k / n:.3g} %)" if k else f"0 of {n}"  # .3g: 100 %, not 1e+02


def plot_noise_boxes(distributions: Mapping[str, Mapping[str, float]], path: str | os.PathLike[str], *,
                     title: str | None = None) -> Path:
    """Box plot of the noise test from summary statistics (``min, q1, median, q3, max`` per method,
    as returned by :func:`learn.evaluation.error_distribution`); whiskers are min and max. With
    diverged runs the upper whisker ends at the largest error of the other runs, a red triangle above it marks
    the infinite max, and the label says how many runs diverged; infinite quartiles are drawn at
    ten times the largest finite statistic."""
    plt = _plt()
    if not distributions:
        raise ValueError("plot_noise_boxes needs at least one method")
    stats, infinite_max = [], []
    for name, d in distributions.items():
        vals = [d["min"], d["q1"], d["median"], d["q3"], d["max"]]
        finite = [v for v in vals if np.isfinite(v)]
        cap = max(finite) if finite else 1.0
        lo, q1, med, q3, hi = (v if np.isfinite(v) else 10 * cap for v in vals)  # diverged quartiles: off the top
        if not np.isfinite(d["max"]) and np.isfinite(d.get("max_non_diverged", np.nan)):
            hi = max(d["max_non_diverged"], q3)  # whisker: the runs that did not diverge; the others are marked
        infinite_max.append(not np.isfinite(d["max"]))
        label = f"{name}\n({_diverged_runs(d, compact=True)}\ndiverged)" if _diverged(d) else name
        stats.append({"label": label, "whislo": lo, "q1": q1, "med": med, "q3": q3, "whishi": hi, "fliers": []})
    fig, ax = plt.subplots(figsize=(1.4 * len(stats) + 2.0, 3.4))
    ax.bxp(stats, showfliers=False)
    ax.set_yscale("log")
    marked = [i for i, inf in enumerate(infinite_max) if inf]
    for j, i in enumerate(marked):  # diverged runs: a marker above the whisker, not a finite-looking end
        ax.plot([i + 1], [3 * stats[i]["whishi"]], marker="^", color="tab:red", ls="none",
                label="diverged runs (error inf)" if j == 0 else None)
    if marked:
        ax.legend(loc="lower left", fontsize=7)
    ax.set_ylabel(r"$\|X(kT) - X_d\|_W$, $k \geq 10$")
    ax.grid(True, axis="y", which="both", alpha=0.3)
    ax.set_title(title or "measurement noise 1e-3 on the policy input", fontsize=10)
    return _save(fig, path)


def plot_orthogonality(histories: Mapping[str, "OrthogonalityHistory"], path: str | os.PathLike[str], *, period: float,
                       title: str = "Orthogonality error") -> Path:
    """``||R^T R - I||_F`` against time on a log axis, CG4 and RK4 (the paper's orthogonality
    figure), flapping periods on the top axis; ``histories`` from
    :func:`fwuav_drake.orthogonality.compare_orthogonality`. The first trajectory is drawn bold;
    a trajectory that diverged is marked with the period."""
    plt = _plt()
    colours = {"cg4": "tab:blue", "rk4": "tab:red"}
    labels = {"cg4": "Crouch-Grossman CG4 (on SO(3))", "rk4": "RK4 on the 18-vector"}
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    for m, h in histories.items():
        for b in range(h.error.shape[0]):
            e = h.error[b]
            keep = np.isfinite(e) & (e > 0)  # log axis: the exact zeros of an orthogonal X0 are not drawn
            ax.semilogy(h.t[keep], e[keep], color=colours.get(m, "tab:gray"), lw=1.6 if b == 0 else 0.6,
                        alpha=1.0 if b == 0 else 0.5, label=labels.get(m, m) if b == 0 else None)  # fmt: skip
        if h.diverged_in_period[0] is not None:
            t_div = h.diverged_in_period[0] * period
            ax.axvline(t_div, color=colours.get(m, "tab:gray"), ls="--", lw=0.8)
            ax.annotate(f"{m.upper()}: state non-finite in period {h.diverged_in_period[0]} ",
                        (t_div, 0.62 if m == "cg4" else 0.38), xycoords=("data", "axes fraction"),
                        color=colours.get(m, "tab:gray"), fontsize=8, ha="right", va="center")  # fmt: skip
    ax.set_xlabel("time [s]")
    ax.set_ylabel(r"$\|R^T R - I\|_F$")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower right", fontsize=9)
    top = ax.secondary_xaxis("top", functions=(lambda t: t / period, lambda k: k * period))
    top.set_xlabel("flapping periods")
    fig.tight_layout()
    return _save(fig, path)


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


def plot_closed_loop(traj: Any, path: str | os.PathLike[str], *, period: float,
                     channel_names: tuple[str, ...] | None = None, title: str | None = None) -> Path:
    """One closed-loop run (a :class:`learn.evaluation.ClosedLoopTrajectory`): position [mm],
    velocity [mm/s] and attitude [deg] errors against the orbit, and the six deviations [deg]."""
    plt = _plt()
    if channel_names is None:
        channel_names = ("d_phi_m_sym", "d_theta_0_sym", "d_phi_m_asym", "d_phi_0_sym", "d_theta_0_asym", "d_psi_m_asym")
    t = np.asarray(traj.t) / period
    e = np.asarray(traj.tracking_error)
    fig, axes = plt.subplots(4, 1, figsize=(7.0, 8.0), sharex=True)
    panels = ((e[:, 0:3] * 1e3, "position error [mm]", ("x", "y", "z")),
              (e[:, 6:9] * 1e3, "velocity error [mm/s]", ("x", "y", "z")),
              (np.degrees(e[:, 3:6]), "attitude error [deg]", ("1", "2", "3")),
              (np.degrees(np.asarray(traj.delta)), "wing deviation [deg]", channel_names))  # fmt: skip
    for ax, (y, label, names) in zip(axes, panels):
        for j in range(y.shape[1]):
            ax.plot(t, y[:, j], lw=0.8, label=names[j])
        ax.set_ylabel(label, fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=6 if y.shape[1] > 3 else 7, ncol=3, loc="upper right", framealpha=0.7)
    axes[-1].set_xlabel("time [flapping periods]")
    if title:
        axes[0].set_title(title, fontsize=10)
    return _save(fig, path)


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
    return text if w.get("n_runs") == m.get("n_runs") else f"{text} ({w['n_runs']} runs)"


def comparison_table(methods: Mapping[str, Mapping[str, Any]], *, frequency: float | None = None,
                     paper_bounds: Mapping[str, float | None] = PAPER_BOUNDS) -> str:
    """The Markdown table of the comparison (columns :data:`TABLE_COLUMNS`, one row per method).

    Times are minutes; "-" marks a value that was not given; ``b`` is "none" when no bound exists
    (one diverged run suffices); "b (non-diverged runs)" is the same rule over the runs that did not
    diverge, with their number when that is not all of them."""
    rows = ["| " + " | ".join(TABLE_COLUMNS) + " |", "|" + "|".join("---" for _ in TABLE_COLUMNS) + "|"]
    for name, entry in methods.items():
        m = _metrics(entry, frequency)
        ts = entry.get("time_s") or {}
        parts = [ts.get(k) for k in ("training", "expert", "rollout")]
        total = sum(p for p in parts if p is not None) if any(p is not None for p in parts) else None
        env = m.get("envelope") or {}
        has_errors = bool(m)
        b = m.get("bound") if has_errors else None
        pb = paper_bounds.get(name, "n/a") if paper_bounds else "n/a"
        cells = [
            name,
            *(_fmt(None if p is None else p / 60, ".2f") for p in parts),
            _fmt(None if total is None else total / 60, ".2f"),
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
            _fmt(None if "divergence_fraction" not in m else 100 * m["divergence_fraction"], ".1f") + ("%" if "divergence_fraction" in m else ""),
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
    frequency: float | None = None,
    variant: str | None = None,
    notes: str = "",
    orthogonality: tuple[Mapping[str, Any], Mapping[str, Any]] | None = None,
) -> dict[str, Path]:
    """Write the figures, ``report.md`` (table + figures + notes) and ``results.json`` to ``out_dir``.

    ``orthogonality`` is ``(histories, summary)`` of
    :func:`fwuav_drake.orthogonality.compare_orthogonality`. Returns the paths written, keyed
    ``performance``, ``noise``, ``trajectory``, ``orthogonality``, ``report``, ``results`` (figures
    whose inputs were not given are skipped)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    full = {n: dict(e, metrics=_metrics(e, frequency)) for n, e in methods.items()}
    tag = f" ({variant} model)" if variant else ""
    paths: dict[str, Path] = {}
    if any(e.get("errors") is not None for e in full.values()):
        paths["performance"] = plot_performance(full, out / "performance.png", frequency=frequency,
                                                title=f"Closed-loop errors{tag}")  # fmt: skip
    if noise:
        paths["noise"] = plot_noise_boxes(noise, out / "noise_boxplot.png", title=f"Measurement noise test{tag}")
    if trajectory is not None:
        if frequency is None:
            raise ValueError("plotting a trajectory needs the flapping frequency")
        paths["trajectory"] = plot_closed_loop(trajectory, out / "closed_loop.png", period=1.0 / frequency,
                                               title=f"{trajectory_label} closed loop{tag}")  # fmt: skip
    lines = [f"# Comparison of the imitation-learning methods{tag}", "", comparison_table(full, frequency=frequency), ""]
    if "performance" in paths:
        lines += ["![performance](performance.png)", ""]
    if noise:
        lines += ["## Noise test", "", "| Method | min | q1 | median | q3 | max | max (non-diverged runs) | diverged runs |",
                  "|---|---|---|---|---|---|---|---|"]
        lines += [f"| {n} | " + " | ".join(_fmt(d.get(k), ".3g") for k in ("min", "q1", "median", "q3", "max", "max_non_diverged"))
                  + f" | {_diverged_runs(d)} |" for n, d in noise.items()]  # fmt: skip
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
    if notes:
        lines += ["## Notes", "", notes.strip(), ""]
    paths["report"] = out / "report.md"
    atomic_write_text(paths["report"], "\n".join(lines))
    results = {"variant": variant, "frequency": frequency,
               "methods": {n: {k: v for k, v in e.items() if k != "errors"} for n, e in full.items()},
               "noise": dict(noise or {}),
               "orthogonality": None if orthogonality is None else dict(orthogonality[1])}  # fmt: skip
    paths["results"] = out / "results.json"
    atomic_write_text(paths["results"], json.dumps(_jsonable(results), indent=1))
    return paths


def method_entry_from_policy(metadata: Mapping[str, Any]) -> dict[str, Any]:
    """Table inputs from a policy checkpoint's metadata (``learn.checkpoints.read_policy_metadata``):
    ``time_s`` (expert = ``wall_expert_s``, roll-out = ``wall_rollout_s``, training = the sum of
    the other phase times: fits, Fisher matrix, projection, covariance), and the final record's
    ``f0_norm``, ``train_mse`` (as ``mse``) and ``n_pairs``.

    Training is summed from the phases, not taken as the total wall time minus the other two: a
    run resumed in another process has a total that does not cover its earlier iterations (before
    the progress file recorded them), and the difference went negative."""
    hist = metadata.get("history") or {}
    totals = hist.get("totals") or {}
    records = hist.get("records") or [{}]
    final = records[-1] if records else {}
    expert = totals.get("wall_expert_s")
    rollout = totals.get("wall_rollout_s")
    phases = [v for k, v in totals.items() if k.startswith("wall_") and k not in ("wall_s", "wall_expert_s", "wall_rollout_s")]
    training = float(sum(phases)) if phases else None
    return {"time_s": {"training": training, "expert": expert, "rollout": rollout},
            "f0_norm": final.get("f0_norm"), "mse": final.get("train_mse"), "n_pairs": final.get("n_pairs"),
            "algorithm": metadata.get("algorithm")}  # fmt: skip


def build_report(
    out_dir: str | os.PathLike[str],
    *,
    evaluations: Mapping[str, str | os.PathLike[str]],
    policies: Mapping[str, str | os.PathLike[str]] | None = None,
    noise: Mapping[str, str | os.PathLike[str]] | None = None,
    trajectory: tuple[str, int] | None = None,
    orbit: Any = None,
    noise_start_period: int = 10,
    orthogonality: str | os.PathLike[str] | None = None,
) -> dict[str, Path]:
    """The report from files: evaluation results (``fwuav evaluate policy`` outputs) per method,
    optional policy checkpoints (times, ``||f(0)||``, MSE, N) and noise-test results, and
    optionally one closed-loop trajectory ``(method, run_index)`` of that method's policy from the
    evaluation set's run ``run_index`` (needs ``policies[method]`` and ``orbit``), and the
    orthogonality histories written by :func:`fwuav_drake.orthogonality.save_histories`."""
    from learn.evaluation import (ClosedLoopConfig, EvaluationResult, error_distribution,
                                  evaluation_initial_conditions, simulate_closed_loop)  # fmt: skip

    methods: dict[str, dict[str, Any]] = {}
    frequency = variant = None
    for name, path in evaluations.items():
        res = EvaluationResult.load(path)
        frequency = res.metadata.get("orbit", {}).get("frequency", frequency)
        variant = res.metadata.get("variant", variant)
        methods[name] = {"errors": res.errors,
                         "divergence_threshold": res.metadata.get("config", {}).get("divergence_threshold")}
    loaded: dict[str, Any] = {}
    for name, path in (policies or {}).items():
        from learn.checkpoints import load_policy, read_policy_metadata

        methods.setdefault(name, {}).update(method_entry_from_policy(read_policy_metadata(path)))
        if trajectory is not None and trajectory[0] == name:
            loaded[name] = load_policy(path, orbit=orbit)
    dists = {}
    for name, p in (noise or {}).items():
        E = EvaluationResult.load(p).errors
        dists[name] = error_distribution(E, start_period=min(noise_start_period, E.shape[1] - 1))
    traj = None
    if trajectory is not None:
        name, run = trajectory
        if name not in loaded or orbit is None:
            raise ValueError(f"the trajectory of {name!r} needs its policy checkpoint and the orbit")
        X0 = evaluation_initial_conditions(orbit).X0[int(run)]
        traj = simulate_closed_loop(loaded[name], orbit, X0, ClosedLoopConfig(periods=20))
        frequency = frequency or orbit.frequency
    orth = None
    if orthogonality is not None:
        from fwuav_drake.orthogonality import load_histories, summarise_histories

        hist, grid = load_histories(orthogonality)
        orth = (hist, summarise_histories(hist, period=grid["period_s"], steps_per_period=grid["steps_per_period"],
                                          samples_per_period=grid["samples_per_period"], periods=grid["periods"]))
    return write_report(out_dir, methods=methods, noise=dists or None, trajectory=traj,
                        trajectory_label=trajectory[0] if trajectory else "COIL", frequency=frequency,
                        variant=variant, orthogonality=orth)  # fmt: skip
