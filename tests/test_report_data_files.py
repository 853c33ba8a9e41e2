"""``fwuav report --results DIR`` reads its data from DIR only, and a damaged ``report_data/`` is one
line naming the file (issue 29 item 8)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from fwuav_drake.cli import main

PUBLISHED = Path(__file__).resolve().parents[1] / "docs" / "results" / "consistent"


@pytest.fixture
def results(tmp_path: Path) -> Path:
    if not (PUBLISHED / "report_data" / "report_data.json").is_file():
        pytest.skip("no committed report data")
    d = tmp_path / "consistent"
    d.mkdir()
    shutil.copytree(PUBLISHED / "report_data", d / "report_data")
    shutil.copy(PUBLISHED / "pipeline_stages.json", d / "pipeline_stages.json")
    return d


def _meta(results: Path) -> dict:
    return json.loads((results / "report_data" / "report_data.json").read_text())


def _write_meta(results: Path, meta: dict) -> None:
    (results / "report_data" / "report_data.json").write_text(json.dumps(meta))


def _refused(results: Path, capsys, *words: str) -> None:
    rc = main(["report", "--results", str(results)])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1, err
    for w in words:
        assert w in err, err
    assert "Traceback" not in err and "allow_pickle" not in err
    assert not (results / "report.md").exists()  # refused before anything was written


def test_the_published_folder_still_renders(results: Path, capsys) -> None:
    assert main(["report", "--results", str(results)]) == 0
    assert (results / "report.md").is_file()


def test_a_truncated_npz_names_the_file(results: Path, capsys) -> None:
    f = results / "report_data" / "bc.npz"
    f.write_bytes(f.read_bytes()[:100])
    _refused(results, capsys, f"report data file {f} is unreadable or corrupt")


@pytest.mark.parametrize("drop", ["rows", "file"])
def test_missing_keys_are_one_line(results: Path, capsys, drop: str) -> None:
    meta = _meta(results)
    if drop == "rows":
        del meta["rows"]
    else:
        del meta["rows"][0]["file"]
    _write_meta(results, meta)
    _refused(results, capsys, "report_data.json is malformed", f"'{drop}'")


@pytest.mark.parametrize("name", ["../../../../etc/passwd", "/etc/passwd", "..", "sub/bc.npz", 7])
def test_paths_stay_in_the_folder(results: Path, capsys, name) -> None:
    meta = _meta(results)
    meta["rows"][0]["file"] = name
    _write_meta(results, meta)
    _refused(results, capsys, "which is not a file name in")


def test_a_linked_data_file_is_refused(results: Path, tmp_path: Path, capsys) -> None:
    f = results / "report_data" / "bc.npz"
    outside = tmp_path / "outside.npz"
    f.rename(outside)
    f.symlink_to(outside)
    _refused(results, capsys, f"report data file {f} is a symbolic link")


def test_a_list_for_metadata_is_one_line(results: Path, capsys) -> None:
    (results / "report_data" / "report_data.json").write_text("[1, 2]")
    _refused(results, capsys, "does not hold a JSON object")
    (results / "report_data" / "report_data.json").write_text('{"format": ')
    _refused(results, capsys, "report_data.json is not valid JSON")
