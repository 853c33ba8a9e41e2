"""Adding another run's recipes to a published report (``fwuav report --results DIR --add-run
OTHER``, :mod:`learn.pipeline.merge_reports`): the merged folder is the record a single run over the
union of the recipes makes, and a run that is not the same run but for its recipes is refused in one
line before anything is written. Two ``--tiny`` runs (BC only) stand in for the full ones."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from fwuav_drake.cli import main

TINY = ("--tiny", "--variant", "reference", "--methods", "bc", "--no-progress", "--no-trajectory")
#: Fields that hold wall times (they differ between any two runs).
_TIMES = ("time_s", "wall_s", "finished_utc", "totals")


def _run(root: Path, recipes: str, *extra: str) -> Path:
    work = root / f"w-{recipes.replace(',', '+')}"
    assert main(["pipeline", *TINY, "--recipe", recipes, "--workdir", str(work), *extra]) == 0
    return work / "report" / "reference"


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("merge")
    return {"paper": _run(root, "paper"), "smooth": _run(root, "smooth-expert")}


def _untimed(obj):
    if isinstance(obj, dict):
        return {k: _untimed(v) for k, v in obj.items() if k not in _TIMES}
    if isinstance(obj, list):
        return [_untimed(v) for v in obj]
    return obj


def _merged(runs: dict[str, Path], tmp_path: Path, capsys) -> Path:
    base = tmp_path / "published"
    shutil.copytree(runs["paper"], base)
    assert main(["report", "--results", str(base), "--add-run", str(runs["smooth"])]) == 0
    capsys.readouterr()
    return base


def test_the_merged_report_holds_both_runs_rows_stages_and_section(runs, tmp_path: Path, capsys) -> None:
    base = _merged(runs, tmp_path, capsys)
    results = json.loads((base / "results.json").read_text())
    assert list(results["methods"]) == ["BC", "BC (smooth-expert)"]
    for name, src in (("BC", "paper"), ("BC (smooth-expert)", "smooth")):
        own = json.loads((runs[src] / "results.json").read_text())["methods"][name]
        assert results["methods"][name] == own  # each row is its own run's, to the byte
    stages = json.loads((base / "pipeline_stages.json").read_text())
    assert stages["config"]["recipes"] == ["paper", "smooth-expert"]
    assert list(stages["stages"]) == ["orbit", "data", "train-bc", "eval-bc", "noise-bc", "smooth-expert/data",
                                      "smooth-expert/train-bc", "smooth-expert/eval-bc", "smooth-expert/noise-bc",
                                      "orthogonality"]
    for src in ("paper", "smooth"):
        for k, rec in json.loads((runs[src] / "pipeline_stages.json").read_text())["stages"].items():
            assert stages["stages"][k]["key"] == rec["key"], k
    text = (base / "report.md").read_text()
    assert "  - `smooth-expert`: the MPC objective" in text and "(recipe smooth-expert)" in text
    # the merged folder is a published report like any other: it regenerates byte for byte
    again = tmp_path / "again"
    shutil.copytree(base / "report_data", again / "report_data")
    shutil.copy(base / "pipeline_stages.json", again / "pipeline_stages.json")
    assert main(["report", "--results", str(again)]) == 0
    for name in ("report.md", "results.json", "performance.png", "noise_boxplot.png", "orthogonality.png"):
        assert (again / name).read_bytes() == (base / name).read_bytes(), name


@pytest.mark.slow
def test_the_merged_report_is_the_single_run_over_both_recipes(runs, tmp_path: Path, capsys) -> None:
    """Against an independent run over both recipes: the same rows, statistics, noise rows and
    stage keys, wall times apart (a policy file records its training time, so the evaluation
    keys, which hash the policy, differ with it: they are compared with their own run's above)."""
    base = _merged(runs, tmp_path, capsys)
    union = _run(tmp_path, "paper,smooth-expert")
    a, b = (json.loads((d / "results.json").read_text()) for d in (base, union))
    assert _untimed(a) == _untimed(b)
    sa, sb = (json.loads((d / "pipeline_stages.json").read_text()) for d in (base, union))
    assert _untimed(sa["config"]) == _untimed(sb["config"]) and list(sa["stages"]) == list(sb["stages"])
    for k in sa["stages"]:
        if not k.split("/")[-1].startswith(("eval-", "noise-")):
            assert sa["stages"][k]["key"] == sb["stages"][k]["key"], k


def _refused(capsys, *argv: str) -> str:
    capsys.readouterr()
    assert main(list(argv)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_another_run_or_the_same_recipe_is_refused_before_anything_is_written(runs, tmp_path: Path, capsys) -> None:
    import re

    base = tmp_path / "published"
    shutil.copytree(runs["paper"], base)
    before = {p.name: p.read_bytes() for p in base.rglob("*") if p.is_file()}
    other = _run(tmp_path, "smooth-expert", "--eval-periods", "3")
    add = ("report", "--results", str(base), "--add-run")
    cases = [((*add, str(other)), r"is another run's report than .*: setting 'eval_periods' is 3 there and 4 here "
                                  r"\(only recipes, workers, trajectory may differ\)$"),
             ((*add, str(runs["paper"])), r"recipe 'paper' is in both "),
             ((*add, str(base)), r"is the report it would be added to$"),
             ((*add, str(tmp_path)), r"is no published pipeline report \(pipeline_stages.json is missing\)$"),
             (("report", "--add-run", str(runs["smooth"])), r"--add-run goes with --results")]
    for argv, pattern in cases:
        line = _refused(capsys, *argv)
        assert re.search(r"^fwuav report: error: " + pattern if pattern.startswith(("recipe", "--")) else pattern,
                         line), line
    assert {p.name: p.read_bytes() for p in base.rglob("*") if p.is_file()} == before
