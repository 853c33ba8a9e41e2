"""Bad input is refused in one line before any work starts, through every command of ``fwuav``
(issue 15, item 3), and a run that diverges says so (item 5). Every case is refused before a
simulation or solve begins, so the whole table takes a few seconds."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fwuav_drake.cli import main
from fwuav_drake.orbit import HoverOrbit, default_orbit, load_orbit, packaged_orbit_path, save_orbit

ORBIT = str(packaged_orbit_path("reference"))
#: Per command (its leading arguments), one refused case a line: ``FLAGS VALUES | message fragment``.
REFUSED = {
    "simulate": """
        --periods 0                                | --periods: expected an integer >= 1, got 0
        --periods 2.5                              | --periods: expected an integer, got '2.5'
        --steps-per-period -1                      | --steps-per-period: expected an integer >= 1
        --perturb-seed -1                          | --perturb-seed: expected an integer >= 0
        --perturb-scale nan                        | --perturb-scale: expected a finite number, got nan
        --slowdown 0                               | --slowdown: expected a number > 0
        --slowdown inf                             | --slowdown: expected a finite number
        --out {tmp}/out/                           | --out must name a .npz file, not a directory
        --out {tmp}/run.txt                        | --out must name a .npz file (ending in .npz)
        --periods 100000 --steps-per-period 1000   | above the limit of 10000000 steps""",
    "bench dynamics": """
        --problems 0                               | --problems: expected an integer >= 1
        --baseline-cap-s -1                        | --baseline-cap-s: expected a number > 0""",
    "orbit solve --out {tmp}/o.json": """
        --nodes 0                                  | --nodes: expected an integer >= 1
        --nodes 7                                  | --nodes 7 must divide --steps-per-period 100
        --steps-per-period 0                       | --steps-per-period: expected an integer >= 1
        --tolerance 0                              | --tolerance: expected a number > 0
        --max-iterations 0                         | --max-iterations: expected an integer >= 1
        --optimality-tolerance -1                  | --optimality-tolerance: expected a number > 0
        --feasibility-tolerance 0                  | --feasibility-tolerance: expected a number > 0
        --stall-window -1                          | --stall-window: expected an integer >= 0
        --stall-tolerance 0                        | --stall-tolerance: expected a number > 0
        --perturb 2                                | --perturb: expected a number >= 0 and <= 1
        --seed -1                                  | --seed: expected an integer >= 0
        -v 3                                       | --verbose: expected an integer >= 0 and <= 2""",
    f"orbit floquet {ORBIT}": """
        --steps-per-period 0                       | --steps-per-period: expected an integer >= 1""",
    "evaluate ics": """
        --n-base 0                                 | --n-base: expected an integer >= 1
        --n-base 100000000                         | n_base (base perturbation draws) must be an integer >= 1 and <= 100000
        --ic-seed -1                               | --ic-seed: expected an integer >= 0""",
    "evaluate policy --variant reference --policy zero --out {tmp}/e.npz --no-progress": """
        --n-ics 0                                  | --n-ics: expected an integer >= 1
        --n-ics 99999999                           | --n-ics 99999999 is more than the 12291 kept initial conditions
        --periods 0                                | --periods: expected an integer >= 1
        --steps-per-period 15                      | steps_per_period must be a positive multiple of 10
        --divergence-threshold -1                  | --divergence-threshold: expected a number >= 0
        --noise-scale 0                            | --noise-scale: expected a number > 0
        --seed -1                                  | --seed: expected an integer >= 0
        --chunk-size 0                             | --chunk-size: expected an integer >= 1
        --workers 0                                | --workers: expected an integer >= 1""",
    "evaluate report --eval A=x.npz --out {tmp}/r": """
        --trajectory A:-1                          | --trajectory expects NAME or NAME:RUN""",
    "expert dataset --n-ics 3 --seed 1 --out {tmp}/ds": """
        --n-ics 0                                  | --n-ics: expected an integer >= 1
        --seed -1                                  | --seed: expected an integer >= 0
        --workers 0                                | --workers: expected an integer >= 1
        --periods 0                                | --periods: expected an integer >= 1
        --target-pairs 0                           | --target-pairs: expected an integer >= 1
        --target-pairs -3                          | --target-pairs: expected an integer >= 1
        --n-zero -5                                | --n-zero: expected an integer >= 0
        --major-iterations 0                       | --major-iterations: expected an integer >= 1
        --steps-per-period 0                       | --steps-per-period: expected an integer >= 1
        --steps-per-period 15                      | steps_per_period must be a positive multiple of 10
        --feasibility-tolerance 0                  | --feasibility-tolerance: expected a number > 0""",
    "expert run": """
        --periods 0                                | --periods: expected an integer >= 1
        --seed -1                                  | --seed: expected an integer >= 0
        --state 1,2                                | --state: expected 18 finite comma-separated numbers, got 2""",
    "train bc --data {tmp}/nothing --out {tmp}/p.pt": """
        --seed -1                                  | --seed: expected an integer >= 0
        --hidden 0                                 | --hidden: expected an integer >= 1
        --epochs 0                                 | --epochs: expected an integer >= 1
        --iterations 0                             | --iterations: expected an integer >= 1
        --periods 0                                | --periods: expected an integer >= 1
        --directions 0                             | --directions: expected an integer >= 1
        --workers -1                               | --workers: expected an integer >= 0
        --mpc-steps-per-period 0                   | --mpc-steps-per-period: expected an integer >= 1
        --mpc-iterations 0                         | --mpc-iterations: expected an integer >= 1
        --periods 3                                | --periods sets the roll-outs of dagger/dart; bc has none
        --iterations 3                             | --iterations sets COIL's, DAgger's or DART's iterations; bc has none
        --workers 2                                | --workers runs expert labels of dagger/dart; bc has none
        --mpc-iterations 3                         | --mpc-iterations sets the expert or roll-outs of dagger/dart; bc has none""",
    "train dagger --data {tmp}/nothing --out {tmp}/p.pt": """
        --wind-max 0.1                             | --wind-max sets the disturbed plants: it needs --disturbed-plants
        --mass-range 0.1                           | --mass-range sets the disturbed plants: it needs --disturbed-plants
        --teacher knowing                          | --teacher sets the disturbed plants: it needs --disturbed-plants
        --disturbed-plants 0                       | --disturbed-plants: expected an integer >= 1""",
    "lab train coil --data {tmp}/nothing --out {tmp}/p.pt": """
        --alpha 1.5                                | --alpha: expected a number >= 0 and <= 1
        --steps-per-period 0                       | --steps-per-period: expected an integer >= 1
        --consequence-weight 1                     | --consequence-weight: expected a number > 1
        --integral-leak 0.1                        | --integral-leak sets the error integral: it needs --error-integral
        --steps-per-period 20                      | --steps-per-period sets the roll-outs or expert of dagger/dart; coil has none""",
    "lab train dagger --data {tmp}/nothing --out {tmp}/p.pt": """
        --alpha 0.5                                | --alpha is COIL's blending weight; dagger has none
        --frequency-range 0.02                     | --frequency-range sets the disturbed plants: it needs --disturbed-plants
        --consequence-weight 10                    | --consequence-weight weights the offline fits of bc/coil; dagger is not one
        --lead-head                                | --lead-head completes the state-feedback fits of bc/coil; dagger is not one""",
    "pipeline": "\n".join(["--seed -1 | --seed: expected an integer >= 0", "--workers 0 | --workers: expected an integer >= 1"]
                          + [f"{flag} 0 | {flag}: expected an integer >= 1" for flag in (
                              "--epochs", "--coil-iterations", "--dagger-iterations", "--dart-iterations",
                              "--rollout-directions", "--rollout-periods", "--mpc-steps-per-period",
                              "--mpc-iterations", "--eval-ics", "--eval-periods", "--noise-ics", "--noise-periods",
                              "--standin-ics", "--min-partial-pairs", "--orthogonality-periods")]),
}  # fmt: skip
CASES = [(command.split() + flags.split(), message.strip())
         for command, table in REFUSED.items()
         for flags, _, message in (line.partition("|") for line in table.strip().splitlines())]


@pytest.mark.parametrize("argv, message", CASES, ids=[" ".join(a[:2] + a[-2:]) for a, _ in CASES])
def test_every_numeric_flag_is_checked_before_any_work(argv, message, tmp_path, capsys):
    rc = main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    out, err = capsys.readouterr()
    assert rc == 2
    assert out == "" and err.count("\n") == 1, err  # one line, nothing on standard output
    assert message in err
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing was written


def test_given_mpc_settings_are_used_even_when_they_are_falsy_looking():
    """`_config` checks `is not None`: a given value is never replaced by the default."""
    import argparse

    from expert.commands.expert import _config
    from expert.mpc import MPCConfig

    cfg = _config(argparse.Namespace(solver="sqp", major_iterations=1, feasibility_tolerance=1e-9, steps_per_period=10))
    assert (cfg.major_iterations_limit, cfg.major_feasibility_tolerance, cfg.steps_per_period) == (1, 1e-9, 10)
    assert _config(argparse.Namespace(solver="sqp", major_iterations=None, feasibility_tolerance=None,
                                      steps_per_period=None)) == MPCConfig(solver="sqp")


# ---------------------------------------------------------------------------- orbit files ----
def _orbit_file(tmp_path, **changes):
    data = json.loads(packaged_orbit_path("reference").read_text())
    for key, value in changes.items():
        if key == "wind":
            data["model"]["wind"] = value
        elif key == "f":
            data["kinematics"]["f"] = data["frequency"] = value
        else:
            data[key] = value
    p = tmp_path / "orbit.json"
    p.write_text(json.dumps(data))
    return p


@pytest.mark.parametrize("changes, message", [
    ({"steps_per_period": 0}, "steps_per_period must be an integer >= 1"),
    ({"steps_per_period": -4}, "steps_per_period must be an integer >= 1"),
    ({"steps_per_period": 2.5}, "steps_per_period must be an integer, got 2.5"),
    ({"f": 1e9}, "flapping frequency f = 1000000000.0 Hz is outside the accepted 1..100 Hz"),
    ({"f": 0.01}, "outside the accepted 1..100 Hz"),
    ({"wind": [float("nan"), 0, 0]}, "model.wind must be three finite numbers"),
    ({"wind": [1.0, 0, 0]}, "an orbit is a hover in still air"),
    ({"variant": "foo"}, "variant 'foo' is not one of consistent, reference"),
])  # fmt: skip
def test_bad_orbit_files_are_refused_by_name(changes, message, tmp_path):
    with pytest.raises(ValueError, match="orbit file .* is invalid") as err:
        load_orbit(_orbit_file(tmp_path, **changes))
    assert message in str(err.value)


def test_the_shipped_orbits_are_inside_the_accepted_range():
    for variant in ("reference", "consistent"):
        assert 1.0 <= default_orbit(variant).frequency <= 100.0


def test_periods_and_steps_must_be_whole_numbers_in_the_api(reference_orbit):
    from fwuav_drake.integrators import simulate_model

    model = reference_orbit.model()
    with pytest.raises(ValueError, match="periods must be an integer, got 2.5"):
        simulate_model(model, reference_orbit.X0, periods=2.5, steps_per_period=10)
    with pytest.raises(ValueError, match="steps_per_period must be an integer >= 1"):
        simulate_model(model, reference_orbit.X0, periods=1, steps_per_period=0)
    with pytest.raises(ValueError, match="steps_per_period must be an integer >= 1"):
        reference_orbit.reference_states(steps_per_period=0)
    from expert.floquet import floquet_analysis

    with pytest.raises(ValueError, match="steps_per_period must be an integer >= 1"):
        floquet_analysis(reference_orbit, steps_per_period=0)


def test_an_empty_evaluation_set_is_refused_in_words(reference_orbit):
    from learn.evaluation import ClosedLoopConfig, ZeroPolicy, evaluation_initial_conditions, run_evaluation

    empty = evaluation_initial_conditions(reference_orbit, n_base=1).select(np.zeros(0, int))
    with pytest.raises(ValueError, match="no initial conditions to evaluate: the set is empty"):
        run_evaluation(ZeroPolicy(), reference_orbit, empty, ClosedLoopConfig(periods=1), progress=False)
    with pytest.raises(ValueError, match="asked for, but the set holds only 13"):
        evaluation_initial_conditions(reference_orbit, n_base=1).subsample(14)


# ------------------------------------------------------------------------------ divergence ----
def _strict(text: str):
    def refuse(name):
        raise AssertionError(f"bare {name} in the JSON")

    return json.loads(text, parse_constant=refuse)


def test_a_diverging_simulation_says_so_with_strict_json(reference_orbit, tmp_path, capsys):
    X0 = np.array(reference_orbit.X0)
    X0[15] = 1e3  # Omega_x = 1000 rad/s: the integration goes non-finite within a few steps
    fast = HoverOrbit(variant=reference_orbit.variant, kinematics=reference_orbit.kinematics, X0=X0,
                      morphology=reference_orbit.morphology, abdomen=reference_orbit.abdomen,
                      scales=reference_orbit.scales, steps_per_period=reference_orbit.steps_per_period)
    path = save_orbit(fast, tmp_path / "spinning.json")
    rc = main(["simulate", "--orbit", str(path), "--periods", "2", "--steps-per-period", "20",
               "--out", str(tmp_path / "run.npz")])
    out, err = capsys.readouterr()
    assert rc == 3
    summary = _strict(out)
    step = summary["diverged_step"]
    assert summary["status"] == "diverged" and isinstance(step, int) and 1 <= step <= 40
    assert err.count("\n") == 1 and f"the state is not finite from step {step} " in err
    with np.load(tmp_path / "run.npz") as z:
        X = z["X"]
        meta = _strict(str(z["metadata"]))
    assert np.all(np.isfinite(X[:step])) and not np.all(np.isfinite(X[step]))  # the step named is the first
    assert meta["status"] == "diverged" and meta["diverged_step"] == step
    assert None in summary["period_end_weighted_error"]  # NaN written as null


def test_a_finite_simulation_reports_ok(capsys, tmp_path):
    rc = main(["simulate", "--variant", "reference", "--periods", "1", "--steps-per-period", "10",
               "--out", str(tmp_path / "ok.npz")])
    out, err = capsys.readouterr()
    summary = _strict(out)
    assert rc == 0 and summary["status"] == "ok" and summary["diverged_step"] is None and err == ""
    assert summary["out"] == str(tmp_path / "ok.npz") and (tmp_path / "ok.npz").is_file()
    assert all(math.isfinite(e) for e in summary["period_end_weighted_error"])


# ---------------------------------------------------------------------------- checkpoints ----
class _Payload:
    """Unpickling this would call print (a stand-in for any code a crafted file could run)."""

    def __reduce__(self):
        return (print, ("the checkpoint ran code",))


def test_a_malicious_checkpoint_is_refused_in_one_line_naming_the_file(tmp_path, capsys):
    import pickle

    path = tmp_path / "evil.pt"
    path.write_bytes(pickle.dumps({"format": "fwuav-policy", "payload": _Payload()}, protocol=2))
    rc = main(["policy", "info", str(path)])
    out, err = capsys.readouterr()
    assert rc == 2 and out == "" and "ran code" not in out + err
    assert err == f"fwuav policy: error: not a policy checkpoint (or corrupt): {path}\n"
