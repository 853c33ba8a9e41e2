"""A copy of the repository at another path reuses the committed training stages
(``data/policies/<variant>/<recipe>/train-<method>/stage.json``): the key the pipeline computes there,
from its orbit and data stages made afresh in the copy, is the one each committed stage records. No
stage trains here: only the orbit and data stages run; the rest are stand-ins."""
from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
POLICIES = ROOT / "data" / "policies"
#: (variant, recipes of the committed run, shipped orbit option, data directory, {policies folder: recipe folder})
RUNS = [
    ("consistent", ("paper", "smooth-expert", "smooth-ensemble-edge", "lead-head"), None, None,
     {"paper": "", "smooth-expert": "smooth-expert", "smooth-ensemble-edge": "smooth-ensemble-edge",
      "lead-head": "lead-head"}),
    ("reference", ("paper", "smooth-expert", "smooth-ensemble", "smooth-ensemble-edge", "lead-head"), None, None,
     {"smooth-expert": "smooth-expert", "smooth-ensemble": "smooth-ensemble",
      "smooth-ensemble-edge": "smooth-ensemble-edge", "lead-head": "lead-head"}),
    ("reference", ("paper",), "reference-verbatim", "reference-verbatim-orbit", {"paper-verbatim-orbit": ""}),
]


def test_the_committed_training_stages_are_reused_by_a_copy_at_another_path(tmp_path: Path, monkeypatch) -> None:
    import learn.demonstrations
    from learn.pipeline import PRESETS, PipelineConfig, driver, training_data
    from learn.pipeline.stage_cache import StageCache

    if not (ROOT / "data" / "expert" / "consistent" / "manifest.json").exists():
        pytest.skip("no committed data sets in this checkout")
    copy = tmp_path / "somewhere" / "else"
    shutil.copytree(ROOT / "data" / "expert", copy / "data" / "expert")
    monkeypatch.setattr(training_data, "REPO_DATA", copy / "data" / "expert")
    monkeypatch.setattr(learn.demonstrations, "PROJECT_ROOT", copy)
    checked: dict[str, bool] = {}
    for variant, recipes, orbit, data_dir, folders in RUNS:
        committed = {(f"{r}/" if r else "") + t.name: json.loads((t / "stage.json").read_text())
                     for pol, r in folders.items() for t in (POLICIES / variant / pol).glob("train-*")
                     if (t / "stage.json").exists()}
        cfg = PipelineConfig(**PRESETS["full"], variants=(variant,), recipes=recipes, orbit=orbit,
                             data_dir=None if data_dir is None else str(copy / "data" / "expert" / data_dir))
        p = driver.Pipeline(cfg, copy / "runs" / f"{variant}-{orbit}", progress=False, stream=io.StringIO())
        real = p._stage

        def stage(v, name, settings, inputs, outputs, fn, real=real, committed=committed, v0=variant, o=orbit):
            if name.split("/")[-1] in ("orbit", "data", "edge-data"):
                return real(v, name, settings, inputs, outputs, fn)
            if name in committed:
                checked[f"{v0}/{o}/{name}"] = StageCache.key(name, v, settings, inputs) == committed[name]["key"]
                return committed[name]
            return {"digests": {"stand-in": name}, "info": {}, "outputs": {}}

        p._stage = stage
        p._report_stage = lambda *a, **k: {}
        p._orthogonality_stage = lambda *a, **k: {}
        p._share_labels = lambda *a, **k: None
        p.run()
    assert len(checked) == 30 and all(checked.values()), {k: v for k, v in checked.items() if not v}
