"""Adding a recipe is one definition (``learn/recipes.py``, issue 28): a recipe defined here, in the
test, runs through a tiny pipeline and through ``fwuav train --recipe`` with no other change, and
both build the same learner (one builder, :meth:`learn.recipes.Recipe.learner`)."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

import learn.recipes
from fwuav_drake.cli import main
from learn.recipes import RECIPES, Recipe, register_recipe

#: The recipe of this test: the paper's algorithms, every method flying the mean of two networks of 5 units.
PAIR = Recipe("test-pair-of-5", "two networks of 5 hidden units per method", ensemble=2, hidden=5)


@pytest.fixture
def with_pair(monkeypatch):
    monkeypatch.setattr(learn.recipes, "RECIPES", dict(RECIPES))  # registered for this test only
    return register_recipe(PAIR)


def test_a_recipe_defined_here_runs_a_tiny_pipeline_and_fwuav_train(with_pair, tmp_path: Path, capsys) -> None:
    import torch

    from learn.checkpoints import load_policy, read_policy_metadata

    work = tmp_path / "work"
    assert main(["pipeline", "--tiny", "--variant", "reference", "--methods", "bc,coil", "--recipe", PAIR.name,
                 "--workdir", str(work), "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    stages = [s["name"] for s in summary["stages"]]
    assert stages == ["orbit", *PAIR.stages(["bc", "coil"]), "orthogonality", "report"]
    assert stages[1:8] == [f"{PAIR.name}/{s}" for s in ("data", "train-bc", "train-coil", "eval-bc", "eval-coil",
                                                         "noise-bc", "noise-coil")]
    base = work / "reference" / PAIR.name
    for method in ("bc", "coil"):
        meta = read_policy_metadata(base / f"train-{method}" / "policy.pt")
        assert meta["ensemble_members"] == 2 and meta["architecture"]["hidden"] == 5
        assert meta["hyperparameters"]["recipe"] == PAIR.name
    results = json.loads((work / "report" / "reference" / "results.json").read_text())
    assert list(results["methods"]) == [f"BC ({PAIR.name})", f"COIL ({PAIR.name})"]
    # fwuav train --recipe builds the same learner: on the stage's data, seed and epochs, the same weights
    out = tmp_path / "bc.pt"
    assert main(["train", "bc", "--recipe", PAIR.name, "--data", str(base / "data" / "demonstrations.npz"),
                 "--epochs", "3", "--seed", "0", "--out", str(out), "--no-progress"]) == 0
    capsys.readouterr()
    ours, theirs = load_policy(out), load_policy(base / "train-bc" / "policy.pt")
    assert ours.ensemble_members == 2 and ours.hyperparameters["recipe"] == PAIR.name
    for a, b in zip(ours.network.parameters(), theirs.network.parameters(), strict=True):
        assert torch.equal(a, b)
    # a size other than the recipe's is refused in one line
    assert main(["train", "bc", "--recipe", PAIR.name, "--data", str(base / "data" / "demonstrations.npz"),
                 "--hidden", "7", "--out", str(tmp_path / "no.pt")]) == 2
    assert capsys.readouterr().err.strip().endswith(f"recipe {PAIR.name!r} sets 5 hidden units, not 7")


def test_a_recipe_is_checked_when_it_is_registered(with_pair) -> None:
    with pytest.raises(ValueError, match=f"recipe {PAIR.name!r} is already another recipe"):
        register_recipe(Recipe(PAIR.name, "another"))
    with pytest.raises(ValueError, match="takes its data from 'nowhere', which is no recipe"):
        register_recipe(Recipe("orphan", "x", data_from="nowhere"))
    assert register_recipe(PAIR) is PAIR  # the same definition again is no change


def test_a_recipe_whose_coil_reads_pipeline_stages_is_refused_by_train_in_one_line(tmp_path: Path, capsys) -> None:
    from learn.demonstrations import Demonstrations, save_demonstrations
    import numpy as np

    rng = np.random.default_rng(0)
    demos = Demonstrations(inputs=rng.normal(size=(40, 12)) * 2, targets=rng.normal(size=(40, 60)),
                           metadata={"variant": "reference"})
    data = save_demonstrations(demos, tmp_path / "d.npz")
    assert main(["train", "coil", "--recipe", "smooth-ensemble-edge", "--data", str(data),
                 "--out", str(tmp_path / "no.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "COIL also trains on the recipe's DAgger run's aggregated data" in err
    assert "'fwuav pipeline --recipe smooth-ensemble-edge' makes them" in err
    assert not (tmp_path / "no.pt").exists()
