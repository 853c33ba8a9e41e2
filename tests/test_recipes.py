"""Named recipes (``learn/recipes.py``) in ``fwuav pipeline`` and ``fwuav train``.

The paper's recipe must leave every stage key as it was before recipes existed (the keys are
pinned below, computed by the pipeline at commit 4bccba5, before this change), another recipe runs
on its own data set (checked against the data set's manifest) and reports rows
``"<method> (<recipe>)"``; the MPC settings a recipe gives the expert are checked on the objects
the pipeline and ``fwuav train`` build.
"""
from __future__ import annotations

import hashlib
import io
import json
import shutil
from pathlib import Path

import pytest

from fwuav_drake.cli import main

#: SHA-256 of the stage keys (and the data stages' settings, whose keys held an absolute path, written
#: ``<DATA>``; since issue 28 they hold no path, and the test puts the old entry back to compare the rest) that the pipeline computed at commit 4bccba5 for the three presets (see ``_captured_keys``),
#: the report and the reference orbit stage excluded: the reference variant's default orbit became
#: ``reference-cg4`` on purpose (docs/decisions.md), so its orbit stage re-runs once.
PAPER_STAGE_KEYS_AT_4BCCBA5 = "762bec5975dc88c86ad1c578a29bbc62833196f59d335fc8ae7b0f193755cb6d"
#: The reference orbit stage's key at 4bccba5 (the verbatim orbit), which must no longer match.
REFERENCE_ORBIT_KEY_AT_4BCCBA5 = "6d56fa38e6a213619dad3a83ae4a25bdd685e596a285c140c4b8d4bfcfabd993"
#: The report stage's keys at 4bccba5, per preset. Its settings have since gained ``"layout": 2`` (the report
#: writes its data folder and has a data-set expert column, so an old report is rebuilt, in seconds); without
#: that entry the key is the old one.
PAPER_REPORT_KEYS_AT_4BCCBA5 = {
    "full": {"consistent/report": "2540275152649c7b002434b07d16916d5fc30b50e668a845845f152c649cd118",
             "reference/report": "6d43231f56237b825c77721584a48fdb8fb7207e4223651c0543930a1594510b"},
    "quick": {"consistent/report": "b9e687b5b15293cf964e8b0457683fc64c584feeebe51714b18d3f132722462e"},
    "tiny": {"reference/report": "7400059fbe21c21ac3b3ba9a1b0aa391ee019fcef60fc865187b9f86449b097a"},
}
SMOOTH = "smooth-expert"
EDGE_RECIPE = "smooth-ensemble-edge"
LEAD_RECIPE = "lead-head"


def _captured_keys(root: Path, monkeypatch, report_args: dict | None = None) -> dict[str, dict[str, object]]:
    """The key of every stage (for a data stage: its settings, the data root written ``<DATA>``) that
    ``Pipeline.run`` computes for the full, quick and tiny presets of the paper's recipe. No stage
    runs: the cache returns a record whose output digest names the stage, so each key depends only
    on the pipeline's own settings. The data sets are fake manifests with one fixed shard record."""
    from learn.pipeline import PRESETS, PipelineConfig, driver
    from learn.pipeline.stage_cache import StageCache

    real_key, current = StageCache.key, {}

    def key(name, variant, settings, inputs):  # the report's key arguments, to check what changed in it
        if name == "report" and report_args is not None:
            report_args[f"{current['mode']}:{variant}"] = (name, variant, dict(settings), inputs)
        return real_key(name, variant, settings, inputs)

    monkeypatch.setattr(StageCache, "key", staticmethod(key))
    for v in ("consistent", "reference"):
        (root / v).mkdir(parents=True, exist_ok=True)
        (root / v / "manifest.json").write_text(json.dumps(
            {"shards": {"ic_000000.npz": {"ic_index": 0, "sha256": "0" * 64}}, "complete": True, "mpc": {}}))
    monkeypatch.setattr(driver, "evaluation_set", lambda orbit, n: [0] * 12291)
    configs = {"full": PipelineConfig(**PRESETS["full"], variants=("consistent", "reference"), data_dir=str(root)),
               "quick": PipelineConfig(**PRESETS["quick"], data_dir=str(root)),
               "tiny": PipelineConfig(**PRESETS["tiny"], variants=("reference",), data_dir=str(root))}
    out: dict[str, dict[str, object]] = {}
    for mode, cfg in configs.items():
        current["mode"] = mode
        p, got = driver.Pipeline(cfg, root / "work", stream=io.StringIO()), {}

        def fake_run(*, variant, name, counter, record_dir, key, settings, outputs, fn, out_dir=None, force=False,
                     got=got):
            s = json.loads(json.dumps(settings, default=str).replace(str(root), "<DATA>"))
            if name.endswith("data"):  # keyed by content since issue 28: the directory left the settings
                assert "data_dir" not in s and str(root) not in json.dumps(settings, default=str)
                s["data_dir"] = f"<DATA>/{variant}"  # what the pinned settings held; nothing else changed
            got[f"{variant}/{name}"] = s if name.endswith("data") else key
            return {"digests": {"out": f"digest-of-{variant}-{name}"}, "info": {"source": "committed-complete"}}

        p.cache.run = fake_run
        p._orbit = lambda v: None
        p.run()
        out[mode] = got
    return out


