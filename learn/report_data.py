"""The report's inputs as compact, committable files, from which ``learn.report.write_report``
rebuilds the report byte for byte (``fwuav report --results DIR``; ``docs/evaluation.md``,
"Report data").

An evaluation result holds the whole error matrix (12291 x 201 float64, about 20 MB per method);
the report needs only its :class:`~learn.evaluation.metrics.ErrorStatistics` (per-run initial and
final errors and divergence period, per-period curves, the bound rule's three curves and the
diverged runs the figure draws), the noise test's distribution, the policy's table entries, the
closed-loop figure's trajectory and the orthogonality histories. They are written to a folder
``report_data/``::

    report_data.json      rows in the table's order and their entries (times, ||f(0)||, MSE, N, recipe),
                          variant, frequency, the figures' settings, and the producer's ``extra`` (the pipeline's
                          section inputs)
    <row>.npz             per row: its ErrorStatistics and/or its noise distribution (compressed)
    trajectory.npz        t, tracking_error, delta, period_errors of the closed-loop figure's run
    orthogonality.npz     the orthogonality histories (``fwuav_drake.orthogonality.save_histories``)
    robustness.json       the robustness result (``fwuav evaluate robustness --out``), copied as it is

Every number is stored exactly (float64 arrays, JSON floats in shortest round-trip form), so the
report written from the folder is the one written from the evaluation results.
"""
from __future__ import annotations

import io
import json
import os
import re
import shutil
from dataclasses import dataclass, field, fields
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Mapping

import numpy as np

from fwuav_drake.fileio import atomic_write_bytes, atomic_write_text, json_ready, read_json_object

__all__ = ["ReportData", "compile_report_data", "method_entry_from_policy", "save_report_data", "load_report_data", "REPORT_DATA_DIR",
           "REPORT_DATA_FORMAT", "save_error_statistics", "load_error_statistics"]

REPORT_DATA_FORMAT = "fwuav-report-data"
REPORT_DATA_VERSION = 1
#: The folder name of the report data next to a report.
REPORT_DATA_DIR = "report_data"
_TRAJECTORY_FIELDS = ("t", "tracking_error", "delta", "period_errors")


