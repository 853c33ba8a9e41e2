"""Reused pipeline data are verified all the way down, a damaged or foreign DAgger progress makes its
stage recompute, only a matching run's labels are shared, damaged ``stage.json`` files count as
truncated ones, linked stage folders are refused, and one pipeline runs per work directory
(``learn/pipeline/progress_checks.py``, ``learn/pipeline/stage_cache.py``)."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from fwuav_drake.cli import main

BASE = ["pipeline", "--tiny", "--variant", "reference", "--no-progress"]


def _run(capsys, work: Path, *extra: str) -> tuple[int, str, dict]:
    rc = main([*BASE, "--workdir", str(work), *extra])
    out, err = capsys.readouterr()
    return rc, err, (json.loads(out) if rc == 0 else {})


def _status(summary: dict) -> dict[str, str]:
    return {s["name"]: s["status"] for s in summary["stages"]}


def _stage(work: Path, name: str) -> dict:
    return json.loads((work / "reference" / name / "stage.json").read_text())


@pytest.mark.slow  # four tiny pipelines with COIL: about two minutes on 2 idle cores
def test_a_replaced_aggregate_is_named_and_recomputed_before_coil_reads_it(tmp_path: Path, capsys) -> None:
    """Issue 29 item 1: another run's (internally consistent) progress in place of DAgger's, COIL
    forced to rerun: the swap is named, DAgger recomputes, and COIL trains on DAgger's own data."""
    recipes = ["--recipe", "smooth-expert,smooth-ensemble-edge", "--methods", "dagger,coil"]
    work, other = tmp_path / "w", tmp_path / "other"
    rc, _, first = _run(capsys, work, *recipes)
    assert rc == 0
    n_pairs = _stage(work, "smooth-ensemble-edge/train-coil")["info"]["n_pairs"]
    rc, _, _ = _run(capsys, other, "--recipe", "smooth-expert", "--methods", "dagger", "--seed", "1",
                    "--rollout-periods", "3")
    assert rc == 0
    progress = work / "reference" / "smooth-ensemble-edge" / "train-dagger" / "progress"
    shutil.rmtree(progress)
    shutil.copytree(other / "reference" / "smooth-expert" / "train-dagger" / "progress", progress)
    (work / "reference" / "smooth-ensemble-edge" / "train-coil" / "stage.json").unlink()
    rc, err, again = _run(capsys, work, *recipes)
    assert rc == 0, err
    assert f"{progress / 'aggregated.npz'} is not the data" in err and "recomputing" in err
    status = _status(again)
    assert status["smooth-ensemble-edge/train-dagger"] == "run" and status["smooth-ensemble-edge/train-coil"] == "run"
    assert _stage(work, "smooth-ensemble-edge/train-coil")["info"]["n_pairs"] == n_pairs
    # and nothing is left to redo: a third run reuses every stage
    rc, err, third = _run(capsys, work, *recipes)
    assert rc == 0 and set(_status(third).values()) == {"skipped"}, err


def test_damaged_progress_and_stage_files_recompute_and_links_are_refused(tmp_path: Path, capsys) -> None:
    """Item 2: a truncated progress.json, a stage.json without digests or not UTF-8: warned about by
    name and recomputed, never wedged; a stage folder that is a link: one line, exit 2."""
    work = tmp_path / "w"
    rc, _, _ = _run(capsys, work, "--recipe", "smooth-expert", "--methods", "dagger")
    assert rc == 0
    base = work / "reference" / "smooth-expert"
    pj = base / "train-dagger" / "progress" / "progress.json"
    pj.write_text(pj.read_text()[:40])
    (base / "eval-dagger" / "stage.json").write_text(json.dumps(
        {k: v for k, v in _stage(work, "smooth-expert/eval-dagger").items() if k != "digests"}))
    (base / "noise-dagger" / "stage.json").write_bytes(b"\xff\xfe{}")
    for attempt in range(2):  # the first run repairs; the second finds nothing to redo
        rc, err, summary = _run(capsys, work, "--recipe", "smooth-expert", "--methods", "dagger")
        assert rc == 0, err
        status = _status(summary)
        if attempt == 0:
            assert f"progress file {pj} is corrupt" in err
            assert "eval-dagger/stage.json records no digests" in err
            assert "noise-dagger/stage.json is corrupt" in err
            assert all(status[f"smooth-expert/{s}"] == "run" for s in ("train-dagger", "eval-dagger", "noise-dagger"))
        else:
            assert set(status.values()) == {"skipped"}
    # a stage kept without its progress (as the committed snapshots): reused, nothing reads it here
    shutil.rmtree(base / "train-dagger" / "progress")
    rc, err, summary = _run(capsys, work, "--recipe", "smooth-expert", "--methods", "dagger")
    assert rc == 0 and set(_status(summary).values()) == {"skipped"}, err
    # a stage folder that is a link
    stage = base / "eval-dagger"
    moved = tmp_path / "moved-eval"
    stage.rename(moved)
    stage.symlink_to(moved)
    rc, err, _ = _run(capsys, work, "--recipe", "smooth-expert", "--methods", "dagger")
    assert rc == 2 and err.count("\n") == 1 and f"{stage} is a symbolic link" in err
    assert moved.is_dir() and (moved / "stage.json").exists()  # nothing removed through it


