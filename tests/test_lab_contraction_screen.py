"""The contraction screen (``lab.contraction_screen``, ``fwuav lab screen``): its
counts on a hand-made error matrix, its draws and run indices against single recorded runs, its
settings refused in one line."""
from __future__ import annotations

import json

import numpy as np
import pytest

from fwuav_drake.cli import main
from lab.contraction_screen import ScreenSettings, _ratio_summary, contraction_screen


def test_counts_of_a_hand_made_error_matrix() -> None:
    nan = np.nan
    E = np.array([[0.5, 0.6, 0.1],     # a first-period rise (ratio 1.2)
                  [0.5, 0.4, 0.1],     # near-rise above 0.7 (0.8) and 0.5
                  [0.5, 0.3, 0.4],     # ratio 0.6 (near 0.5 only), then a later rise 0.3 -> 0.4
                  [0.005, 0.5, 0.6],   # E0 below the floor: no first-period count; its later rise 0.5 -> 0.6 counts
                  [0.5, nan, nan]])    # diverged
    s = ScreenSettings(seeds=(2,), min_initial_error=0.01)
    out = _ratio_summary(E, np.full(5, 2), np.arange(5), s)
    assert out["n_runs"] == 5 and out["n_counted"] == 3 and out["diverged"] == 1
    assert out["rises"] == 1 and out["near_rises"] == {"0.7": 2, "0.5": 3}
    assert out["max_ratio"] == pytest.approx(1.2) and out["max_ratio_at"] == {"seed": 2, "run": 0, "initial_error": 0.5}
    assert out["later_rises"] == 2  # rows 2 and 3: a later step rising from above the floor


def test_the_screen_names_runs_that_single_recorded_runs_reproduce() -> None:
    from fwuav_drake.orbit import shipped_orbit
    from fwuav_drake.slope_policies import ZeroPolicy
    from learn.evaluation import ClosedLoopConfig, evaluation_initial_conditions, simulate_closed_loop

    orbit = shipped_orbit("reference-cg4")
    s = ScreenSettings(seeds=(3, 2), n_base=6)
    out = contraction_screen({"zero": ZeroPolicy()}, orbit, s)
    kept = {seed: evaluation_initial_conditions(orbit, n_base=6, seed=seed).kept_only() for seed in (3, 2)}
    assert out["conditions"] == {"3": len(kept[3]), "2": len(kept[2])} and not out["includes_evaluation_set"]
    m = out["methods"]["zero"]
    assert m["n_runs"] == len(kept[3]) + len(kept[2])
    at = m["max_ratio_at"]
    tr = simulate_closed_loop(ZeroPolicy(), orbit, kept[at["seed"]].X0[at["run"]], ClosedLoopConfig(periods=1))
    assert tr.period_errors[0] == pytest.approx(at["initial_error"], rel=1e-12)
    assert tr.period_errors[1] / tr.period_errors[0] == pytest.approx(m["max_ratio"], rel=1e-9)


@pytest.mark.parametrize("kw, message", [
    ({"seeds": ()}, r"^screen seeds must be distinct non-negative integers, got \(\)$"),
    ({"seeds": (2, 2)}, r"^screen seeds must be distinct"),
    ({"periods": 1}, r"^screen periods must be an integer >= 2, got 1$"),
    ({"near_ratios": (1.5,)}, r"^near_ratios must be numbers in \(0, 1\)"),
    ({"min_initial_error": float("nan")}, r"^min_initial_error must be a finite number >= 0"),
])
def test_bad_settings_are_refused_in_one_line(kw, message) -> None:
    with pytest.raises(ValueError, match=message):
        ScreenSettings(**kw)


def test_the_command_refuses_bad_seeds_and_warns_on_the_evaluation_seed(capsys, tmp_path) -> None:
    assert main(["lab", "screen", "--policy", "a=b.pt", "--ic-seeds", "2,2"]) == 2
    assert capsys.readouterr().err.strip() == ("fwuav lab screen: error: argument --ic-seeds: expected distinct "
                                               "seeds in [0, 4294967295], got '2,2' (see 'fwuav lab screen --help')")
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "data" / "policies" / "reference" / "smooth-ensemble-edge" / "train-bc" / "policy.pt"
    assert main(["lab", "screen", "--policy", f"bc={path}", "--ic-seeds", "1",
                 "--out", str(tmp_path / "s.json")]) == 0
    err = capsys.readouterr().err
    assert "seed 1 is the evaluation set's own; choosing on it tunes to it" in err
    assert json.loads((tmp_path / "s.json").read_text())["includes_evaluation_set"] is True
