"""docs/orbits.md's table of the shipped orbits is the shipped files' (the reference orbit's column
and the consistent orbit's, with its change from the reference)."""
from __future__ import annotations

from pathlib import Path

import pytest

from expert.orbit_variables import VARIABLE_NAMES, variables_from_orbit
from fwuav_drake.orbit import shipped_orbit

DOC = Path(__file__).resolve().parents[1] / "docs" / "orbits.md"


def _variables(name: str):
    o = shipped_orbit(name)
    return variables_from_orbit(o.kinematics, o.X0)


def test_the_orbit_table_is_the_shipped_orbits() -> None:
    ref, con = _variables("reference-verbatim"), _variables("consistent")
    rows = {}
    for line in DOC.read_text().splitlines():
        cells = [c.strip() for c in line.split("|")]
        if len(cells) == 10 and cells[1] in VARIABLE_NAMES:
            rows[cells[1]] = cells
    assert set(rows) == set(VARIABLE_NAMES)
    for i, name in enumerate(VARIABLE_NAMES):
        cells = rows[name]
        assert float(cells[2]) == pytest.approx(ref[i], abs=6e-7), name
        assert float(cells[7]) == pytest.approx(con[i], abs=6e-7), name
        change = 0.0 if cells[8] == "0" else float(cells[8])
        assert change == pytest.approx(con[i] - ref[i], abs=6e-7, rel=6e-3), name
