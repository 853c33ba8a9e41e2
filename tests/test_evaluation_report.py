"""The report writer on synthetic inputs: figures exist and are PNGs, the table has the paper's
layout and the right values."""
from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from learn.evaluation import error_distribution, summarise_errors
from learn.report import TABLE_COLUMNS, comparison_table, method_entry_from_policy, write_report

F = 11.7575


def synthetic_methods():
    rng = np.random.default_rng(0)
    k = np.arange(41)
    a = rng.uniform(0.1, 0.9, (30, 1))

    def decay(rate, floor):
        return np.maximum(a * np.exp(-rate * k), floor * rng.uniform(0.5, 1.0, (30, 1)))

    bc = a * np.exp(0.3 * k - 2)
    bc[bc > 1e3] = np.inf  # BC diverges
    return {
        "BC": {"errors": bc, "time_s": {"training": 228.0, "expert": None, "rollout": None}, "f0_norm": 0.05,
               "mse": 0.0062, "n_pairs": 1587},
        "DAgger": {"errors": decay(0.3, 0.02), "time_s": {"training": 300.0, "expert": 5400.0, "rollout": 120.0},
                   "f0_norm": 0.01, "mse": 0.007, "n_pairs": 1900},
        "DART": {"errors": decay(0.35, 0.008), "time_s": {"training": 200.0, "expert": 4000.0, "rollout": 90.0}},
        "COIL": {"errors": decay(0.4, 0.007), "time_s": {"training": 2670.0, "expert": 0.0, "rollout": 0.0},
                 "f0_norm": 7e-4, "mse": 0.0083, "n_pairs": 1587},
    }


def test_table_layout_and_values():
    methods = synthetic_methods()
    table = comparison_table(methods, frequency=F)
    lines = table.strip().splitlines()
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    assert header == list(TABLE_COLUMNS)
    assert len(lines) == 2 + 4
    rows = {r.strip("|").split("|")[0].strip(): [c.strip() for c in r.strip("|").split("|")] for r in lines[2:]}
    col = {c: i for i, c in enumerate(TABLE_COLUMNS)}
    assert rows["BC"][col["b"]] == "none" and rows["BC"][col["b (paper)"]] == "none"
    assert rows["BC"][col["Expert [min]"]] == "-" and rows["BC"][col["Training [min]"]] == "3.80"
    assert rows["COIL"][col["b (paper)"]] == "0.0074"
    coil = summarise_errors(methods["COIL"]["errors"], frequency=F)
    assert float(rows["COIL"][col["b"]]) == pytest.approx(coil["bound"], rel=1e-3)
    assert rows["COIL"][col["t_T [periods]"]] == str(coil["t_T_periods"])
    assert float(rows["COIL"][col["gamma [1/s]"]]) == pytest.approx(coil["envelope"]["gamma_per_period"] * F, rel=1e-2)
    assert rows["DAgger"][col["Total [min]"]] == f"{(300 + 5400 + 120) / 60:.2f}"
    assert rows["DART"][col["N"]] == "-" and rows["COIL"][col["N"]] == "1587"
    assert rows["BC"][col["Diverged"]].endswith("%") and float(rows["BC"][col["Diverged"]][:-1]) > 0
    # every BC run diverges; the others diverge nowhere, so the column repeats b
    assert rows["BC"][col["b (non-diverged runs)"]] == "none (0 runs)"
    assert rows["COIL"][col["b (non-diverged runs)"]] == rows["COIL"][col["b"]]
    one_bad = dict(methods["DART"], errors=np.vstack([methods["DART"]["errors"], np.full(41, np.inf)]))
    row = comparison_table({"DART": one_bad}, frequency=F).strip().splitlines()[2]
    cells = [c.strip() for c in row.strip("|").split("|")]
    kept = summarise_errors(methods["DART"]["errors"])["bound"]
    assert cells[col["b"]] == "none" and cells[col["b (non-diverged runs)"]] == f"{kept:.4g} (30 runs)"


