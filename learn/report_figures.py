"""The report's figures (matplotlib, Agg, PNG): :func:`plot_performance`, :func:`plot_noise_boxes`,
:func:`plot_closed_loop`, :func:`plot_orthogonality`, and the texts they share with the table
(:func:`method_metrics`, :func:`share_text`, :func:`runs_text`, :func:`diverged_runs_text`: one
divergence rule and one way of writing it). ``learn.report`` writes
them into a report; see its docstring for what each figure shows.
"""
from __future__ import annotations

import io
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from fwuav_drake.fileio import atomic_write_bytes
from learn.evaluation.metrics import MAX_DIVERGED_LINES

if TYPE_CHECKING:
    from fwuav_drake.orthogonality import OrthogonalityHistory

__all__ = ["plot_performance", "plot_noise_boxes", "plot_closed_loop", "plot_orthogonality", "method_metrics",
           "share_text", "runs_text", "diverged_runs_text", "method_statistics", "MAX_DIVERGED_LINES", "POSITION_LABELS",
           "ATTITUDE_LABELS", "DEVIATION_LABELS"]  # fmt: skip


#: Legend names of the plotted components: position and velocity in the inertial frame (e3 down),
#: attitude error about the body axes (b1 forward, b2 right, b3 down), and the six wing deviations
#: (``fwuav_drake.kinematics.DEVIATION_CHANNELS``: phi the flapping angle, theta the wing pitch,
#: psi the stroke-plane deviation; amplitude or offset; both wings alike or opposite).
POSITION_LABELS = ("x (forward)", "y (right)", "z (down)")
ATTITUDE_LABELS = ("roll (about b1)", "pitch (about b2)", "yaw (about b3)")
DEVIATION_LABELS = {
    "d_phi_m_sym": "flapping amplitude, both wings",
    "d_theta_0_sym": "pitch offset, both wings",
    "d_phi_m_asym": "flapping amplitude, left-right",
    "d_phi_0_sym": "flapping offset, both wings",
    "d_theta_0_asym": "pitch offset, left-right",
    "d_psi_m_asym": "deviation amplitude, left-right",
}

_COLOURS = ("tab:red", "tab:orange", "tab:green", "tab:blue", "tab:purple", "tab:brown", "tab:gray")


def _method_colour(name: str, names: list[str]) -> str:
    """One colour per method, whatever its recipe: ``"COIL (lead-head)"`` is drawn as ``"COIL"``
    (methods numbered in the order they first appear among ``names``)."""
    methods = list(dict.fromkeys(n.split(" (")[0] for n in names))
    return _COLOURS[methods.index(name.split(" (")[0]) % len(_COLOURS)]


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


def runs_text(n: int) -> str:
    """ "1 run", "17 runs"."""
    return f"{n} run" if n == 1 else f"{n} runs"


def share_text(fraction: float) -> str:
    """A share as "0.138 %", "0 %", "100 %" (3 significant digits), the same text everywhere."""
    return f"{100 * float(fraction):.3g} %"


def method_statistics(entry: Mapping[str, Any]) -> Any:
    """The :class:`learn.evaluation.metrics.ErrorStatistics` of a method entry: its ``statistics``, or
    those of its ``errors`` under its ``divergence_threshold`` (None: neither given)."""
    if entry.get("statistics") is not None:
        return entry["statistics"]
    if entry.get("errors") is None:
        return None
    from learn.evaluation.metrics import error_statistics

    return error_statistics(np.asarray(entry["errors"]), divergence_threshold=entry.get("divergence_threshold"))


def method_metrics(entry: Mapping[str, Any], frequency: float | None) -> dict[str, Any]:
    """The metrics of a method entry: its ``metrics``, else those of its statistics or errors."""
    if entry.get("metrics") is not None:
        return dict(entry["metrics"])
    stats = method_statistics(entry)
    if stats is None:
        return {}
    from learn.evaluation.metrics import summarise_statistics

    return summarise_statistics(stats, frequency=frequency)


