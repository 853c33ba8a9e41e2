"""Every committed report with its ``report_data/`` regenerates byte for byte (issue 14): ``fwuav
report --results`` on a copy of its data and stage records rewrites the same text, table data and
figures, without the pipeline's stage cache."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from fwuav_drake.cli import main

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
REPORTS = sorted(p.parent.parent for p in RESULTS.rglob("report_data/report_data.json"))
FILES = ("report.md", "results.json", "performance.png", "noise_boxplot.png", "closed_loop.png", "orthogonality.png")


def test_every_published_pipeline_report_has_its_data():
    """Every committed pipeline report (a folder with ``pipeline_stages.json``) can be regenerated:
    none is left without ``report_data/`` (the verbatim-orbit one was re-run with ``--orbit``)."""
    published = {p.parent.relative_to(RESULTS).as_posix() for p in RESULTS.rglob("pipeline_stages.json")}
    assert {p.relative_to(RESULTS).as_posix() for p in REPORTS} == published
    # one folder per variant (its table holds every recipe's rows), and the verbatim orbit's run inside it
    assert published == {"consistent", "reference", "reference/verbatim-orbit"}
    assert {p.name for p in RESULTS.iterdir() if p.is_dir()} == {"consistent", "reference"}


@pytest.mark.parametrize("folder", REPORTS, ids=[p.relative_to(RESULTS).as_posix() for p in REPORTS])
def test_a_committed_report_regenerates_byte_for_byte(folder: Path, tmp_path: Path, capsys):
    work = tmp_path / folder.name
    shutil.copytree(folder / "report_data", work / "report_data")
    shutil.copy(folder / "pipeline_stages.json", work / "pipeline_stages.json")
    assert main(["report", "--results", str(work)]) == 0
    capsys.readouterr()
    for name in FILES:
        if (folder / name).exists():
            assert (work / name).read_bytes() == (folder / name).read_bytes(), f"{folder.name}/{name} differs"