def test_only_a_matching_runs_labels_are_shared(tmp_path: Path, capsys) -> None:
    """Item 2: the data recipe's DAgger ran with 2 roll-out periods, the ensemble recipe's with the
    default: its labels are not copied (said once), the run trains, and the next run reuses it."""
    work = tmp_path / "w"
    rc, _, _ = _run(capsys, work, "--recipe", "smooth-expert", "--methods", "dagger", "--rollout-periods", "2")
    assert rc == 0
    for attempt in range(2):
        rc, err, summary = _run(capsys, work, "--recipe", "smooth-ensemble", "--methods", "dagger")
        assert rc == 0, err
        if attempt == 0:
            assert "not starting from the labels of" in err and "hyperparameters differs" in err
        else:
            assert set(_status(summary).values()) == {"skipped"}


def test_a_foreign_progress_of_its_own_is_dropped_with_a_warning(tmp_path: Path) -> None:
    from learn.pipeline.progress_checks import prepare_progress

    work = tmp_path / "w"
    assert main([*BASE, "--workdir", str(work), "--recipe", "smooth-expert", "--methods", "dagger"]) == 0
    source = work / "reference" / "smooth-expert" / "train-dagger" / "progress"
    state = json.loads((source / "progress.json").read_text())
    identity = {"algorithm": state["algorithm"], "hyperparameters": state["hyperparameters"],
                "initial_fingerprint": state["initial_dataset_fingerprint"]}
    dest = tmp_path / "stage" / "progress"
    warnings, logs = [], []
    prepare_progress(dest, identity, source=source, warn=warnings.append, log=logs.append)
    assert logs == [f"starting from the labels of {source}"] and not warnings
    assert all(not (dest / f).is_symlink() and (dest / f).read_bytes() == (source / f).read_bytes()
               for f in ("progress.json", "aggregated.npz"))
    foreign = dict(identity, hyperparameters={**identity["hyperparameters"], "periods": 99})
    prepare_progress(dest, foreign, source=None, warn=warnings.append, log=logs.append)
    assert len(warnings) == 1 and f"{dest} cannot be resumed" in warnings[0] and "hyperparameters differs" in warnings[0]
    assert not dest.exists()
    (tmp_path / "elsewhere").mkdir()
    dest.symlink_to(tmp_path / "elsewhere")
    with pytest.raises(ValueError, match="symbolic link"):
        prepare_progress(dest, identity, source=source, warn=warnings.append, log=logs.append)
    assert not any((tmp_path / "elsewhere").iterdir())


def test_one_pipeline_per_work_directory(tmp_path: Path, capsys) -> None:
    """Item 3: while another process holds the work directory, a second run is refused in one line
    naming the holder's pid, before any stage; a lock file that is a link is refused too."""
    work = tmp_path / "w"
    work.mkdir()
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\nfrom fwuav_drake.fileio import exclusive_lock\n"
         f"with exclusive_lock({str(work / '.lock')!r}, refusing='x', busy='y'):\n"
         "    print('held', flush=True)\n    time.sleep(120)\n"], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        rc, err, _ = _run(capsys, work, "--methods", "bc")
        assert rc == 2 and err.count("\n") == 1
        assert f"work directory {work} is being written by pid {holder.pid}; wait for it or stop it" in err
        assert sorted(p.name for p in work.iterdir()) == [".lock"]  # no stage started
    finally:
        holder.kill()
        holder.wait()
    (work / ".lock").unlink()
    victim = tmp_path / "victim"
    victim.write_text("precious\n")
    (work / ".lock").symlink_to(victim)
    rc, err, _ = _run(capsys, work, "--methods", "bc")
    assert rc == 2 and err.count("\n") == 1 and "lock file" in err and "symbolic link" in err
    assert victim.read_text() == "precious\n"
