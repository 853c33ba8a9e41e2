"""The MPC expert and a disturbed plant (issue 19): the data-set generator flies a disturbed plant
with the nominal MPC, and an expert can predict with the disturbed plant (the teacher of a policy
with an error integral)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from expert.expert_policy import ExpertPolicy
from expert.mpc import MPCConfig, MPCProblem, cached_problem
from expert.mpc_dataset import generate_dataset, load_dataset
from fwuav_drake.closed_loop_period import PeriodSettings, advance_period
from fwuav_drake.disturbances import Disturbance, PlantPerturbation

FAST = MPCConfig(solver="sqp", major_iterations_limit=8, steps_per_period=20, major_feasibility_tolerance=0.05,
                 max_defect=0.05)
WIND = Disturbance(wind=(0.1, 0.0, 0.0), parameters=PlantPerturbation(thorax_mass=1.03))


@pytest.fixture(scope="module")
def windy(reference_orbit, tmp_path_factory):
    out = tmp_path_factory.mktemp("windy") / "ds"
    generate_dataset(orbit=reference_orbit, out=out, config=FAST, n_ics=3, seed=3, periods=2, n_zero=2,
                     progress=False, plant_disturbance=WIND)
    return out


def test_the_data_set_of_a_disturbed_plant_is_flown_on_it(reference_orbit, windy):
    out = windy
    ds = load_dataset(out)
    assert ds.manifest["plant_disturbance"] == WIND.to_dict()
    plant, nominal = WIND.plant_model(reference_orbit.model()), reference_orbit.model()
    as_given = PeriodSettings(steps_per_period=FAST.steps_per_period, zero_sum_projection=False, clip=False)
    loop = {"reference_state": reference_orbit.X0, "scales": reference_orbit.scales}
    for i in range(2):
        sh = np.load(out / "shards" / f"ic_{i:06d}.npz")
        X0, u = sh["period_states"][:1], sh["slopes"][:1]
        on_plant = advance_period(plant, X0, np.zeros((1, 6)), period_index=0, settings=as_given, slopes=u, **loop).X
        on_nominal = advance_period(nominal, X0, np.zeros((1, 6)), period_index=0, settings=as_given, slopes=u, **loop).X
        np.testing.assert_array_equal(sh["period_states"][1], on_plant[0])
        assert np.max(np.abs(on_plant - on_nominal)) > 1e-6
        assert json.loads(str(sh["settings"]))["plant_disturbance"] == WIND.to_dict()
    # the same directory with the nominal plant is another run: refused by name
    with pytest.raises(ValueError, match="different 'plant_disturbance'"):
        generate_dataset(orbit=reference_orbit, out=out, config=FAST, n_ics=3, seed=3, periods=2, n_zero=2,
                         progress=False)
    from learn.demonstrations import load_training_set

    assert load_training_set(out).metadata["expert_dataset"]["plant_disturbance"] == WIND.to_dict()


def test_an_expert_knowing_the_disturbance_predicts_with_the_disturbed_plant(reference_orbit):
    nominal = ExpertPolicy(orbit=reference_orbit, config=FAST)
    knowing = nominal.knowing(WIND)
    assert knowing.name == "mpc-expert knowing " + WIND.describe() and knowing.config == FAST
    p = cached_problem(reference_orbit, FAST.to_dict(), knowing.model_disturbance)
    assert p.model.describe() == WIND.plant_model(reference_orbit.model()).describe()
    assert nominal.knowing(Disturbance()).model_disturbance is None  # a zero disturbance is the nominal expert
    # the horizon cost of the same slopes is the disturbed plant's: the prediction really uses it
    s = np.zeros(120)
    assert p.horizon_cost(reference_orbit.X0, s) != MPCProblem(reference_orbit, FAST).horizon_cost(reference_orbit.X0, s)
    with pytest.raises(ValueError, match="beats at .* the orbit at"):
        nominal.knowing(Disturbance(parameters=PlantPerturbation(frequency=1.02)))
    with pytest.raises(TypeError, match="model_disturbance must be a Disturbance"):
        ExpertPolicy(orbit=reference_orbit, model_disturbance={"wind": [0.1, 0, 0]})


def test_train_and_evaluate_a_policy_with_an_error_integral_from_the_command_line(windy, tmp_path, capsys):
    from fwuav_drake.cli import main
    from learn.checkpoints import read_policy_metadata

    out = tmp_path / "p.pt"
    base = ["lab", "train", "bc", "--data", str(windy), "--hidden", "3", "--epochs", "2", "--no-progress", "--out", str(out)]
    assert main(base + ["--error-integral", "position"]) == 0
    meta = read_policy_metadata(out)
    assert meta["error_integral"] == {"channels": [0, 1, 2], "leak": 0.0} and meta["architecture"]["n_inputs"] == 15
    capsys.readouterr()
    ev = tmp_path / "e.npz"
    assert main(["evaluate", "policy", "--policy", str(out), "--out", str(ev), "--n-ics", "2", "--periods", "2",
                 "--no-progress", "--wind", "0.05,0,0"]) == 0
    capsys.readouterr()
    for flags, words in [(["--disturbed-plants", "2"], "--disturbed-plants sets DAgger's roll-out plants"),
                         (["--error-integral", "0,12"], "entries 0..11"),
                         (["--error-integral", "position", "--integral-leak", "1"], "leak must be in [0, 1)"),
                         (["--label-radius", "3"], "--label-radius selects the DAgger roll-out states"),
                         (["--label-radius", "0"], "--label-radius")]:
        assert main(base + flags) == 2
        err = capsys.readouterr().err
        assert words in err and err.count("\n") == 1, err
    dagger = ["lab", "train", "dagger", "--data", str(windy), "--no-progress", "--out", str(tmp_path / "never.pt"),
              "--disturbed-plants", "2"]
    for flags, words in [(["--frequency-range", "1"], "frequency_range must be below 1"),
                         (["--frequency-range", "0.02", "--teacher", "knowing"], "train frequency errors with --teacher nominal")]:
        assert main(dagger + flags) == 2  # refused before any label
        err = capsys.readouterr().err
        assert words in err and err.count("\n") == 1, err
    assert not (tmp_path / "never.pt").exists()