def plot_performance(
    methods: Mapping[str, Mapping[str, Any]],
    path: str | os.PathLike[str],
    *,
    frequency: float | None = None,
    title: str | None = None,
    columns: int | None = None,
) -> Path:
    """The performance comparison: one panel per method (shared log axis; ``columns`` panels per
    line, None: all on one line) with the band of the runs
    that did not diverge, their median (bold) and worst case, ``b`` dashed and the fitted envelope
    dotted. Diverged runs are drawn one by one in grey up to their last finite error (at most
    ``MAX_DIVERGED_LINES``, evenly chosen) and marked by a red triangle at the top edge at the
    period they diverged; every panel title gives the diverged share. Without a bound, the bound
    over the non-diverged runs is drawn dash-dotted when it exists. Legends sit under the panels."""
    plt = _plt()
    from matplotlib.transforms import blended_transform_factory

    stats = {n: method_statistics(e) for n, e in methods.items()}
    names = [n for n in methods if stats[n] is not None]
    if not names:
        raise ValueError("plot_performance needs at least one method with an error matrix or its statistics")
    ncols = len(names) if columns is None else max(1, min(int(columns), len(names)))
    nrows = -(-len(names) // ncols)
    # several lines of panels: room under each line for its legends
    grid = {"gridspec_kw": {"hspace": 0.95}} if nrows > 1 else {}
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.6 * ncols, 3.4 + 5.0 * (nrows - 1)), sharey=True, squeeze=False,
                             **grid)
    for ax in axes.ravel()[len(names):]:
        ax.set_visible(False)
    for ax, name in zip(axes.ravel(), names):
        colour = _method_colour(name, names)
        st = stats[name]
        m = method_metrics(dict(methods[name], statistics=st), frequency)
        k = np.arange(st.periods + 1)
        kept = st.kept
        bad = np.flatnonzero(~kept)
        if bad.size:
            for j, row in enumerate(st.shown_errors):
                ax.plot(k, np.where(np.isfinite(row), row, np.nan), color="0.6", lw=0.4, alpha=0.6,
                        label=f"diverged ({runs_text(bad.size)}), to the last finite error" if j == 0 else None)
            at = np.unique(st.diverged_at[bad])
            top = blended_transform_factory(ax.transData, ax.transAxes)
            ax.plot(at, np.full(at.size, 0.97), transform=top, ls="none", marker="v", ms=5, color="tab:red",
                    clip_on=False, label="where runs diverged (top edge)")
            # in the panel's top-right corner, under the markers: next to them it ran into the next panel
            ax.text(0.98, 0.9, f"{bad.size} diverged", transform=ax.transAxes, fontsize=7, color="tab:red", ha="right",
                    va="top", bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.8, "pad": 1.0})
        if kept.any():
            lo, hi, med = st.kept_min, st.kept_max, st.kept_median
            label = "all runs: min to max" if kept.all() else "runs that did not diverge: min to max"
            ax.fill_between(k, lo, hi, color=colour, alpha=0.18, lw=0, label=label)
            ax.plot(k, med, color=colour, lw=2.0, label="median")
            ax.plot(k, hi, color="k", lw=0.7, label="worst case" if kept.all() else "worst case (non-diverged)")
        b = m.get("bound")
        b_kept = (m.get("without_diverged") or {}).get("bound")
        if b is not None:
            ax.axhline(b, color=colour, ls="--", lw=1.2, label=f"b = {b:.3g}")
        elif b_kept is not None:
            ax.axhline(b_kept, color=colour, ls="-.", lw=1.2, label=f"b, non-diverged = {b_kept:.3g}")
        env = m.get("envelope") or {}
        if env.get("gamma_per_period") is not None and env.get("e0") is not None:
            kk = np.arange(0, int(env["fit_periods"]) + 1)
            g = float(env["gamma_per_period"])
            label = (f"envelope {env['e0']:.3g} exp(-{g:.3g} k)" if g > 0
                     else f"envelope {env['e0']:.3g}: no decay (gamma = 0)")
            ax.plot(kk, env["e0"] * np.exp(-g * kk), color="k", ls=":", lw=1.2, label=label)
        div = m.get("divergence_fraction", float(np.mean(~kept)))
        ax.set_yscale("log")
        # a recipe's row name is long: the share on its own line, or neighbouring titles collide
        sep = "\n" if "(" in name else "  "
        ax.set_title(f"{name}{sep}(diverged {share_text(div)})", fontsize=10)
        ax.set_xlabel("flapping periods k")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2), frameon=False)
    for row in axes:
        row[0].set_ylabel(r"$\|X(kT) - X_d\|_W$")
    if title:
        two_lines = any("(" in n for n in names[:ncols])  # the top titles take a second line (see above)
        top = max(ax.get_position().y1 for ax in axes[0])  # just above the top panels' titles, any row count
        fig.suptitle(title, fontsize=11, y=top + (0.62 if two_lines else 0.42) / fig.get_figheight(), va="bottom")
    return _save(fig, path)


