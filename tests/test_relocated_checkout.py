"""No absolute path goes into a stage key or a stage's outputs (issue 28): a copy of the project at
another path, its work directory copied with it, reuses every stage, and nothing it wrote names
the first path. The data stage is keyed by the data set's content (its manifest's shard digests)
and records the data directory relative to the project."""
from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data" / "expert" / "reference"


def _run(project: Path, monkeypatch) -> dict:
    import learn.demonstrations
    from learn.pipeline import PRESETS, PipelineConfig, driver, training_data

    monkeypatch.setattr(training_data, "REPO_DATA", project / "data" / "expert")  # the copy is the project
    monkeypatch.setattr(learn.demonstrations, "PROJECT_ROOT", project)
    tiny = dict(PRESETS["tiny"], data_source="auto", variants=("reference",), methods=("bc",))
    return driver.Pipeline(PipelineConfig(**tiny), project / "runs" / "pipeline", progress=False,
                           stream=io.StringIO()).run()


def test_a_copy_of_the_project_at_another_path_reuses_every_stage(tmp_path: Path, monkeypatch) -> None:
    if not (DATA / "manifest.json").exists():
        pytest.skip("no committed reference data set in this checkout")
    first = tmp_path / "first" / "fwuav-drake"
    shutil.copytree(DATA, first / "data" / "expert" / "reference")
    done = _run(first, monkeypatch)
    assert done["stages_run"] == len(done["stages"]) and done["stages_skipped"] == 0
    data = json.loads((first / "runs" / "pipeline" / "reference" / "data" / "data.json").read_text())
    assert data["source"] == "committed-complete" and data["data_dir"] == "data/expert/reference"

    second = tmp_path / "elsewhere" / "copy"
    shutil.copytree(first, second)
    again = _run(second, monkeypatch)
    assert again["stages_run"] == 0 and again["stages_skipped"] == len(done["stages"])
    # made afresh at the other path, the data stage writes the same bytes, so nothing after it reruns
    shutil.rmtree(second / "runs" / "pipeline" / "reference" / "data")
    third = _run(second, monkeypatch)
    assert [s["name"] for s in third["stages"] if s["status"] == "run"] == ["data"]
    for f in ("data.json", "demonstrations.npz"):
        assert (second / "runs" / "pipeline" / "reference" / "data" / f).read_bytes() == \
            (first / "runs" / "pipeline" / "reference" / "data" / f).read_bytes()
    for f in (second / "runs" / "pipeline").rglob("*"):
        if f.suffix in (".json", ".md"):
            assert str(tmp_path) not in f.read_text(), f"{f} names an absolute path"


def test_no_committed_record_or_doc_names_a_machine_path() -> None:
    """Docs, data READMEs and committed records (reports, stage records, manifests) name paths
    relative to the project; example commands may name a scratch folder, never a machine's checkout."""
    import re

    machine = re.compile(r"(?<![\w.])/(?:work|home|Users|root)/")
    files = [ROOT / "README.md", *(ROOT / "docs").rglob("*.md"), *(ROOT / "docs" / "results").rglob("*.json"),
             *(ROOT / "data").rglob("*.md"), *(ROOT / "data").rglob("*.json"), *(ROOT / "lab").rglob("*.md")]
    bad = [f.relative_to(ROOT).as_posix() for f in files if machine.search(f.read_text(errors="replace"))]
    assert not bad, f"absolute machine paths in: {bad}"