@dataclass(frozen=True, eq=False)
class ReportData:
    """Everything :func:`learn.report.write_report` needs, with error statistics in place of error
    matrices (:meth:`write_kwargs`).

    Attributes:
        methods: the table's rows in order; each entry as ``write_report`` takes it, with
            ``statistics`` (an ``ErrorStatistics``) instead of ``errors``.
        noise: the noise-test distributions by row (``learn.evaluation.error_distribution``), or None.
        trajectory: the closed-loop figure's run (``t``, ``tracking_error``, ``delta``,
            ``period_errors``), or None; ``trajectory_label``, ``trajectory_run``: its title.
        orthogonality: the orthogonality histories file, or None.
        robustness: the robustness result file (``learn.evaluation.robustness.load_robustness``), or None.
        frequency [Hz], variant, panel_columns: as ``write_report`` takes them.
        extra: JSON-ready notes of the producer (the pipeline keeps its section's inputs here).
    """

    methods: dict[str, dict[str, Any]]
    noise: dict[str, dict[str, Any]] | None = None
    trajectory: Any = None
    trajectory_label: str = "COIL"
    trajectory_run: int | None = None
    orthogonality: Path | None = None
    robustness: Path | None = None
    frequency: float | None = None
    variant: str | None = None
    panel_columns: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def write_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of ``write_report`` (after ``out_dir``)."""
        orth = None
        if self.orthogonality is not None:
            from fwuav_drake.orthogonality import load_histories, summarise_histories

            hist, grid = load_histories(self.orthogonality)
            orth = (hist, summarise_histories(hist, period=grid["period_s"], steps_per_period=grid["steps_per_period"],
                                              samples_per_period=grid["samples_per_period"], periods=grid["periods"]))
        return {"methods": self.methods, "noise": self.noise, "trajectory": self.trajectory,
                "trajectory_label": self.trajectory_label, "trajectory_run": self.trajectory_run,
                "frequency": self.frequency, "variant": self.variant, "orthogonality": orth,
                "panel_columns": self.panel_columns, **self._robustness_kwargs()}

    def _robustness_kwargs(self) -> dict[str, Any]:
        if self.robustness is None:
            return {}
        from learn.evaluation.robustness import load_robustness

        return {"robustness": load_robustness(self.robustness)}


def compile_report_data(
    *,
    evaluations: Mapping[str, str | os.PathLike[str]],
    policies: Mapping[str, str | os.PathLike[str]] | None = None,
    noise: Mapping[str, str | os.PathLike[str]] | None = None,
    trajectory: tuple[str, int] | None = None,
    orbit: Any = None,
    noise_start_period: int = 10,
    orthogonality: str | os.PathLike[str] | None = None,
    robustness: str | os.PathLike[str] | None = None,
    row_extras: Mapping[str, Mapping[str, Any]] | None = None,
    panel_columns: int | None = None,
    extra: Mapping[str, Any] | None = None,
) -> ReportData:
    """The report data of files: evaluation results (``fwuav evaluate policy`` outputs) per row,
    optional policy checkpoints (times, ``||f(0)||``, MSE, N) and noise-test results (the
    distribution of the errors from period ``noise_start_period`` on), optionally one closed-loop
    trajectory ``(row, run_index)`` of that row's policy from the evaluation set's run
    ``run_index`` (needs ``policies[row]`` and ``orbit``), and the orthogonality histories written
    by :func:`fwuav_drake.orthogonality.save_histories`, and a robustness result of ``fwuav evaluate
    robustness --out``. ``row_extras[row]`` may give
    ``dataset_expert_s`` (the MPC time of the row's data set [s]) and ``recipe`` (the row's recipe,
    kept in ``results.json``); rows without an entry are ignored. The error matrices are read and
    reduced to their statistics."""
    from learn.checkpoints import load_policy, read_policy_metadata
    from learn.evaluation import (ClosedLoopConfig, EvaluationResult, error_distribution,
                                  evaluation_initial_conditions, simulate_closed_loop)  # fmt: skip
    from learn.evaluation.metrics import error_statistics
    from learn.evaluation.robustness import load_robustness

    if robustness is not None:
        load_robustness(robustness)  # a wrong file is refused before the error matrices are read
    methods: dict[str, dict[str, Any]] = {}
    frequency = variant = None
    for name, path in evaluations.items():
        res = EvaluationResult.load(path)
        frequency = res.metadata.get("orbit", {}).get("frequency", frequency)
        variant = res.metadata.get("variant", variant)
        threshold = res.metadata.get("config", {}).get("divergence_threshold")
        methods[name] = {"statistics": error_statistics(res.errors, divergence_threshold=threshold),
                         "divergence_threshold": threshold}
    loaded: dict[str, Any] = {}
    for name, path in (policies or {}).items():
        methods.setdefault(name, {}).update(method_entry_from_policy(read_policy_metadata(path)))
        if trajectory is not None and trajectory[0] == name:
            loaded[name] = load_policy(path, orbit=orbit)
    for name, more in (row_extras or {}).items():
        if name in methods:
            if "dataset_expert_s" in more:
                methods[name].setdefault("time_s", {})["dataset_expert"] = more["dataset_expert_s"]
            if "recipe" in more:
                methods[name]["recipe"] = more["recipe"]
    dists = {}
    for name, p in (noise or {}).items():
        res = EvaluationResult.load(p)
        E = res.errors
        dists[name] = error_distribution(E, start_period=min(noise_start_period, E.shape[1] - 1),
                                         divergence_threshold=res.metadata.get("config", {}).get("divergence_threshold"))
    traj = None
    if trajectory is not None:
        name, run = trajectory
        if name not in loaded or orbit is None:
            raise ValueError(f"the trajectory of {name!r} needs its policy checkpoint and the orbit")
        X0 = evaluation_initial_conditions(orbit).X0[int(run)]
        full = simulate_closed_loop(loaded[name], orbit, X0, ClosedLoopConfig(periods=20))
        traj = SimpleNamespace(**{k: np.asarray(getattr(full, k)) for k in _TRAJECTORY_FIELDS})
        frequency = frequency or orbit.frequency
    return ReportData(methods=methods, noise=dists or None, trajectory=traj,
                      trajectory_label=trajectory[0] if trajectory else "COIL",
                      trajectory_run=int(trajectory[1]) if trajectory else None,
                      orthogonality=None if orthogonality is None else Path(orthogonality),
                      robustness=None if robustness is None else Path(robustness), frequency=frequency,
                      variant=variant, panel_columns=panel_columns, extra=dict(extra or {}))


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


# ---------------------------------------------------------------------------------- files ----
def _slug(name: str, taken: set[str]) -> str:
    """A file name for row ``name`` (``"COIL (smooth-expert)"`` -> ``coil-smooth-expert``), unique in ``taken``."""
    base = re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-") or "row"
    slug, i = base, 1
    while slug in taken:
        i += 1
        slug = f"{base}-{i}"
    taken.add(slug)
    return slug


def _statistics_arrays(stats: Any) -> dict[str, np.ndarray]:
    out = {f.name: np.asarray(getattr(stats, f.name)) for f in fields(stats) if f.name not in ("kept_bound",
                                                                                                "divergence_threshold")}
    b = stats.kept_bound
    if b is not None:
        out.update(bound_worst=b.worst, bound_rising=b.rising, bound_decrement=b.decrement,
                   bound_start_period=np.asarray(b.start_period), bound_factor=np.asarray(b.factor))
    return out


def _statistics_from(z: Mapping[str, np.ndarray], threshold: float | None) -> Any:
    from learn.evaluation.metrics import BoundStatistics, ErrorStatistics

    bound = None
    if "bound_worst" in z:
        bound = BoundStatistics(z["bound_worst"], z["bound_rising"], z["bound_decrement"],
                                int(z["bound_start_period"]), float(z["bound_factor"]))
    names = [f.name for f in fields(ErrorStatistics) if f.name not in ("kept_bound", "divergence_threshold")]
    return ErrorStatistics(divergence_threshold=threshold, kept_bound=bound, **{n: z[n] for n in names})


def _scalar(v: Any) -> np.ndarray:
    if isinstance(v, bool):
        return np.asarray(v, dtype=bool)
    if isinstance(v, int):
        return np.asarray(v, dtype=np.int64)
    return np.asarray(float(v), dtype=np.float64)


def _plain(a: np.ndarray) -> Any:
    return bool(a) if a.dtype == bool else int(a) if a.dtype.kind == "i" else float(a)


def _finite_back(obj: Any) -> Any:
    """JSON values with the infinities that :func:`json_ready` wrote as text made floats again."""
    if isinstance(obj, dict):
        return {k: _finite_back(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite_back(v) for v in obj]
    return float(obj) if obj in ("inf", "-inf") else obj


def _savez(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def save_report_data(data: ReportData, directory: str | os.PathLike[str]) -> Path:
    """Write ``data`` to ``directory`` (replaced if it exists); returns it."""
    d = Path(directory)
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    taken: set[str] = set()
    names = list(data.methods) + [n for n in (data.noise or {}) if n not in data.methods]
    files = {n: _slug(n, taken) + ".npz" for n in names}
    rows = []
    for name in names:
        entry = data.methods.get(name)
        arrays: dict[str, np.ndarray] = {}
        row: dict[str, Any] = {"name": name, "file": files[name], "in_table": entry is not None}
        if entry is not None:
            stats = entry.get("statistics")
            if stats is not None:
                arrays.update(_statistics_arrays(stats))
            row["entry"] = json_ready({k: v for k, v in entry.items() if k != "statistics"})
            row["statistics"] = stats is not None
        dist = (data.noise or {}).get(name)
        if dist is not None:
            arrays.update({f"noise_{k}": _scalar(v) for k, v in dist.items()})
            row["noise_keys"] = list(dist)
        _savez(d / files[name], arrays)
        rows.append(row)
    meta: dict[str, Any] = {"format": REPORT_DATA_FORMAT, "format_version": REPORT_DATA_VERSION,
                            "variant": data.variant, "frequency": data.frequency, "panel_columns": data.panel_columns,
                            "rows": rows, "noise_order": list(data.noise or {}), "trajectory": None,
                            "orthogonality": None, "extra": json_ready(data.extra)}
    if data.trajectory is not None:
        _savez(d / "trajectory.npz", {k: np.asarray(getattr(data.trajectory, k)) for k in _TRAJECTORY_FIELDS})
        meta["trajectory"] = {"file": "trajectory.npz", "label": data.trajectory_label, "run": data.trajectory_run}
    if data.orthogonality is not None:
        atomic_write_bytes(d / "orthogonality.npz", Path(data.orthogonality).read_bytes())
        meta["orthogonality"] = "orthogonality.npz"
    if data.robustness is not None:
        atomic_write_bytes(d / "robustness.json", Path(data.robustness).read_bytes())
        meta["robustness"] = "robustness.json"
    atomic_write_text(d / "report_data.json", json.dumps(meta, indent=1, allow_nan=False) + "\n")
    return d


def load_report_data(directory: str | os.PathLike[str]) -> ReportData:
    """The :class:`ReportData` written by :func:`save_report_data`; a missing, foreign, truncated or
    malformed folder is refused in one line naming the file. Every file it names must be a plain
    file name in ``directory`` (no path, no link): report data never reads outside its folder."""
    d = Path(directory)
    p = d / "report_data.json"
    if not p.is_file():
        raise FileNotFoundError(f"{d} holds no report data ({p.name} is missing)")
    meta = read_json_object(p, "report data file")
    if meta.get("format") != REPORT_DATA_FORMAT or meta.get("format_version") != REPORT_DATA_VERSION:
        raise ValueError(f"{p} is not fwuav report data of version {REPORT_DATA_VERSION}")
    try:
        return _report_data_from(d, meta)
    except (KeyError, TypeError, AttributeError, IndexError) as err:
        raise ValueError(f"{p} is malformed ({type(err).__name__}: {err})") from None


def _inside(d: Path, name: Any) -> Path:
    """``d / name`` for a plain file name written by :func:`save_report_data`, else ``ValueError``."""
    if not isinstance(name, str) or not name or name in (".", "..") or "/" in name or "\\" in name \
            or "\x00" in name or Path(name).is_absolute():
        raise ValueError(f"{d / 'report_data.json'} names {name!r}, which is not a file name in {d}")
    f = d / name
    if f.is_symlink():
        raise ValueError(f"report data file {f} is a symbolic link")
    return f


def _arrays(d: Path, name: Any) -> dict[str, np.ndarray]:
    f = _inside(d, name)
    try:
        with np.load(f, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise FileNotFoundError(f"report data file {f} is missing") from None
    except Exception as err:  # a truncated zip, a pickled array, a foreign file
        raise ValueError(f"report data file {f} is unreadable or corrupt ({type(err).__name__})") from None


def save_error_statistics(path: str | os.PathLike[str], stats: Any) -> None:
    """Write one :class:`learn.evaluation.metrics.ErrorStatistics` to ``path`` (compressed, exact, atomic),
    in the layout of a report row's file (its threshold is the caller's to keep)."""
    _savez(Path(path), _statistics_arrays(stats))


def load_error_statistics(directory: str | os.PathLike[str], name: str, threshold: float | None) -> Any:
    """The :class:`~learn.evaluation.metrics.ErrorStatistics` that :func:`save_error_statistics` wrote
    to the file ``name`` of ``directory`` (marked with ``threshold``); ``ValueError`` (one line) for a
    name that is not a plain file name there, a symbolic link, or an unreadable or corrupt file."""
    return _statistics_from(_arrays(Path(directory), name), threshold)


def _report_data_from(d: Path, meta: dict[str, Any]) -> ReportData:
    methods: dict[str, dict[str, Any]] = {}
    noise: dict[str, dict[str, Any]] = {}
    for row in meta["rows"]:
        arrays = _arrays(d, row["file"])
        if row.get("noise_keys"):
            noise[row["name"]] = {k: _plain(arrays[f"noise_{k}"]) for k in row["noise_keys"]}
        if row["in_table"]:
            entry = _finite_back(row["entry"])
            if row["statistics"]:
                entry = {"statistics": _statistics_from(arrays, entry.get("divergence_threshold")), **entry}
            methods[row["name"]] = entry
    traj = None
    t = meta.get("trajectory")
    if t is not None:
        arrays = _arrays(d, t["file"])
        traj = SimpleNamespace(**{k: arrays[k] for k in _TRAJECTORY_FIELDS})
    return ReportData(methods=methods, noise={n: noise[n] for n in meta["noise_order"]} or None, trajectory=traj,
                      trajectory_label=t["label"] if t else "COIL", trajectory_run=t["run"] if t else None,
                      orthogonality=None if meta.get("orthogonality") is None else _inside(d, meta["orthogonality"]),
                      robustness=None if meta.get("robustness") is None else _inside(d, meta["robustness"]),
                      frequency=meta.get("frequency"), variant=meta.get("variant"),
                      panel_columns=meta.get("panel_columns"), extra=meta.get("extra") or {})
