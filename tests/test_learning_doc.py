"""docs/learning.md describes the present: at most 400 lines, no timestamps or work-log numbering,
and its table of shipped numbers is the committed ``results.json`` files' (rendered here)."""
from __future__ import annotations

import json
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "learning.md"


def results_table() -> str:
    """The shipped rows of every variant's committed report, one line each."""
    lines = ["| variant | row | diverged of 12291 | `b` | `t_T` |", "|---|---|---|---|---|"]
    for variant in ("consistent", "reference"):
        methods = json.loads((ROOT / "docs" / "results" / variant / "results.json").read_text())["methods"]
        for row, m in methods.items():
            x = m["metrics"]
            n, frac = x["n_runs"], x["divergence_fraction"]
            diverged = round(frac * n)
            b = "-" if x.get("bound") is None else f"{x['bound']:.3g}"
            t = "-" if x.get("t_T_periods") is None else str(x["t_T_periods"])
            assert n == 12291
            lines.append(f"| {variant} | {row} | {diverged} | {b} | {t} |")
    return "\n".join(lines)


def test_the_results_table_is_the_committed_results() -> None:
    text = DOC.read_text()
    block = text.split("<!-- results-table -->\n")[1].split("\n<!-- /results-table -->")[0]
    assert block == results_table()


def test_learning_md_is_short_and_of_the_present() -> None:
    text = DOC.read_text()
    assert len(text.splitlines()) <= 400
    for pattern in (r"\b20\d\d-\d\d-\d\d\b", r"\bUTC\b", r"\b[Ss]ession \d+", r"\b[Ii]ssue \d+", r"\bitem \d+"):
        assert not re.search(pattern, text), pattern


def test_lab_notes_carry_no_timestamps_or_work_log_numbering() -> None:
    text = (ROOT / "lab" / "NOTES.md").read_text()
    for pattern in (r"\b20\d\d-\d\d-\d\d\b", r"\bUTC\b", r"\b[Ss]ession \d+", r"\b[Ii]ssue \d+"):
        assert not re.search(pattern, text), pattern
