"""The disturbance test in the evaluator: the plant disturbed, the policy and orbit nominal; the
zero disturbance bit for bit; the step-wise (callable-wind) path against the one-call path; the
robustness runner and table; the command-line flags and disturbance sets."""
from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from fwuav_drake.cli import main
from fwuav_drake.disturbances import Disturbance, OneCosineGust, PlantPerturbation, WindField
from fwuav_drake.integrators import simulate_model
from fwuav_drake.orbit import default_orbit
from learn.evaluation import ClosedLoopConfig, ZeroPolicy, evaluate_batch, evaluation_initial_conditions, run_evaluation
from learn.evaluation.disturbance_sets import (
    DisturbanceCondition, disturbance_set, load_disturbance_set, save_disturbance_set,
)  # fmt: skip
from learn.evaluation.robustness import RobustnessSettings, final_error_summary, robustness_table, run_robustness
from learn.experts import lqr_expert


@pytest.fixture(scope="module")
def orbit():
    return default_orbit("consistent")


@pytest.fixture(scope="module")
def kept(orbit):
    return evaluation_initial_conditions(orbit).kept_only()


@pytest.fixture(scope="module")
def lqr(orbit):
    return lqr_expert(orbit)


def test_zero_disturbance_reproduces_the_unperturbed_evaluator_bit_for_bit(orbit, kept, lqr):
    ics = kept.subsample(6)
    cfg = ClosedLoopConfig(periods=4)
    a = run_evaluation(lqr, orbit, ics, cfg, progress=False)
    b = run_evaluation(lqr, orbit, ics, cfg, disturbance=Disturbance(), progress=False)
    np.testing.assert_array_equal(a.errors, b.errors)
    assert a.metadata["digest"] == b.metadata["digest"] and "disturbance" not in b.metadata


def test_the_step_wise_wind_path_equals_the_one_call_path(orbit, kept, lqr):
    """A gust of zero peak (callable wind: CG4 steps one call each) against still air (whole periods
    in one compiled call), and a steady wind given as a callable against the same constant vector."""
    X0 = kept.subsample(4).X0
    cfg = ClosedLoopConfig(periods=3)
    calm_gust = Disturbance(gusts=(OneCosineGust(start=0.0, duration=1.0, peak=(0.0, 0.0, 0.0)),))
    assert calm_gust.time_varying
    a = evaluate_batch(lqr, orbit, X0, cfg)
    b = evaluate_batch(lqr, orbit, X0, cfg, model=calm_gust.plant_model(orbit.model()))
    np.testing.assert_array_equal(a.errors, b.errors)
    w = (0.02, -0.01, 0.0)
    c = evaluate_batch(lqr, orbit, X0, cfg, model=orbit.model(wind=np.array(w)))
    d = evaluate_batch(lqr, orbit, X0, cfg, model=orbit.model(wind=WindField(steady=w)))
    np.testing.assert_array_equal(c.errors, d.errors)
    assert not np.array_equal(a.errors, c.errors)


def test_the_plant_is_disturbed_and_the_policy_sees_the_nominal_orbit(orbit, kept):
    """The zero policy from X_d: in a steady wind the evaluator's errors are those of the windy
    plant integrated by hand, against the nominal X_d; the metadata names the disturbance."""
    from fwuav_drake.tracking import weighted_error_norm

    d = Disturbance(wind=(0.05, 0.0, 0.0))
    plant = d.plant_model(orbit.model())
    res = evaluate_batch(ZeroPolicy(), orbit, orbit.X0[None], ClosedLoopConfig(periods=2), model=plant)
    tr = simulate_model(plant, orbit.X0, periods=2, steps_per_period=100)
    expected = [weighted_error_norm(tr.X[k * 100], orbit.X0, orbit.scales) for k in range(3)]
    np.testing.assert_allclose(res.errors[0], expected, rtol=1e-10, atol=1e-14)
    assert res.errors[0, 0] == 0.0 and res.errors[0, 2] > 1.0  # 0.05 m/s is a large error in units of PV
    meta = run_evaluation(ZeroPolicy(), orbit, kept.subsample(1), ClosedLoopConfig(periods=1), disturbance=d,
                          progress=False).metadata
    assert meta["disturbance"]["wind"] == [0.05, 0.0, 0.0] and meta["model"]["wind"] == [0.05, 0.0, 0.0]


def test_one_recorded_run_flies_the_same_disturbed_plant(orbit, kept, lqr):
    from learn.evaluation import simulate_closed_loop

    X0 = kept.subsample(3).X0[1]
    cfg = ClosedLoopConfig(periods=2)
    for d in (Disturbance(gusts=(OneCosineGust(start=0.05, duration=0.1, peak=(0.0, 0.05, 0.0)),)),
              Disturbance(parameters=PlantPerturbation(frequency=1.02, wing_mass=1.1))):
        run = simulate_closed_loop(lqr, orbit, X0, cfg, disturbance=d)
        batch = evaluate_batch(lqr, orbit, X0[None], cfg, model=d.plant_model(orbit.model()))
        np.testing.assert_allclose(run.period_errors, batch.errors[0], rtol=1e-12)
        assert run.t[-1] == pytest.approx(2 / d.plant_model(orbit.model()).frequency)