def _diverged(d: Mapping[str, Any]) -> bool:
    return bool(d.get("diverged_runs", 0) or d.get("nonfinite_fraction", 0.0) > 0)


def diverged_runs_text(d: Mapping[str, Any], *, compact: bool = False) -> str:
    """The runs with a non-finite error in the noise window as "k of N (p %)" ("k runs" when
    ``compact``); the fraction of entries for distributions without the run counts."""
    if "diverged_runs" not in d:
        nf = float(d.get("nonfinite_fraction", 0.0))
        return f"{100 * nf:.2g} % of entries"
    k, n = int(d["diverged_runs"]), int(d["n_runs"])
    if compact:
        return runs_text(k)
    return f"{k} of {n} ({share_text(k / n)})" if k else f"0 of {n}"


def _box_label(name: str, width: int = 15) -> str:
    """A box's label: the recipe of ``"COIL (smooth-expert)"`` on its own line, a longer one broken
    after its hyphens into lines of at most ``width`` characters, so neighbouring labels never overlap."""
    method, sep, recipe = name.partition(" (")
    if not sep:
        return name
    lines, line = [], ""
    for part in f"({recipe}".replace("-", "-\0").split("\0"):
        if line and len(line) + len(part) > width:
            lines.append(line)
            line = ""
        line += part
    return "\n".join([method, *lines, line])


def plot_noise_boxes(distributions: Mapping[str, Mapping[str, float]], path: str | os.PathLike[str], *,
                     title: str | None = None) -> Path:
    """Box plot of the noise test from summary statistics (``min, q1, median, q3, max`` per method,
    as returned by :func:`learn.evaluation.error_distribution`); whiskers are min and max. With
    diverged runs the upper whisker ends at the largest error of the other runs, a red triangle at
    the top edge of the axes marks that the max is infinite, with the number of diverged runs next
    to it (and in the label); infinite quartiles are drawn at ten times the largest finite statistic."""
    plt = _plt()
    from matplotlib.transforms import blended_transform_factory

    if not distributions:
        raise ValueError("plot_noise_boxes needs at least one method")
    stats, infinite_max, counts = [], [], []
    for name, d in distributions.items():
        vals = [d["min"], d["q1"], d["median"], d["q3"], d["max"]]
        finite = [v for v in vals if np.isfinite(v)]
        cap = max(finite) if finite else 1.0
        lo, q1, med, q3, hi = (v if np.isfinite(v) else 10 * cap for v in vals)  # diverged quartiles: off the top
        if not np.isfinite(d["max"]) and np.isfinite(d.get("max_non_diverged", np.nan)):
            hi = max(d["max_non_diverged"], q3)  # whisker: the runs that did not diverge; the others are marked
        infinite_max.append(not np.isfinite(d["max"]))
        counts.append(diverged_runs_text(d, compact=True))
        shown = _box_label(name)
        label = f"{shown}\n({diverged_runs_text(d, compact=True)}\ndiverged)" if _diverged(d) else shown
        stats.append({"label": label, "whislo": lo, "q1": q1, "med": med, "q3": q3, "whishi": hi, "fliers": []})
    fig, ax = plt.subplots(figsize=(1.4 * len(stats) + 2.0, 3.4))
    ax.bxp(stats, showfliers=False)
    ax.set_yscale("log")
    lo_y, hi_y = ax.get_ylim()
    ax.set_ylim(lo_y, hi_y * 4)  # room between the whiskers and the markers of infinite errors
    top = blended_transform_factory(ax.transData, ax.transAxes)
    marked = [i for i, inf in enumerate(infinite_max) if inf]
    for j, i in enumerate(marked):  # diverged runs: at the top edge, never at a finite-looking height
        ax.plot([i + 1], [0.96], transform=top, marker="^", color="tab:red", ls="none", clip_on=False,
                label="diverged runs (error inf), at the top edge" if j == 0 else None)
        ax.annotate(counts[i], (i + 1, 0.96), xycoords=top, xytext=(6, 0), textcoords="offset points",
                    fontsize=7, color="tab:red", va="center")
    if marked:
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.28), fontsize=7, frameon=False)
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