def test_write_report_files(tmp_path):
    methods = synthetic_methods()
    noise = {n: error_distribution(m["errors"], start_period=10) for n, m in methods.items()}
    n = 301
    t = np.linspace(0, 3 / F, n)
    traj = SimpleNamespace(t=t, tracking_error=1e-3 * np.sin(np.outer(t, np.arange(1, 13))),
                           delta=1e-2 * np.cos(np.outer(t, np.arange(1, 7))))
    paths = write_report(tmp_path / "report", methods=methods, noise=noise, trajectory=traj, frequency=F,
                         variant="consistent", notes="synthetic inputs")
    for key in ("performance", "noise", "trajectory"):
        data = paths[key].read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, key
    md = paths["report"].read_text()
    assert "| Method |" in md and "performance.png" in md and "noise_boxplot.png" in md and "closed_loop.png" in md
    res = json.loads(paths["results"].read_text())
    assert res["methods"]["BC"]["metrics"]["bound"] is None
    assert res["methods"]["COIL"]["metrics"]["bound"] > 0 and "errors" not in res["methods"]["COIL"]
    assert res["noise"]["BC"]["max"] == "inf"
    n_bc = int(np.sum(~np.all(np.isfinite(methods["BC"]["errors"][:, 10:]), axis=1)))
    assert n_bc > 0 and f"| {n_bc} of 30 (" in md and "| 0 of 30 |" in md
    assert not list((tmp_path / "report").glob("*.tmp"))


def test_report_without_errors_or_frequency():
    with pytest.raises(ValueError, match="frequency"):
        write_report("/tmp/unused-report", methods={}, trajectory=SimpleNamespace())
    table = comparison_table({"COIL": {"f0_norm": 7e-4}})
    assert "| COIL | - | - | - | - | - |" in table


def test_method_entry_times_of_a_resumed_run():
    """Training time is the sum of the training phases, also for a run resumed in a new process
    whose recorded total covers only its own iterations (it used to come out negative)."""
    records = [{"wall_train_s": 3.0, "wall_expert_s": 400.0, "wall_rollout_s": 2.0, "n_pairs": 1587},
               {"wall_train_s": 4.0, "wall_expert_s": 500.0, "wall_rollout_s": 2.5, "wall_covariance_s": 0.5,
                "n_pairs": 1700, "f0_norm": 0.1, "train_mse": 0.01}]
    totals = {"wall_train_s": 7.0, "wall_expert_s": 900.0, "wall_rollout_s": 4.5, "wall_covariance_s": 0.5,
              "wall_s": 520.0}  # the second process only
    entry = method_entry_from_policy({"algorithm": "dart", "history": {"records": records, "totals": totals}})
    assert entry["time_s"] == {"training": 7.5, "expert": 900.0, "rollout": 4.5}
    assert (entry["n_pairs"], entry["f0_norm"], entry["mse"]) == (1700, 0.1, 0.01)
    bc = method_entry_from_policy({"algorithm": "bc", "history": {"records": [{"wall_train_s": 2.0}],
                                                                  "totals": {"wall_train_s": 2.0, "wall_s": 2.1}}})
    assert bc["time_s"] == {"training": 2.0, "expert": None, "rollout": None}


def test_report_defines_every_column_and_counts_threshold_stops_as_diverged(tmp_path):
    from learn.report import TABLE_LEGEND, diverged_runs_text, _kept_bound

    defined = {name.strip() for names, _ in TABLE_LEGEND for name in names.split(",")}
    for column in TABLE_COLUMNS[1:]:
        assert column in defined or any(column.startswith(d) for d in defined), column
    # a run stopped at the divergence threshold in the last period (its entry is finite, above it)
    E = np.full((4, 21), 0.01)
    E[1, -1] = 1.05e3
    d = error_distribution(E, start_period=10, divergence_threshold=1e3)
    assert d["diverged_runs"] == 1 and d["max"] == np.inf and d["max_non_diverged"] == pytest.approx(0.01)
    assert diverged_runs_text(d) == "1 of 4 (25 %)" and diverged_runs_text(d, compact=True) == "1 run"
    m = summarise_errors(E, divergence_threshold=1e3)
    assert m["divergence_fraction"] == 0.25
    assert _kept_bound(m).endswith("(3 runs)")
    assert _kept_bound(dict(m, without_diverged=dict(m["without_diverged"], n_runs=1))).endswith("(1 run)")
    methods = {"BC": {"errors": E, "divergence_threshold": 1e3}}
    paths = write_report(tmp_path, methods=methods, noise={"BC": d}, frequency=F)
    md = paths["report"].read_text()
    row = next(ln for ln in md.splitlines() if ln.startswith("| BC |"))
    assert row.rstrip(" |").endswith("25 %")
    assert "Columns:" in md and "- **Diverged**:" in md and "- **t_T [periods]**:" in md