def test_a_frequency_error_keeps_the_controllers_slope_bound(orbit):
    plant = Disturbance(parameters=PlantPerturbation(frequency=1.1)).plant_model(orbit.model())
    settings = ClosedLoopConfig().controller_settings(orbit)
    assert settings.bound_for(plant) == 0.5 * orbit.frequency
    assert settings.bound_for(orbit.model()) == ClosedLoopConfig().bound_for(orbit.model())
    assert ClosedLoopConfig(clip=False).controller_settings(orbit).bound_for(plant) is None


def test_final_error_summary_counts_by_the_evaluators_rule():
    E = np.array([[1.0, 0.5, 0.1], [1.0, 2e3, np.inf], [1.0, 0.3, 0.2], [1.0, 5.0, np.inf]])
    s = final_error_summary(E, periods=2, divergence_threshold=1e3)
    assert (s["diverged"], s["first_divergence_period"]) == (2, 1)
    assert s["median_final_error"] == np.inf and s["worst_final_error_non_diverged"] == 0.2
    s1 = final_error_summary(E, periods=1, divergence_threshold=1e3)
    assert (s1["diverged"], s1["median_final_error"]) == (1, pytest.approx(2.75))


class _ZeroExpert:
    """A stand-in expert: zero slopes from states, reporting its labels like ExpertPolicy."""

    wants_state = True

    def __call__(self, X):
        self.last_labels = SimpleNamespace(accepted=np.arange(len(X)) % 2 == 0)
        return np.zeros((len(X), 60))


def test_robustness_runs_every_condition_and_the_expert_on_a_subset_of_the_policies_runs(orbit, kept, lqr):
    conditions = (DisturbanceCondition("nominal", Disturbance()),
                  DisturbanceCondition("wind x", Disturbance(wind=(0.1, 0.0, 0.0))))
    settings = RobustnessSettings(n_hardest=1, n_spread=3, periods=3, expert_n_ics=2, expert_periods=2)
    out = run_robustness({"zero": ZeroPolicy(), "lqr": lqr}, orbit, kept, conditions, settings=settings,
                         expert=_ZeroExpert(), expert_name="stand-in")
    json.dumps(out)
    assert [c["name"] for c in out["conditions"]] == ["nominal", "wind x"]
    assert set(out["initial_conditions"]["expert"]) <= set(out["initial_conditions"]["policies"])
    for c in out["conditions"]:
        r = c["results"]
        assert r["zero"]["n_runs"] == 4 and r["stand-in"]["n_runs"] == 2
        # the stand-in expert is the zero policy: same runs, same plant, same numbers
        assert r["zero"]["on_expert_runs"] == {k: v for k, v in r["stand-in"].items()
                                               if k not in ("wall_s", "labels", "rejected_labels")}
        assert (r["stand-in"]["labels"], r["stand-in"]["rejected_labels"]) == (4, 2)
    assert out["conditions"][0]["results"]["lqr"]["median_final_error"] < out["conditions"][1]["results"]["lqr"]["median_final_error"]
    table = robustness_table(out)
    assert "| wind x | lqr | 4 x 3 |" in table and "zero (on the expert's runs)" in table
    assert "(2 of 4 labels rejected)" in table and "- wind x: wind (0.1, 0, 0) m/s" in table


def test_robustness_settings_are_checked():
    with pytest.raises(ValueError, match="expert_n_ics 9 exceeds"):
        RobustnessSettings(n_hardest=2, n_spread=3, expert_n_ics=9)
    with pytest.raises(ValueError, match="expert_periods"):
        RobustnessSettings(periods=10, expert_periods=20)


def test_disturbance_sets_round_trip_and_refuse_bad_files(tmp_path):
    default = disturbance_set("default")
    names = [c.name for c in default]
    assert names[0] == "nominal" and "wind y 0.2 m/s" in names and "thorax mass -5 %" in names and len(names) == 16
    p = save_disturbance_set(tmp_path / "set.json", default)
    assert load_disturbance_set(p) == default
    assert load_disturbance_set("quick")[1].disturbance == Disturbance(wind=(0.1, 0.0, 0.0))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "fwuav-disturbance-set", "conditions": [
        {"name": "a", "disturbance": {"parameters": {"thorax_mass": -1}}}]}))
    with pytest.raises(ValueError, match=r"condition 'a': thorax mass scale factor must be positive"):
        load_disturbance_set(bad)
    bad.write_text(json.dumps({"format": "fwuav-disturbance-set", "conditions": [{"name": "a"}, {"name": "a"}]}))
    with pytest.raises(ValueError, match="more than once"):
        load_disturbance_set(bad)
    with pytest.raises(ValueError, match="neither a shipped set"):
        load_disturbance_set(tmp_path / "missing.json")


