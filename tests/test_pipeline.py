"""The one-command pipeline (``fwuav pipeline``, ``fwuav report``; ``learn/pipeline.py``).

The end-to-end test runs the ``--tiny`` preset (stand-in LQR expert, a few pairs, runs and
periods) through the real command line into ``tmp_path``: an interrupted first run keeps its
finished stages, the resumed run does the rest, then everything is skipped, then a changed setting
re-runs exactly the stages that depend on it.
"""
from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from fwuav_drake.cli import main

STAGES_PER_VARIANT = 16  # orbit, data, 4 x train, 4 x eval, 4 x noise, orthogonality, report
METHOD_NAMES = ("BC", "DAgger", "DART", "COIL")


def _run(capsys, *argv: str) -> dict:
    rc = main(list(argv))
    out = capsys.readouterr().out.strip().splitlines()
    assert rc == 0
    return json.loads(out[-1])


def _status(summary: dict) -> dict[str, str]:
    return {s["name"]: s["status"] for s in summary["stages"]}


def test_tiny_pipeline_end_to_end_resumes_and_reruns_changed_stages(tmp_path: Path, capsys, monkeypatch) -> None:
    import learn.evaluation

    work = tmp_path / "work"
    args = ("pipeline", "--tiny", "--variant", "reference", "--workdir", str(work), "--no-progress")

    # an interruption (Ctrl-C) in the second evaluation keeps every finished stage
    real_run_evaluation, calls = learn.evaluation.run_evaluation, []

    def interrupted(*a, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_run_evaluation(*a, **kw)

    monkeypatch.setattr(learn.evaluation, "run_evaluation", interrupted)
    assert main(list(args)) == 130
    assert "interrupted" in capsys.readouterr().err
    assert (work / "reference" / "eval-bc" / "stage.json").exists()
    assert (work / "reference" / "eval-dagger" / "pending.json").exists()
    assert not (work / "reference" / "eval-dagger" / "stage.json").exists()
    monkeypatch.setattr(learn.evaluation, "run_evaluation", real_run_evaluation)

    tic = time.perf_counter()
    first = _run(capsys, *args)
    elapsed = time.perf_counter() - tic
    before = {"orbit", "data", "train-bc", "train-dagger", "train-dart", "train-coil", "eval-bc"}
    assert {k for k, v in _status(first).items() if v == "skipped"} == before
    assert first["stages_run"] == STAGES_PER_VARIANT - len(before)
    assert first["mode"] == "tiny" and first["variants"] == ["reference"]
    # wall times: a reused stage costs nothing here; a stage that ran records its own (positive) time,
    # and together they fit inside the run's total, which fits inside the call measured from outside
    assert all(s["wall_s"] == 0 for s in first["stages"] if s["status"] == "skipped")
    recorded = [json.loads((work / "reference" / s["name"] / "stage.json").read_text())["wall_s"]
                for s in first["stages"] if s["status"] == "run"]
    assert len(recorded) == first["stages_run"] and all(w > 0 for w in recorded)
    assert sum(recorded) <= first["wall_s"] + 1e-3 and first["wall_s"] <= elapsed + 1e-3
    report_md = Path(first["report"]["reference"])
    assert report_md == work / "report" / "reference" / "report.md"
    rep = report_md.parent
    for f in ("report.md", "results.json", "performance.png", "noise_boxplot.png", "orthogonality.png"):
        assert (rep / f).stat().st_size > 0, f
    text = report_md.read_text()
    # the orthogonality figure and its table: CG4 on SO(3) to round-off, RK4 drifting (2 periods, tiny)
    assert "## Orthogonality error (CG4 against RK4)" in text and "orthogonality.png" in text
    orth = json.loads((work / "reference" / "orthogonality" / "orthogonality.json").read_text())
    assert orth["periods_requested"] == 2 and orth["methods"]["cg4"]["max_error"] < 1e-13
    assert orth["methods"]["rk4"]["nominal"]["final_error"] > 1e3 * orth["methods"]["cg4"]["nominal"]["final_error"]
    # the table has every method, and the stand-in expert is said loudly at the top
    for name in METHOD_NAMES:
        assert f"| {name} |" in text
    head = text.split("| Method |")[0]
    assert "WARNING" in head and "stand-in LQR expert" in head and "NOT the MPC" in head
    assert any("stand-in LQR" in w for w in first["warnings"])
    results = json.loads((rep / "results.json").read_text())
    assert set(results["methods"]) == set(METHOD_NAMES)
    assert results["variant"] == "reference"
    for name in METHOD_NAMES:
        m = results["methods"][name]["metrics"]
        assert m["n_runs"] == 6 and m["periods"] == 4
        assert results["methods"][name]["n_pairs"] >= 1
    # the policies are real checkpoints of the right algorithm, evaluated on the saved orbit
    from learn.evaluation import EvaluationResult
    from learn.checkpoints import read_policy_metadata

    for key in ("bc", "dagger", "dart", "coil"):
        meta = read_policy_metadata(work / "reference" / f"train-{key}" / "policy.pt")
        assert meta["algorithm"] == key and meta["variant"] == "reference"
        res = EvaluationResult.load(work / "reference" / f"eval-{key}" / "eval.npz")
        assert res.errors.shape == (6, 5) and res.metadata["config"]["periods"] == 4
        noisy = EvaluationResult.load(work / "reference" / f"noise-{key}" / "noise.npz")
        assert noisy.metadata["config"]["noise"]["kind"] == "radial"

    # second invocation: every stage is up to date
    second = _run(capsys, *args)
    assert second["stages_run"] == 0 and second["stages_skipped"] == STAGES_PER_VARIANT
    assert report_md.read_text() == text

    # a changed evaluation setting re-runs the evaluations and the report only
    third = _run(capsys, *args, "--eval-periods", "5")
    st = _status(third)
    rerun = {k for k, v in st.items() if v == "run"}
    assert rerun == {"eval-bc", "eval-dagger", "eval-dart", "eval-coil", "report"}, st
    results = json.loads((rep / "results.json").read_text())
    assert all(results["methods"][n]["metrics"]["periods"] == 5 for n in METHOD_NAMES)

    # a lost stage manifest (as after an interruption) re-runs that stage and what reads it
    (work / "reference" / "noise-coil" / "stage.json").unlink()
    fourth = _run(capsys, *args, "--eval-periods", "5")
    assert {k for k, v in _status(fourth).items() if v == "run"} == {"noise-coil", "report"}

    # a changed training budget re-runs COIL and everything downstream of it, nothing else
    fifth = _run(capsys, *args, "--eval-periods", "5", "--coil-iterations", "2")
    assert {k for k, v in _status(fifth).items() if v == "run"} == {"train-coil", "eval-coil", "noise-coil", "report"}

    # fwuav report rebuilds the report from the finished stages
    report_md.unlink()
    (rep / "orthogonality.png").unlink()
    regen = _run(capsys, "report", "--workdir", str(work), "--no-progress")
    assert regen["report"]["reference"] == str(report_md) and report_md.exists()
    # mid-study (a variant with no finished evaluation yet) it reports the others and names the gap
    cfg = json.loads((work / "pipeline.json").read_text())
    cfg["config"]["variants"] = ["consistent", "reference"]
    (work / "pipeline.json").write_text(json.dumps(cfg))
    partial = _run(capsys, "report", "--workdir", str(work), "--no-progress")
    assert set(partial["report"]) == {"reference"}
    assert any(w.startswith("consistent: no finished orbit stage") for w in partial["warnings"])
    assert not any(w.startswith("consistent: stage ") for w in partial["warnings"])  # one warning, not one per stage
    assert (rep / "orthogonality.png").exists() and "orthogonality.png" in report_md.read_text()
    assert "stand-in LQR expert" in report_md.read_text().split("| Method |")[0]


def test_report_needs_a_pipeline_run(tmp_path: Path, capsys) -> None:
    assert main(["report", "--workdir", str(tmp_path)]) == 2
    assert "pipeline.json is missing" in capsys.readouterr().err


def _copy_dataset(src: Path, dst: Path) -> None:
    """Copy a data set that another process may still be extending (manifest first)."""
    dst.mkdir(parents=True)
    shutil.copy2(src / "manifest.json", dst / "manifest.json")
    shutil.copytree(src / "shards", dst / "shards")


@pytest.fixture()
def partial_reference_set(tmp_path: Path) -> Path:
    from learn.pipeline import REPO_DATA

    src = REPO_DATA / "reference-verbatim-orbit"  # made on the verbatim reference orbit
    if not (src / "manifest.json").exists():
        pytest.skip("no committed reference data set in this checkout")
    dst = tmp_path / "reference_set"
    _copy_dataset(src, dst)
    man = json.loads((dst / "manifest.json").read_text())
    if man.get("complete"):
        # The committed set is finished: make the state a killed generator leaves behind, the
        # first shards in IC order listed and the manifest not complete.
        keep = sorted(man["shards"], key=lambda n: man["shards"][n]["ic_index"])[:12]
        for path in (dst / "shards").glob("ic_*.npz"):
            if path.name not in keep:
                path.unlink()
        man.update(shards={n: man["shards"][n] for n in keep}, complete=False)
        (dst / "manifest.json").write_text(json.dumps(man, indent=1))
    return dst


def test_quick_uses_the_finished_part_of_an_incomplete_data_set(partial_reference_set: Path) -> None:
    from expert.mpc_dataset import load_dataset
    from fwuav_drake.orbit import shipped_orbit
    from learn.pipeline import PRESETS, PipelineConfig, prepare_demonstrations

    orbit = shipped_orbit("reference-verbatim")
    ds = load_dataset(partial_reference_set, orbit=orbit)
    n_expert = int(np.sum(~ds.is_zero))
    config = PipelineConfig(**dict(PRESETS["quick"], variants=("reference",), min_partial_pairs=1))
    demos, info = prepare_demonstrations(orbit, config, data_dir=partial_reference_set, log=lambda m: None)
    assert info["source"] == "committed-partial"
    n_full = ds.manifest["target_pairs"] + ds.manifest["n_zero_pairs"]
    assert any(f"data set incomplete: {n_expert} pairs of {n_full}" in w for w in info["warnings"])
    # the real MPC pairs, in order, plus zero pairs in the paper's ratio
    assert demos.n_expert == n_expert
    np.testing.assert_array_equal(demos.inputs[:n_expert], ds.inputs[:n_expert])
    np.testing.assert_array_equal(demos.targets[:n_expert], ds.targets[:n_expert])
    assert len(demos) - n_expert == max(1, round(n_expert * 300 / 1287))


def test_quick_falls_back_to_the_labelled_stand_in_when_too_few_pairs(partial_reference_set: Path) -> None:
    from fwuav_drake.orbit import shipped_orbit
    from learn.experts import lqr_expert
    from learn.pipeline import PRESETS, PipelineConfig, prepare_demonstrations

    orbit = shipped_orbit("reference-verbatim")
    config = PipelineConfig(**dict(PRESETS["quick"], variants=("reference",), min_partial_pairs=10**6,
                                   standin_ics=4, standin_periods=2))
    demos, info = prepare_demonstrations(orbit, config, data_dir=partial_reference_set, log=lambda m: None)
    assert info["source"] == "lqr-standin"
    assert any("data set incomplete" in w and "stand-in LQR expert" in w and "NOT the MPC" in w
               for w in info["warnings"])
    # the labels are the LQR feedback's (projection/clipping inactive at these small errors)
    x = demos.inputs[~demos.is_zero_pair]
    assert len(x) >= 1
    np.testing.assert_allclose(demos.targets[~demos.is_zero_pair], lqr_expert(orbit)(x), rtol=1e-9, atol=1e-12)


def test_full_mode_without_a_data_set_names_the_generator_command(tmp_path: Path) -> None:
    from fwuav_drake.orbit import default_orbit
    from learn.pipeline import PRESETS, PipelineConfig, prepare_demonstrations

    config = PipelineConfig(**dict(PRESETS["full"], variants=("reference",)))
    with pytest.raises(FileNotFoundError, match="fwuav expert dataset"):
        prepare_demonstrations(default_orbit("reference"), config, data_dir=tmp_path / "none", log=lambda m: None)


@pytest.mark.parametrize("mode", ["full", "quick"])
def test_a_data_set_of_another_orbit_is_refused_in_one_line(mode: str) -> None:
    """The committed verbatim-orbit reference set met with the reference variant's default orbit
    (reference-cg4), e.g. ``fwuav pipeline --variant reference --data-dir data/expert/reference-verbatim-orbit``:
    refused by name, never trained on with the other orbit."""
    from fwuav_drake.orbit import default_orbit
    from learn.pipeline import PRESETS, REPO_DATA, PipelineConfig, prepare_demonstrations

    data_dir = REPO_DATA / "reference-verbatim-orbit"
    if not (data_dir / "manifest.json").exists():
        pytest.skip("no committed verbatim-orbit reference data set in this checkout")
    config = PipelineConfig(**dict(PRESETS[mode], variants=("reference",)))
    with pytest.raises(ValueError) as err:
        prepare_demonstrations(default_orbit("reference"), config, data_dir=data_dir, log=lambda m: None)
    msg = str(err.value)
    assert "\n" not in msg and "was made on a different orbit" in msg
    assert "made on the shipped orbit 'reference-verbatim'; the given orbit is the shipped 'reference-cg4'" in msg


def test_config_rejects_bad_settings() -> None:
    from learn.pipeline import PipelineConfig

    with pytest.raises(ValueError, match="variant"):
        PipelineConfig(variants=("other",))
    with pytest.raises(ValueError, match="methods"):
        PipelineConfig(methods=("bc", "gail"))
    with pytest.raises(ValueError, match="eval_ics"):
        PipelineConfig(eval_ics=0)
    c = PipelineConfig(variants=("reference",), eval_ics=10)
    assert PipelineConfig.from_dict(json.loads(json.dumps(c.to_dict()))) == c


def test_a_failed_orthogonality_stage_warns_and_the_report_is_still_written(tmp_path: Path, capsys, monkeypatch) -> None:
    import fwuav_drake.orthogonality

    def broken(*a, **kw):
        raise RuntimeError("synthetic failure")

    monkeypatch.setattr(fwuav_drake.orthogonality, "compare_orthogonality", broken)
    work = tmp_path / "work"
    summary = _run(capsys, "pipeline", "--tiny", "--variant", "reference", "--methods", "bc", "--workdir", str(work),
                   "--no-progress")
    assert any("orthogonality stage failed (RuntimeError: synthetic failure)" in w for w in summary["warnings"])
    text = Path(summary["report"]["reference"]).read_text()
    assert "| BC |" in text and "orthogonality.png" not in text
    assert "orthogonality stage failed" in text.split("| Method |")[0]  # said at the top of the report


def _stage_digest(work: Path, stage: str, name: str) -> str:
    return json.loads((work / "reference" / stage / "stage.json").read_text())["outputs"][name]


def test_reuse_re_checks_the_recorded_digests(tmp_path: Path, capsys) -> None:
    """issue 15 item 1: a reused stage whose outputs no longer match the SHA-256 of its ``stage.json``
    is recomputed with a warning naming the file, and so is every stage that read it."""
    import hashlib

    import torch

    from learn.checkpoints import load_policy, save_policy

    work = tmp_path / "work"
    args = ("pipeline", "--tiny", "--variant", "reference", "--methods", "bc", "--workdir", str(work), "--no-progress")
    first = _run(capsys, *args)
    assert first["stages_skipped"] == 0
    sha = lambda p: hashlib.sha256(p.read_bytes()).hexdigest()  # noqa: E731

    # a truncated evaluation result: eval-bc runs again, and the report that read it (the new result
    # records its own wall time, so its digest differs); training and the noise test are reused
    from learn.evaluation import EvaluationResult

    ev = work / "reference" / "eval-bc" / "eval.npz"
    ev.write_bytes(ev.read_bytes()[: ev.stat().st_size // 2])
    second = _run(capsys, *args)
    st = _status(second)
    assert {k for k, v in st.items() if v == "run"} == {"eval-bc", "report"}, st
    assert sha(ev) == _stage_digest(work, "eval-bc", "eval.npz")
    assert EvaluationResult.load(ev).errors.shape == (6, 5)
    assert any("eval-bc/eval.npz" in w and "SHA-256" in w for w in second["warnings"])

    # another checkpoint in place of train-bc/policy.pt: train-bc and every stage that read it run again
    pt = work / "reference" / "train-bc" / "policy.pt"
    recorded = _stage_digest(work, "train-bc", "policy.pt")
    other = load_policy(pt)
    with torch.no_grad():
        for p in other.network.parameters():
            p.mul_(2.0)
    save_policy(other, pt)
    assert sha(pt) != recorded
    rc = main(list(args))
    cap = capsys.readouterr()
    assert rc == 0
    third = json.loads(cap.out.strip().splitlines()[-1])
    assert "train-bc/policy.pt" in cap.err and "WARNING" in cap.err  # said on stderr, naming the file
    st = _status(third)
    assert {k for k, v in st.items() if v == "run"} == {"train-bc", "eval-bc", "noise-bc", "report"}, st
    assert sha(pt) == _stage_digest(work, "train-bc", "policy.pt")

    # a tampered report file is rebuilt by the next run
    report_md = Path(third["report"]["reference"])
    report_md.write_text("edited\n")
    fourth = _run(capsys, *args)
    assert {k for k, v in _status(fourth).items() if v == "run"} == {"report"}
    assert report_md.read_text().startswith("# ")

    # fwuav report leaves a stage with a mismatching output out, with a warning, instead of failing on it
    noise = work / "reference" / "noise-bc" / "noise.npz"
    noise.write_bytes(b"truncated")
    regen = _run(capsys, "report", "--workdir", str(work), "--no-progress")
    assert any("noise-bc/noise.npz" in w and "SHA-256" in w for w in regen["warnings"])
    assert "| BC |" in report_md.read_text()
