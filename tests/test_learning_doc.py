"""docs/learning.md describes the present: at most 400 lines, no timestamps or work-log numbering,
and its table of shipped numbers is the committed ``results.json`` files' (rendered here); the lab
notes, README.md, docs/*.md and the README.md files under docs/results/ and data/ carry no timestamps
or work-log numbering either, and every relative link in the docs lands on a file and heading."""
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


# The project's other docs: README.md, every docs/*.md, and the README.md files of docs/results/ and
# data/ describe the present too, and every relative link in them lands on a file (and heading).
WORK_LOG_PATTERNS = (r"\b20\d\d-\d\d-\d\d\b", r"\bUTC\b", r"\b[Ss]ession \d+", r"\b[Ii]ssue \d+")
MACHINE_PATH = re.compile(r"(?<![\w.~])/(?:work|home|Users|root)/")
MARKDOWN_LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
FENCED_BLOCK = re.compile(r"^(```|~~~).*?^\1", flags=re.S | re.M)


def project_docs() -> list[Path]:
    """README.md, docs/*.md and every README.md under docs/results/ and data/."""
    docs = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    docs += sorted((ROOT / "docs" / "results").rglob("README.md")) + sorted((ROOT / "data").rglob("README.md"))
    return docs


def heading_anchors(path: Path) -> set[str]:
    """GitHub's anchors of a Markdown file's headings (lower case, punctuation dropped, spaces to
    hyphens, ``-1``, ``-2`` ... for repeats)."""
    text = FENCED_BLOCK.sub("", path.read_text())
    anchors: set[str] = set()
    seen: dict[str, int] = {}
    for m in re.finditer(r"^#{1,6}\s+(.*?)\s*#*\s*$", text, flags=re.M):
        slug = re.sub(r"[^\w\- ]", "", m.group(1).strip().lower()).replace(" ", "-")
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        anchors.add(slug if n == 0 else f"{slug}-{n}")
    return anchors


def relative_links(path: Path) -> list[str]:
    """Link targets outside code, without a URL scheme (http:, mailto:, ...)."""
    text = re.sub(r"`[^`\n]*`", "", FENCED_BLOCK.sub("", path.read_text()))
    return [t for t in MARKDOWN_LINK.findall(text) if not re.match(r"[A-Za-z][\w+.-]*:", t)]


def test_the_project_docs_are_found() -> None:
    names = {p.relative_to(ROOT).as_posix() for p in project_docs()}
    assert {"README.md", "docs/expert.md", "docs/orbits.md", "docs/performance.md"} <= names


def test_project_docs_carry_no_timestamps_work_log_numbering_or_machine_paths() -> None:
    found = []
    for path in project_docs():
        for number, line in enumerate(path.read_text().splitlines(), 1):
            for pattern in WORK_LOG_PATTERNS:
                if re.search(pattern, line):
                    found.append(f"{path.relative_to(ROOT)}:{number}: {pattern}: {line.strip()[:80]}")
            if MACHINE_PATH.search(line):
                found.append(f"{path.relative_to(ROOT)}:{number}: absolute path: {line.strip()[:80]}")
    assert not found, "\n".join(found)


def test_relative_links_in_the_project_docs_land_on_files_and_headings() -> None:
    broken, n_links = [], 0
    for path in project_docs():
        for target in relative_links(path):
            n_links += 1
            file_part, _, anchor = target.partition("#")
            linked = (path.parent / file_part).resolve() if file_part else path
            where = f"{path.relative_to(ROOT)}: ({target})"
            if not linked.exists():
                broken.append(f"{where}: no such file")
            elif anchor and linked.suffix == ".md" and anchor not in heading_anchors(linked):
                broken.append(f"{where}: no heading with that anchor")
    assert n_links > 20
    assert not broken, "\n".join(broken)


def test_the_anchor_rule_is_githubs() -> None:
    # Headings of this project's shapes, with GitHub's anchors.
    assert heading_anchors(ROOT / "docs" / "expert.md") >= {
        "moving-orbits-and-wind-the-offset-free-expert-expertoffset_freepy",
        "the-compiled-kernel-and-tangent-jacobians",
    }