@pytest.mark.parametrize("flags, words", [
    (["--wind", "0.1,0"], "expected VX,VY,VZ"),
    (["--mass-scale", "legs=1.1"], "BODY one of thorax"),
    (["--mass-scale", "thorax=-1"], "thorax mass scale factor must be positive"),
    (["--mass-scale", "1.1", "--mass-scale", "wing=1.2"], "sets the wing mass twice"),
    (["--wing-scale", "nan"], "wing size scale factor must be a finite number"),
    (["--wind-speed", "0.1"], "--wind-speed and --wind-direction go together"),
    (["--wind", "0.1,0,0", "--wind-speed", "0.1", "--wind-direction", "x"], "not both"),
    (["--gust", "0.5,0,0.1,0,0"], "gust duration"),
    (["--turbulence-seed", "3"], "need --turbulence"),
    (["--disturbance-set", "quick"], "go together"),
    (["--disturbance-set", "quick", "--condition", "storm"], "'storm' is not in 'quick'"),
    (["--disturbance-set", "quick", "--condition", "nominal", "--wind", "0,0,0.1"], "cannot be combined"),
])
def test_bad_disturbance_flags_give_one_line_before_any_work(flags, words, tmp_path, capsys):
    code = main(["evaluate", "policy", "--policy", "zero", "--out", str(tmp_path / "r.npz"), "--n-ics", "2",
                 "--periods", "1", "--no-progress", *flags])
    err = capsys.readouterr().err
    assert code == 2 and words in err and err.count("\n") == 1, err
    assert not (tmp_path / "r.npz").exists()


def test_evaluate_policy_with_a_disturbance(tmp_path, capsys):
    out = tmp_path / "r.npz"
    code = main(["evaluate", "policy", "--policy", "zero", "--out", str(out), "--n-ics", "2", "--periods", "1",
                 "--no-progress", "--wind-speed", "0.1", "--wind-direction=-y", "--mass-scale", "thorax=1.05",
                 "--gust", "0.01,0.05,0,0,0.1"])
    assert code == 0
    printed = json.loads(capsys.readouterr().out)
    d = printed["disturbance"]
    assert d["wind"] == [0.0, -0.1, 0.0] and d["parameters"]["thorax_mass"] == 1.05 and len(d["gusts"]) == 1
    assert "thorax mass x1.05" in printed["disturbance_label"]
    from learn.evaluation import EvaluationResult

    assert EvaluationResult.load(out).metadata["disturbance"] == d


def test_the_report_adds_the_robustness_table(orbit, kept, tmp_path, capsys):
    from learn.report import write_report

    conditions = (DisturbanceCondition("thorax mass +5 %", Disturbance(parameters=PlantPerturbation(thorax_mass=1.05))),)
    out = run_robustness({"zero": ZeroPolicy()}, orbit, kept, conditions,
                         settings=RobustnessSettings(n_hardest=0, n_spread=2, periods=2, expert_n_ics=0))
    path = tmp_path / "robustness.json"
    path.write_text(json.dumps(out))
    E = run_evaluation(ZeroPolicy(), orbit, kept.subsample(2), ClosedLoopConfig(periods=2), progress=False).errors
    paths = write_report(tmp_path / "report", methods={"zero": {"errors": E}}, frequency=orbit.frequency,
                         robustness=json.loads(path.read_text()))
    text = paths["report"].read_text()
    assert "## Robustness (disturbed plant, nominal controllers)" in text and "| thorax mass +5 % | zero | 2 x 2 |" in text
    assert json.loads(paths["results"].read_text())["robustness"]["conditions"][0]["name"] == "thorax mass +5 %"
    ev = tmp_path / "e.npz"
    assert main(["evaluate", "policy", "--policy", "zero", "--out", str(ev), "--n-ics", "2", "--periods", "2",
                 "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["evaluate", "report", "--eval", f"zero={ev}", "--robustness", str(ev), "--out", str(tmp_path / "r2")]) == 2
    assert "is not valid JSON" in capsys.readouterr().err
    assert main(["evaluate", "report", "--eval", f"zero={ev}", "--robustness", str(path), "--out", str(tmp_path / "r2")]) == 0
    assert "| thorax mass +5 % | zero |" in (tmp_path / "r2" / "report.md").read_text()
    # the report data keep the result (copied as it is): the report from the saved folder is the same, byte for byte
    from learn.report import write_report_data
    from learn.report_data import compile_report_data, load_report_data, save_report_data

    data = compile_report_data(evaluations={"zero": ev}, robustness=path)
    saved = save_report_data(data, tmp_path / "report_data")
    assert (saved / "robustness.json").read_bytes() == path.read_bytes()
    direct = write_report_data(tmp_path / "direct", data)
    again = write_report_data(tmp_path / "again", load_report_data(saved))
    for key in ("report", "results", "performance"):
        assert again[key].read_bytes() == direct[key].read_bytes() == (tmp_path / "r2" / direct[key].name).read_bytes(), key
    without = save_report_data(compile_report_data(evaluations={"zero": ev}), tmp_path / "plain")
    assert "robustness" not in json.loads((without / "report_data.json").read_text())
    assert "robustness" not in json.loads(write_report_data(tmp_path / "plain-report", load_report_data(without))["results"].read_text())