def test_flat_envelope_is_not_labelled_as_a_decay(tmp_path, monkeypatch):
    import matplotlib.axes

    labels = []
    real_plot = matplotlib.axes.Axes.plot

    def spy(self, *args, **kwargs):
        if kwargs.get("label"):
            labels.append(kwargs["label"])
        return real_plot(self, *args, **kwargs)

    monkeypatch.setattr(matplotlib.axes.Axes, "plot", spy)
    E = np.full((3, 15), 0.5)
    E[:, 0], E[:, 3] = 0.1, 3.0  # the worst case rises before t_T: the fitted gamma is 0
    from learn.report import plot_performance

    plot_performance({"X": {"errors": E}}, tmp_path / "p.png", frequency=F)
    env = [lab for lab in labels if lab.startswith("envelope")]
    assert env and "exp(-0 k)" not in env[0] and env[0] == "envelope 3: no decay (gamma = 0)"


def test_the_report_from_its_saved_report_data_is_the_report_from_the_matrices(tmp_path):
    """``learn.report_data``: error statistics in place of the matrices, the noise distributions,
    the trajectory and the table entries, saved and read back, give the same report files byte for
    byte (also with more diverged runs than the figure draws one by one)."""
    from learn.evaluation.metrics import error_statistics
    from learn.report import write_report_data
    from learn.report_data import ReportData, load_report_data, save_report_data

    methods = synthetic_methods()
    methods["BC"]["errors"] = np.vstack([methods["BC"]["errors"]] * 10)  # 300 diverged runs, 200 drawn
    methods["COIL (smooth-expert)"] = dict(methods["COIL"], recipe="smooth-expert",
                                           time_s=dict(methods["COIL"]["time_s"], dataset_expert=1185.7))
    noise = {n: error_distribution(m["errors"], start_period=10) for n, m in methods.items()}
    t = np.linspace(0, 3 / F, 301)
    traj = SimpleNamespace(t=t, tracking_error=1e-3 * np.sin(np.outer(t, np.arange(1, 13))),
                           delta=1e-2 * np.cos(np.outer(t, np.arange(1, 7))), period_errors=np.geomspace(0.9, 1e-6, 4))
    kw = dict(noise=noise, trajectory=traj, trajectory_label="COIL", trajectory_run=12000, frequency=F,
              variant="consistent", panel_columns=4)
    direct = write_report(tmp_path / "direct", methods=methods, **kw)
    data = ReportData(methods={n: dict({k: v for k, v in m.items() if k != "errors"},
                                       statistics=error_statistics(m["errors"], divergence_threshold=m.get("divergence_threshold")))
                               for n, m in methods.items()}, **kw)
    saved = save_report_data(data, tmp_path / "data")
    assert sorted(p.name for p in saved.iterdir()) == ["bc.npz", "coil-smooth-expert.npz", "coil.npz", "dagger.npz",
                                                       "dart.npz", "report_data.json", "trajectory.npz"]
    again = write_report_data(tmp_path / "again", load_report_data(saved))
    assert set(again) == set(direct) == {"performance", "noise", "trajectory", "report", "results"}
    for key, path in direct.items():
        assert again[key].read_bytes() == path.read_bytes(), key
    res = json.loads(direct["results"].read_text())
    assert res["methods"]["COIL (smooth-expert)"]["time_s"]["dataset_expert"] == 1185.7
    assert "statistics" not in res["methods"]["COIL"]
    row = next(ln for ln in direct["report"].read_text().splitlines() if ln.startswith("| COIL (smooth-expert) |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[TABLE_COLUMNS.index("Data-set expert [min]")] == "19.8"
    assert cells[TABLE_COLUMNS.index("b (paper)")] == "0.0074"  # the paper's b of the row's method


def test_report_results_refuses_a_folder_without_report_data(tmp_path, capsys):
    from fwuav_drake.cli import main

    (tmp_path / "pipeline_stages.json").write_text("{}")
    assert main(["report", "--results", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds no report data" in err[0]