def _transient_periods(period_errors: np.ndarray | None, periods: float, *, fraction: float = 0.05) -> float:
    """Periods to show so the transient fills the time axis: up to one period after the error at a
    period start first falls below ``fraction`` of its initial value (at least 2 periods); all
    ``periods`` when it never does or is unknown."""
    if period_errors is None or len(period_errors) < 2 or not np.isfinite(period_errors[0]) or period_errors[0] <= 0:
        return float(periods)
    below = np.flatnonzero(np.asarray(period_errors)[1:] <= fraction * period_errors[0])
    if below.size == 0:
        return float(periods)
    return float(min(periods, max(2, below[0] + 2)))


#: The closed-loop figure's state panels end at the first period start whose weighted error exceeds
#: this (ten times the evaluation set's size): past it a diverging run's values (1e9 mm and more)
#: would flatten everything before them.
READABLE_ERROR = 10.0


def plot_closed_loop(traj: Any, path: str | os.PathLike[str], *, period: float,
                     channel_names: tuple[str, ...] | None = None, title: str | None = None) -> Path:
    """One closed-loop run (a :class:`learn.evaluation.ClosedLoopTrajectory`): with
    ``traj.period_errors``, the weighted error at every period start on a log axis over the whole
    run (the transient window shaded); then position [mm], velocity [mm/s] and attitude [deg]
    errors against the orbit at the same phase, and the six wing deviations [deg], over the
    transient (:func:`_transient_periods`; for a diverging run up to the first period start above
    :data:`READABLE_ERROR`). The title states the initial perturbation."""
    plt = _plt()
    if channel_names is None:
        channel_names = ("d_phi_m_sym", "d_theta_0_sym", "d_phi_m_asym", "d_phi_0_sym", "d_theta_0_asym", "d_psi_m_asym")
    t = np.asarray(traj.t) / period
    e = np.asarray(traj.tracking_error)
    pe = getattr(traj, "period_errors", None)
    pe = None if pe is None else np.asarray(pe, dtype=float)
    shown = _transient_periods(pe, float(t[-1]))
    if pe is not None:  # a diverging run: the state panels stop before its values flatten the rest
        big = np.flatnonzero(~(pe <= READABLE_ERROR))
        if big.size and big[0] >= 1:
            shown = min(shown, float(big[0]))
    window = t <= shown + 1e-9
    panels = ((e[:, 0:3] * 1e3, "position\nerror [mm]", POSITION_LABELS),
              (e[:, 6:9] * 1e3, "velocity\nerror [mm/s]", POSITION_LABELS),
              (np.degrees(e[:, 3:6]), "attitude\nerror [deg]", ATTITUDE_LABELS),
              (np.degrees(np.asarray(traj.delta)), "wing\ndeviation [deg]",
               tuple(DEVIATION_LABELS.get(c, c) for c in channel_names)))  # fmt: skip
    n = len(panels) + (pe is not None)
    fig, axes = plt.subplots(n, 1, figsize=(9.0, 1.9 * n + 0.8), squeeze=False)
    axes = axes[:, 0]
    if pe is not None:
        ax = axes[0]
        k = np.arange(len(pe))
        ax.semilogy(k, np.where(np.isfinite(pe), pe, np.nan), "o-", color="k", ms=3, lw=0.8,
                    label=r"$\|X(kT) - X_d\|_W$")
        ax.axvspan(0, shown, color="0.88", lw=0, label=f"shown below: periods 0-{shown:g}")
        ax.set_xlim(0, t[-1])
        ax.set_xlabel("time [flapping periods]", fontsize=8)
        ax.set_ylabel("weighted\nerror", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)
    for ax, (y, label, names) in zip(axes[n - len(panels):], panels):
        for j in range(y.shape[1]):
            ax.plot(t[window], y[window, j], lw=0.9, label=names[j])
        ax.set_xlim(0, shown)
        ax.set_ylabel(label, fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)
    for ax in axes[n - len(panels):-1]:
        ax.tick_params(labelbottom=False)
    axes[-1].set_xlabel("time [flapping periods]")
    lines = [title] if title else []
    if pe is not None and np.isfinite(pe[0]):
        e0 = e[0]
        lines.append(f"initial perturbation ||X(0) - X_d||_W = {pe[0]:.3g}: position {1e3 * np.linalg.norm(e0[0:3]):.3g} mm, "
                     f"attitude {np.degrees(np.linalg.norm(e0[3:6])):.3g} deg, velocity {1e3 * np.linalg.norm(e0[6:9]):.3g} mm/s, "
                     f"angular velocity {np.degrees(np.linalg.norm(e0[9:12])):.3g} deg/s")  # fmt: skip
    if lines:
        axes[0].set_title("\n".join(lines), fontsize=9)
    fig.tight_layout()
    return _save(fig, path)
