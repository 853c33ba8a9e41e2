"""The stage keys in the committed reports' ``pipeline_stages.json`` are the keys this code computes
for the run that made them, so a record names the shipped stage it used: every training stage of a
report whose policy is committed has the key of its ``data/policies/.../stage.json``, the data
stages are keyed by content (the manifest's shard digest), and the orbit, evaluation, noise and
orthogonality keys are recomputed from the shipped stages' output digests.

The one exception, stated in ``docs/results/README.md``: the evaluation and noise stages of the
reference report's paper rows read policies that are not committed (``data/policies/README.md``), so
their keys (which hash those policies' digests) cannot be recomputed here; the test checks that
exactly those keep their recorded keys. No stage trains or evaluates here: only the orbit and data
stages run, the rest are keyed and stood in for."""
from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
REPORTS = sorted(p.parent for p in RESULTS.rglob("pipeline_stages.json"))
STAND_IN = "stand-in"


def shipped_stages() -> dict[str, dict[str, Any]]:
    """``{key: stage record}`` of every committed stage (``data/policies/**/stage.json``)."""
    recs = [json.loads(p.read_text()) for p in (ROOT / "data" / "policies").rglob("stage.json")]
    return {r["key"]: r for r in recs}


def computed_keys(report: Path, workdir: Path) -> tuple[dict[str, str], dict[str, dict[str, Any]]]:
    """``(keys, records)`` of the pipeline run ``report`` records, as this code computes them: the key of
    every stage the run's configuration makes (None where a stage reads one that is not committed),
    and the records of the orbit and data stages (run afresh in ``workdir``)."""
    from learn.pipeline import PipelineConfig, driver
    from learn.pipeline.stage_cache import StageCache

    config = PipelineConfig.from_dict(json.loads((report / "pipeline_stages.json").read_text())["config"])
    shipped = shipped_stages()
    pipeline = driver.Pipeline(config, workdir, progress=False, stream=io.StringIO())
    real, keys, records = pipeline._stage, {}, {}

    def stage(variant, name, settings, inputs, outputs, fn):
        unknown = any(STAND_IN in rec["digests"] for rec in inputs.values())
        key = None if unknown else StageCache.key(name, variant, settings, inputs)
        keys[name] = key
        if name.split("/")[-1] in ("orbit", "data", "edge-data"):
            records[name] = real(variant, name, settings, inputs, outputs, fn)
            return records[name]
        rec = shipped.get(key)
        if rec is not None and (rec["stage"], rec["variant"]) == (name, variant):
            return rec  # a committed stage: its output digests key the stages that read it
        return {"digests": {STAND_IN: name}, "info": {}, "outputs": {}}

    pipeline._stage = stage
    pipeline._report_stage = lambda *a, **k: {}
    pipeline._share_labels = lambda *a, **k: None
    pipeline.run()
    return keys, records


_PAPER_METHODS = ("bc", "dagger", "dart", "coil")
#: The reference report's paper rows: their policies are not committed (``data/policies/README.md``),
#: so the keys of their evaluations, which hash those policies' digests, cannot be recomputed.
UNSHIPPED_TRAINING = {"reference": {f"train-{m}" for m in _PAPER_METHODS}}
NOT_RECOMPUTABLE = {"reference": {f"{kind}-{m}" for kind in ("eval", "noise") for m in _PAPER_METHODS}}


@pytest.mark.parametrize("report", REPORTS, ids=[p.relative_to(RESULTS).as_posix() for p in REPORTS])
def test_every_key_of_a_committed_report_is_the_key_of_its_shipped_stage(report: Path, tmp_path: Path) -> None:
    if not (ROOT / "data" / "expert" / "consistent" / "manifest.json").exists():
        pytest.skip("no committed data sets in this checkout")
    recorded = json.loads((report / "pipeline_stages.json").read_text())["stages"]
    keys, records = computed_keys(report, tmp_path / "run")
    assert set(recorded) == set(keys)
    name = report.relative_to(RESULTS).as_posix()
    assert {s for s, k in keys.items() if k is None} == NOT_RECOMPUTABLE.get(name, set())
    wrong = {s: (rec["key"][:12], keys[s][:12]) for s, rec in recorded.items() if keys[s] is not None and rec["key"] != keys[s]}
    assert not wrong, f"{name}: recorded key != computed key: {wrong}"
    # the data stages made afresh hold the training set the report's run trained on
    for s, rec in records.items():
        if s.split("/")[-1] != "orbit":
            assert rec["info"]["fingerprint"] == recorded[s]["info"]["fingerprint"], s
    # each training stage of the run is a committed one (the reference report's paper rows: not committed)
    shipped = shipped_stages()
    for s, rec in recorded.items():
        if s.split("/")[-1].startswith("train-"):
            if s in UNSHIPPED_TRAINING.get(name, set()):
                assert rec["key"] not in shipped, s
            else:
                assert rec["key"] in shipped and shipped[rec["key"]]["stage"] == s, s
