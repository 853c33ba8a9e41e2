"""docs/layout.md stays in step with the tree: it names every module of the four packages, and
every path it names exists."""
from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYOUT = ROOT / "docs" / "layout.md"


def _named_paths() -> set[str]:
    return set(re.findall(r"`((?:fwuav_drake|expert|learn|lab)/[\w/]+\.py)`", LAYOUT.read_text()))


def test_layout_names_every_module():
    modules = {p.relative_to(ROOT).as_posix() for layer in ("fwuav_drake", "expert", "learn", "lab")
               for p in (ROOT / layer).rglob("*.py") if p.name != "__init__.py"}  # fmt: skip
    missing = sorted(modules - _named_paths())
    assert not missing, "modules missing from docs/layout.md:\n" + "\n".join(missing)


def test_layout_names_no_stale_module():
    stale = sorted(p for p in _named_paths() if not (ROOT / p).is_file())
    assert not stale, "docs/layout.md names modules that do not exist:\n" + "\n".join(stale)
