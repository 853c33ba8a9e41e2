"""``fwuav lab ...``: the unadopted work's command line. Its recipes exist only under ``fwuav lab
pipeline`` (the shipped table is what the results use), and its training options go through the one
training path of ``fwuav train``."""
from __future__ import annotations

import json
from pathlib import Path

import learn.recipes
from fwuav_drake.cli import main


def test_lab_recipes_run_only_under_fwuav_lab_pipeline(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.setattr(learn.recipes, "RECIPES", dict(learn.recipes.RECIPES))  # the lab's registration stays here
    args = ["--tiny", "--variant", "reference", "--methods", "bc", "--recipe", "smooth-4x-data",
            "--workdir", str(tmp_path / "w"), "--no-progress"]
    assert main(["pipeline", *args]) == 2
    assert "unknown recipe 'smooth-4x-data'" in capsys.readouterr().err
    assert main(["lab", "pipeline", *args]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert [s["name"] for s in summary["stages"]][1:5] == ["smooth-4x-data/data", "smooth-4x-data/train-bc",
                                                           "smooth-4x-data/eval-bc", "smooth-4x-data/noise-bc"]


def test_lab_train_uses_the_first_order_trainer_through_the_one_training_path(tmp_path: Path, capsys) -> None:
    import numpy as np

    from learn.checkpoints import read_policy_metadata
    from learn.demonstrations import Demonstrations, save_demonstrations

    rng = np.random.default_rng(0)
    demos = Demonstrations(inputs=rng.normal(size=(60, 12)), targets=rng.normal(size=(60, 60)),
                           metadata={"variant": "reference"})
    data = save_demonstrations(demos, tmp_path / "d.npz")
    out = tmp_path / "p.pt"
    assert main(["lab", "train", "bc", "--data", str(data), "--trainer", "adam", "--epochs", "2", "--hidden", "3",
                 "--out", str(out), "--no-progress"]) == 0
    capsys.readouterr()
    assert read_policy_metadata(out)["hyperparameters"]["trainer"]["trainer"] == "adam"
    # the shipped command has no such option
    assert main(["train", "bc", "--data", str(data), "--trainer", "adam", "--out", str(out)]) == 2
    assert "unrecognized arguments: --trainer" in capsys.readouterr().err