def test_paper_recipe_keeps_every_stage_key(tmp_path: Path, monkeypatch) -> None:
    from learn.pipeline.stage_cache import StageCache

    report_args: dict = {}
    keys = _captured_keys(tmp_path, monkeypatch, report_args)
    monkeypatch.undo()  # the real StageCache.key again
    stages = {m: {s: v for s, v in k.items() if not s.endswith("/report") and s != "reference/orbit"}
              for m, k in keys.items()}
    assert all(k["reference/orbit"] != REFERENCE_ORBIT_KEY_AT_4BCCBA5 for k in keys.values() if "reference/orbit" in k)
    assert hashlib.sha256(json.dumps(stages, sort_keys=True).encode()).hexdigest() == PAPER_STAGE_KEYS_AT_4BCCBA5
    for mode, reports in PAPER_REPORT_KEYS_AT_4BCCBA5.items():
        for stage, old in reports.items():
            name, variant, settings, inputs = report_args[f"{mode}:{stage.split('/')[0]}"]
            assert settings.pop("layout") == 2 and keys[mode][stage] != old
            assert StageCache.key(name, variant, settings, inputs) == old
    assert len(keys["full"]) == 2 * 16  # orbit, data, 4 x train, eval, noise, orthogonality, report


def test_unknown_or_repeated_recipe_is_refused_in_one_line(capsys) -> None:
    from learn.pipeline import PipelineConfig

    with pytest.raises(ValueError, match=r"^unknown recipe 'edge-data' \(known: paper, smooth-expert, smooth-ensemble, smooth-ensemble-edge, lead-head, envelope\)$"):
        PipelineConfig(recipes=("paper", "edge-data"))
    with pytest.raises(ValueError, match="recipe 'paper' given twice"):
        PipelineConfig(recipes=("paper", "paper"))
    assert main(["pipeline", "--tiny", "--recipe", "paper,edge-data", "--workdir", "/nonexistent/never-made"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["fwuav pipeline: error: unknown recipe 'edge-data' (known: paper, smooth-expert, smooth-ensemble, smooth-ensemble-edge, lead-head, envelope)"]
    assert not Path("/nonexistent/never-made").exists()
    # the configuration of a run with recipes round-trips; the paper's alone is not written (old records stay valid)
    c = PipelineConfig(recipes=("paper", SMOOTH))
    assert PipelineConfig.from_dict(json.loads(json.dumps(c.to_dict()))) == c
    assert "recipes" not in PipelineConfig().to_dict()


def test_the_recipe_gives_its_mpc_settings_to_the_data_set_and_the_interactive_expert() -> None:
    from expert.expert_policy import ExpertPolicy
    from expert.mpc import MPCConfig
    from fwuav_drake.orbit import default_orbit
    from learn.pipeline import PRESETS, PipelineConfig
    from learn.pipeline.interactive_expert import expert_label, interactive_expert, mpc_config
    from learn.recipes import PAPER, RECIPES

    smooth = RECIPES[SMOOTH]
    assert mpc_config(PipelineConfig(), PAPER) == MPCConfig()
    assert mpc_config(PipelineConfig(), smooth) == MPCConfig(slope_effort_weight=1e-3)
    quick = mpc_config(PipelineConfig(**PRESETS["quick"]), smooth)  # the quick reductions apply on top
    assert (quick.slope_effort_weight, quick.steps_per_period, quick.major_iterations_limit) == (1e-3, 20, 5)
    with interactive_expert(default_orbit("consistent"), "mpc", PipelineConfig(), recipe=smooth) as expert:
        assert isinstance(expert, ExpertPolicy) and expert.config.slope_effort_weight == 1e-3
        assert expert.name == "mpc-expert (slope_effort_weight 0.001)"  # recorded in the learner's hyperparameters
    assert ExpertPolicy(orbit=default_orbit("consistent")).name == "mpc-expert"  # the paper's: as before
    assert expert_label("mpc", PipelineConfig(), PAPER) == "MPC expert (default settings)"
    assert expert_label("mpc", PipelineConfig(), smooth) == "MPC expert (default settings, slope_effort_weight 0.001)"
    # the data set's generation command names the flag
    assert smooth.dataset_flags() == " --slope-effort-weight 0.001" and PAPER.dataset_flags() == ""


def test_a_data_set_must_match_its_recipe(tmp_path: Path, capsys) -> None:
    from learn.pipeline import REPO_DATA, PipelineConfig
    from learn.pipeline.driver import Pipeline
    from learn.recipes import PAPER, RECIPES, check_dataset_recipe

    smooth_set, paper_set = REPO_DATA / "consistent-smooth-expert", REPO_DATA / "consistent"
    if not (smooth_set / "manifest.json").exists() or not (paper_set / "manifest.json").exists():
        pytest.skip("no committed consistent data sets in this checkout")
    read = lambda d: json.loads((d / "manifest.json").read_text())  # noqa: E731
    check_dataset_recipe(read(smooth_set), RECIPES[SMOOTH], smooth_set)
    check_dataset_recipe(read(paper_set), PAPER, paper_set)
    with pytest.raises(ValueError, match="its MPC slope_effort_weight is 0.0, the recipe's is 0.001"):
        check_dataset_recipe(read(paper_set), RECIPES[SMOOTH], paper_set)
    with pytest.raises(ValueError, match="does not belong to the recipe 'paper'"):
        check_dataset_recipe(read(smooth_set), PAPER, smooth_set)
    # a data directory named for the recipe but made by the paper's expert: refused before any stage runs
    fake = tmp_path / "data"
    fake.mkdir()
    (fake / "consistent-smooth-expert").mkdir()
    shutil.copy(paper_set / "manifest.json", fake / "consistent-smooth-expert" / "manifest.json")
    work = tmp_path / "work"
    with pytest.raises(ValueError, match="consistent-smooth-expert does not belong to the recipe 'smooth-expert'"):
        Pipeline(PipelineConfig(recipes=(SMOOTH,), data_dir=str(fake)), work).run()
    assert not (work / "consistent").exists()
    assert main(["pipeline", "--recipe", SMOOTH, "--data-dir", str(fake), "--workdir", str(work), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "its MPC slope_effort_weight is 0.0, the recipe's is 0.001" in err[0]
    # a full run without a recipe's data set names the command that makes it, also before any stage
    with pytest.raises(FileNotFoundError, match="--slope-effort-weight 0.001 --out .*reference-smooth-expert'$"):
        Pipeline(PipelineConfig(variants=("reference",), recipes=(SMOOTH,), data_dir=str(fake)), work).run()
    assert not (work / "reference").exists()


def test_a_recipe_with_more_data_names_its_size_in_the_key_the_command_and_the_check(tmp_path: Path, monkeypatch) -> None:
    from learn.pipeline import PipelineConfig
    from learn.pipeline.driver import Pipeline
    import learn.recipes
    from lab.recipes import SMOOTH_4X_DATA, register_lab_recipes
    from learn.recipes import RECIPES, Recipe, check_dataset_recipe

    monkeypatch.setattr(learn.recipes, "RECIPES", dict(RECIPES))  # the lab's recipes join for this test only
    register_lab_recipes()
    big, smooth = SMOOTH_4X_DATA, RECIPES[SMOOTH]
    # the size enters the stage keys (so its stages never reuse the smooth-expert ones); smooth-expert's
    # key settings are as they were before recipes could set a size
    assert big.key_settings()["recipe"]["dataset"] == {"target_pairs": 5148, "n_zero": 1200}
    assert smooth.key_settings() == {"recipe": {"name": SMOOTH, "mpc": {"slope_effort_weight": 1e-3}}}
    assert big.mpc_config() == smooth.mpc_config()
    header = {"mpc": {"slope_effort_weight": 1e-3}, "target_pairs": 5148, "n_zero_pairs": 1200}
    check_dataset_recipe(header, big, "x")
    check_dataset_recipe(header, smooth, "x")  # smooth-expert sets no size: a larger set of its draws is its kind
    with pytest.raises(ValueError, match=r"^expert data set x does not belong to the recipe 'smooth-4x-data': its "
                                         r"target_pairs is 1287, the recipe's is 5148$"):
        check_dataset_recipe(dict(header, target_pairs=1287), big, "x")
    with pytest.raises(ValueError, match="its n_zero_pairs is 300, the recipe's is 1200"):
        check_dataset_recipe(dict(header, n_zero_pairs=300), big, "x")
    for bad in ((("target_pairs", -1),), (("target_pairs", 2.5),), (("n_ics", 10),), (("n_zero", True),)):
        with pytest.raises(ValueError, match="unknown or invalid data-set settings"):
            Recipe("bad", "bad", dataset=bad)
    # a full run without its data set names the whole generation command, size included
    with pytest.raises(FileNotFoundError, match=r"--seed 0 --target-pairs 5148 --n-zero 1200 --slope-effort-weight "
                                                r"0.001 --out .*reference-smooth-4x-data'$"):
        Pipeline(PipelineConfig(variants=("reference",), recipes=("smooth-4x-data",), data_dir=str(tmp_path)),
                 tmp_path / "work").run()


def test_tiny_pipeline_with_two_recipes_reports_both_rows_on_their_own_data(tmp_path: Path, capsys) -> None:
    from learn.checkpoints import read_policy_metadata

    work = tmp_path / "work"
    args = ["pipeline", "--tiny", "--variant", "reference", "--methods", "bc", "--workdir", str(work), "--no-progress"]
    # a robustness result where `fwuav evaluate robustness --out` puts it: the report adds its table
    robust = {"format": "fwuav-robustness", "variant": "reference", "divergence_threshold": None, "expert": None,
              "settings": {"n_hardest": 1, "n_spread": 1, "periods": 3, "expert_n_ics": 0, "expert_periods": 1},
              "conditions": [{"name": "wind x", "label": "wind (0.1, 0, 0) m/s", "results": {"BC": {
                  "n_runs": 2, "periods": 3, "diverged": 0, "first_divergence_period": None,
                  "median_final_error": 0.25, "worst_final_error_non_diverged": 0.5}}}]}
    (work / "reference" / "robustness").mkdir(parents=True)
    (work / "reference" / "robustness" / "robustness.json").write_text(json.dumps(robust))
    assert main(args + ["--recipe", "paper", "--recipe", SMOOTH]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    names = [s["name"] for s in summary["stages"]]
    assert names == ["orbit", "data", "train-bc", "eval-bc", "noise-bc", f"{SMOOTH}/data", f"{SMOOTH}/train-bc",
                     f"{SMOOTH}/eval-bc", f"{SMOOTH}/noise-bc", "orthogonality", "report"]
    base = work / "reference"
    # each recipe its own data directory: data/expert/<variant> and data/expert/<variant>-<recipe>
    paper_data = json.loads((base / "data" / "data.json").read_text())
    smooth_data = json.loads((base / SMOOTH / "data" / "data.json").read_text())
    assert Path(paper_data["data_dir"]).name == "reference"
    assert Path(smooth_data["data_dir"]).name == "reference-smooth-expert"
    # the tiny preset labels with the stand-in LQR expert, which has no MPC settings: said so
    assert any(w.startswith(f"reference: [{SMOOTH}] the stand-in LQR expert labelled") for w in summary["warnings"])
    results = json.loads((work / "report" / "reference" / "results.json").read_text())
    assert list(results["methods"]) == ["BC", f"BC ({SMOOTH})"]
    assert results["methods"][f"BC ({SMOOTH})"]["recipe"] == SMOOTH
    assert results["methods"]["BC"]["metrics"]["n_runs"] == results["methods"][f"BC ({SMOOTH})"]["metrics"]["n_runs"] == 6
    text = (work / "report" / "reference" / "report.md").read_text()
    assert "\n| BC | " in text and f"\n| BC ({SMOOTH}) | " in text and f"  - `{SMOOTH}`: " in text
    assert "| wind x | BC | 2 x 3 | 0 | - | 0.25 | 0.5 |" in text and results["robustness"] == robust
    # the checkpoint records the recipe; the paper's records none (as before recipes existed)
    assert read_policy_metadata(base / SMOOTH / "train-bc" / "policy.pt")["hyperparameters"]["recipe"] == SMOOTH
    assert "recipe" not in read_policy_metadata(base / "train-bc" / "policy.pt")["hyperparameters"]
    # the published folder as it is committed: the report data and the stage records, nothing else
    published = work / "report" / "reference"
    rendered = {f: (published / f).read_bytes() for f in ("report.md", "results.json", "performance.png",
                                                          "noise_boxplot.png", "orthogonality.png")}
    committed = tmp_path / "committed"
    shutil.copytree(published / "report_data", committed / "report_data")
    shutil.copy(published / "pipeline_stages.json", committed / "pipeline_stages.json")
    # the paper's recipe alone afterwards: its stages are all reused, only the report is rebuilt
    assert main(args) == 0
    again = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {s["name"] for s in again["stages"] if s["status"] == "run"} == {"report"}
    assert list(json.loads((work / "report" / "reference" / "results.json").read_text())["methods"]) == ["BC"]
    # the two-recipe report regenerates byte for byte from the committed-style files, without the stage cache
    shutil.rmtree(work)
    assert main(["report", "--results", str(committed)]) == 0
    capsys.readouterr()
    for f, content in rendered.items():
        assert (committed / f).read_bytes() == content, f


def test_train_takes_the_recipe_or_the_weight_for_its_expert(tmp_path: Path, capsys, monkeypatch) -> None:
    import learn.algorithms
    from learn.checkpoints import read_policy_metadata
    from learn.pipeline import REPO_DATA

    smooth_set, paper_set = REPO_DATA / "consistent-smooth-expert", REPO_DATA / "consistent"
    if not (smooth_set / "manifest.json").exists() or not (paper_set / "manifest.json").exists():
        pytest.skip("no committed consistent data sets in this checkout")

    class Stop(Exception):
        pass

    seen = []

    def capture(**kw):
        seen.append(kw["expert"])
        raise Stop

    monkeypatch.setitem(learn.algorithms.ALGORITHMS, "dagger", capture)
    for flags in (["train", "dagger", "--recipe", SMOOTH], ["lab", "train", "dagger", "--slope-effort-weight", "1e-3"]):
        with pytest.raises(Stop):
            main(flags + ["--data", str(smooth_set), "--out", str(tmp_path / "d.pt")])
    assert [e.config.slope_effort_weight for e in seen] == [1e-3, 1e-3]
    monkeypatch.undo()
    # refused in one line: the data set of another recipe, a weight for a learner without an expert, both flags
    out = str(tmp_path / "p.pt")
    assert main(["train", "bc", "--data", str(paper_set), "--out", out, "--recipe", SMOOTH]) == 2
    assert "does not belong to the recipe 'smooth-expert'" in capsys.readouterr().err
    assert main(["lab", "train", "bc", "--data", str(smooth_set), "--out", out, "--slope-effort-weight", "1e-3"]) == 2
    assert "bc has none" in capsys.readouterr().err
    assert main(["lab", "train", "dagger", "--data", str(smooth_set), "--out", out, "--recipe", SMOOTH,
                 "--slope-effort-weight", "1e-3"]) == 2
    assert "give one of them" in capsys.readouterr().err
    # BC on the recipe's data set: the checkpoint records the recipe
    assert main(["train", "bc", "--data", str(smooth_set), "--out", out, "--recipe", SMOOTH, "--epochs", "2",
                 "--no-progress"]) == 0
    capsys.readouterr()
    assert read_policy_metadata(out)["hyperparameters"]["recipe"] == SMOOTH


def test_the_ensemble_recipe_trains_ten_members_on_smooth_experts_data_and_reuses_its_dagger_labels(
        tmp_path: Path, capsys) -> None:
    from learn.checkpoints import read_policy_metadata
    from learn.learning_progress import aggregated_demonstrations
    from learn.recipes import get_recipe

    ensemble = get_recipe("smooth-ensemble")
    assert ensemble.ensemble == 10 and ensemble.hidden == 60 and ensemble.data_name("reference") == "reference-smooth-expert"
    work = tmp_path / "work"
    args = ["pipeline", "--tiny", "--variant", "reference", "--methods", "bc,dagger", "--workdir", str(work),
            "--no-progress", "--recipe", f"{SMOOTH},smooth-ensemble"]
    assert main(args) == 0
    captured = capsys.readouterr()
    out = captured.out + captured.err
    base = work / "reference"
    assert Path(json.loads((base / "smooth-ensemble" / "data" / "data.json").read_text())["data_dir"]).name == \
        "reference-smooth-expert"
    bc = read_policy_metadata(base / "smooth-ensemble" / "train-bc" / "policy.pt")
    assert bc["ensemble_members"] == 10 and bc["hyperparameters"]["recipe"] == "smooth-ensemble"
    assert bc["architecture"]["hidden"] == 60
    assert "ensemble_members" not in read_policy_metadata(base / SMOOTH / "train-bc" / "policy.pt")
    # DAgger: the smooth-expert run's labels, verified and reused, then ten fits on its aggregated data
    assert f"dagger: starting from the labels of {base / SMOOTH / 'train-dagger' / 'progress'}" in out
    dagger = read_policy_metadata(base / "smooth-ensemble" / "train-dagger" / "policy.pt")
    assert dagger["ensemble_members"] == 10 and dagger["architecture"]["hidden"] == 60
    assert dagger["hyperparameters"]["member_hidden"] == 60 and dagger["hyperparameters"]["hidden"] == 60
    shared = aggregated_demonstrations(base / SMOOTH / "train-dagger" / "progress")
    assert dagger["dataset_fingerprint"] == shared.fingerprint
    stage = json.loads((base / "smooth-ensemble" / "train-dagger" / "stage.json").read_text())
    assert stage["info"]["totals"]["wall_expert_s"] == pytest.approx(json.loads(
        (base / SMOOTH / "train-dagger" / "stage.json").read_text())["info"]["totals"]["wall_expert_s"], rel=0.2)
    results = json.loads((work / "report" / "reference" / "results.json").read_text())
    assert "DAgger (smooth-ensemble)" in results["methods"]


def test_coil_of_the_edge_recipe_trains_on_daggers_aggregate_and_the_edge_draws(tmp_path: Path, capsys) -> None:
    import numpy as np

    from learn.checkpoints import read_policy_metadata
    from learn.demonstrations import load_demonstrations
    from learn.learning_progress import aggregated_demonstrations
    from learn.pipeline.stage_cache import StageCache
    from learn.recipes import get_recipe

    edge = get_recipe(EDGE_RECIPE)
    assert edge.coil_data == ("dagger-aggregate", "edge-draws") and edge.edge_data_name("reference") == \
        "reference-smooth-expert-edge"
    work = tmp_path / "work"
    args = ["pipeline", "--tiny", "--variant", "reference", "--methods", "dagger,coil", "--workdir", str(work),
            "--no-progress", "--recipe", f"{SMOOTH},{EDGE_RECIPE},{LEAD_RECIPE}"]
    assert main(args) == 0
    out = "".join(capsys.readouterr())
    base = work / "reference" / EDGE_RECIPE
    assert Path(json.loads((base / "edge-data" / "data.json").read_text())["data_dir"]).name == "reference-smooth-expert-edge"
    assert "edge data: " in out  # the tiny preset has no edge set either: its stand-in is said
    # the expected set, built here from its two parts: DAgger's expert pairs, the edge pairs, zeros 300 per 1287
    agg = aggregated_demonstrations(base / "train-dagger" / "progress")
    extra = load_demonstrations(base / "edge-data" / "demonstrations.npz")
    x = np.vstack([agg.inputs[~agg.is_zero_pair], extra.inputs[~extra.is_zero_pair]])
    n_zero = max(1, round(len(x) * 300 / 1287))
    coil = read_policy_metadata(base / "train-coil" / "policy.pt")
    assert json.loads((base / "train-coil" / "stage.json").read_text())["info"]["n_pairs"] == len(x) + n_zero
    rebuilt = type(agg)(inputs=np.vstack([x, np.zeros((n_zero, x.shape[1]))]),
                        targets=np.vstack([agg.targets[~agg.is_zero_pair], extra.targets[~extra.is_zero_pair],
                                           np.zeros((n_zero, 60))]),
                        is_zero_pair=np.r_[np.zeros(len(x), bool), np.ones(n_zero, bool)])
    assert coil["dataset_fingerprint"] == rebuilt.fingerprint
    # its stage key holds DAgger's and the edge data's outputs: a change in either retrains COIL
    read = lambda name: json.loads((work / "reference" / name / "stage.json").read_text())  # noqa: E731
    stage = read(f"{EDGE_RECIPE}/train-coil")
    inputs = {"orbit": read("orbit"), "data": read(f"{EDGE_RECIPE}/data"), "train-dagger": read(f"{EDGE_RECIPE}/train-dagger"),
              "edge-data": read(f"{EDGE_RECIPE}/edge-data")}
    assert stage["key"] == StageCache.key(f"{EDGE_RECIPE}/train-coil", "reference", stage["settings"], inputs)
    # a recipe whose COIL reads DAgger's data refuses a run without DAgger, in one line, before any stage
    bad = ["pipeline", "--tiny", "--variant", "reference", "--methods", "coil", "--workdir", str(tmp_path / "w2"),
           "--no-progress", "--recipe", EDGE_RECIPE]
    assert main(bad) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"fwuav pipeline: error: recipe '{EDGE_RECIPE}' trains COIL on the DAgger run's aggregated data: "
                   "--methods must include dagger"]
    assert not (tmp_path / "w2").exists()
    _check_the_lead_head_recipe(work, base, capsys, tmp_path)


def _check_the_lead_head_recipe(work: Path, edge_dir: Path, capsys, tmp_path: Path) -> None:
    """The lead-head recipe of the run above: COIL only, the edge recipe's COIL off the leading direction."""
    import numpy as np

    from fwuav_drake.orbit import load_orbit
    from learn.checkpoints import load_policy
    from learn.lead_direction import leading_consequence_direction
    from learn.pipeline.stage_cache import StageCache

    lead_dir = work / "reference" / LEAD_RECIPE
    assert sorted(p.name for p in lead_dir.iterdir()) == ["data", "edge-data", "eval-coil", "noise-coil", "train-coil"]
    edge, lead = load_policy(edge_dir / "train-coil" / "policy.pt"), load_policy(lead_dir / "train-coil" / "policy.pt")
    v = leading_consequence_direction(load_orbit(work / "reference" / "orbit" / "orbit.json")).direction
    e = np.random.default_rng(0).normal(size=(40, 12))
    off = np.eye(60) - np.outer(v, v)
    np.testing.assert_allclose(lead(e) @ off, edge(e) @ off, atol=1e-9 * np.abs(edge(e)).max())
    assert lead.network.hidden == 2 * edge.network.hidden and lead.hyperparameters["recipe"] == LEAD_RECIPE
    assert lead.f0_norm() < 1e-8
    results = json.loads((work / "report" / "reference" / "results.json").read_text())["methods"]
    assert f"COIL ({LEAD_RECIPE})" in results and f"DAgger ({LEAD_RECIPE})" not in results
    # its COIL stage reads the edge recipe's COIL, DAgger run and edge data: a change there retrains it
    read = lambda name: json.loads((work / "reference" / name / "stage.json").read_text())  # noqa: E731
    stage = read(f"{LEAD_RECIPE}/train-coil")
    inputs = {"orbit": read("orbit"), "data": read(f"{LEAD_RECIPE}/data"), "train-dagger": read(f"{EDGE_RECIPE}/train-dagger"),
              "edge-data": read(f"{EDGE_RECIPE}/edge-data"), "main": read(f"{EDGE_RECIPE}/train-coil")}
    assert stage["key"] == StageCache.key(f"{LEAD_RECIPE}/train-coil", "reference", stage["settings"], inputs)
    for recipes, methods, msg in (
            (f"{SMOOTH},{LEAD_RECIPE},{EDGE_RECIPE}", "dagger,coil",
             f"recipe '{LEAD_RECIPE}' builds on the COIL of '{EDGE_RECIPE}': --recipe must list '{EDGE_RECIPE}' before it"),
            (f"{EDGE_RECIPE},{LEAD_RECIPE}", "dagger", f"recipe '{LEAD_RECIPE}' trains COIL only: --methods must include coil")):
        bad = ["pipeline", "--tiny", "--variant", "reference", "--methods", methods, "--workdir", str(tmp_path / "w3"),
               "--no-progress", "--recipe", recipes]
        assert main(bad) == 2
        assert capsys.readouterr().err.strip().splitlines() == [f"fwuav pipeline: error: {msg}"]
        assert not (tmp_path / "w3").exists()


def test_edge_data_set_and_coil_sources_are_checked(tmp_path: Path) -> None:
    from learn.recipes import Recipe, check_edge_dataset

    with pytest.raises(ValueError, match=r"^recipe 'x': coil_data \['edge'\] must name distinct sources of "
                                         r"dagger-aggregate, edge-draws$"):
        Recipe("x", "bad", coil_data=("edge",))
    with pytest.raises(ValueError, match="must name distinct sources"):
        Recipe("x", "bad", coil_data=("edge-draws", "edge-draws"))
    with pytest.raises(ValueError, match=r"^expert data set D is no edge data set: its max_initial_error is None, "
                                         r"the edge rule's is 1$"):
        check_edge_dataset({"max_initial_error": None}, "D")
    check_edge_dataset({"max_initial_error": 1.0}, "D")


def test_a_shipped_orbit_option_flies_that_orbit_with_its_old_stage_key(tmp_path: Path, monkeypatch, capsys) -> None:
    """``--orbit reference-verbatim``: the orbit stage of the runs made when it was the default (the
    key pinned at 4bccba5), so their committed stages are reused; a wrong name or variant is refused."""
    from learn.pipeline import PRESETS, PipelineConfig, driver

    cfg = PipelineConfig(**PRESETS["full"], variants=("reference",), orbit="reference-verbatim", data_dir=str(tmp_path))
    p, got = driver.Pipeline(cfg, tmp_path / "work", stream=io.StringIO()), {}

    def fake_run(*, variant, name, counter, record_dir, key, settings, outputs, fn, out_dir=None, force=False):
        got[name] = key
        raise StopIteration  # the orbit stage is the first: nothing runs

    p.cache.run = fake_run
    with pytest.raises(StopIteration):
        p._orbit_stage("reference")
    assert got == {"orbit": REFERENCE_ORBIT_KEY_AT_4BCCBA5}
    assert "orbit" not in PipelineConfig().to_dict() and cfg.to_dict()["orbit"] == "reference-verbatim"
    for argv, msg in (
            (["--variant", "reference", "--orbit", "verbatim"], "no shipped orbit is named 'verbatim'; expected one of "
                                                                 "consistent, reference-cg4, reference-verbatim"),
            (["--variant", "both", "--orbit", "reference-verbatim"],
             "the orbit 'reference-verbatim' belongs to the reference variant: run that variant alone with it, not "
             "consistent, reference"),
            (["--variant", "reference", "--orbit", "reference-cg4", "--solve-orbit"],
             "give either a shipped orbit or solve_orbit, not both")):
        assert main(["pipeline", "--tiny", *argv, "--workdir", str(tmp_path / "w"), "--no-progress"]) == 2
        assert capsys.readouterr().err.strip().splitlines() == [f"fwuav pipeline: error: {msg}"]
    assert not (tmp_path / "w").exists()
