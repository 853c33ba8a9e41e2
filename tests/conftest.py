"""Shared fixtures. Tests that need ``../shared`` (the reference data) skip cleanly without it."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
REFERENCE = SHARED / "reference"


@pytest.fixture(scope="session")
def reference_dir() -> Path:
    if not (REFERENCE / "hover_orbit.json").exists():
        pytest.skip("../shared/reference is not available")
    return REFERENCE


@pytest.fixture(scope="session")
def reference_json(reference_dir: Path) -> dict:
    return json.loads((reference_dir / "hover_orbit.json").read_text())


@pytest.fixture(scope="session")
def reference_traj(reference_dir: Path):
    return dict(np.load(reference_dir / "hover_trajectory.npz"))


@pytest.fixture(scope="session")
def reference_orbit():
    """The verbatim reference orbit (``reference-verbatim``), the one ``../shared/reference`` was made
    on: conformance tests compare against it, not the reference variant's CG4-periodic default."""
    from fwuav_drake.orbit import shipped_orbit

    return shipped_orbit("reference-verbatim")


@pytest.fixture(scope="session")
def reference_model(reference_orbit):
    return reference_orbit.model()
