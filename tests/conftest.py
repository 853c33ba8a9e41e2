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


@pytest.fixture(scope="session")
def cg4_orbit():
    """The reference variant's default orbit ``reference-cg4`` (shipped: no ``../shared`` needed)."""
    from fwuav_drake.orbit import shipped_orbit

    return shipped_orbit("reference-cg4")


@pytest.fixture(scope="session")
def cg4_synthetic_demos(cg4_orbit):
    """240 synthetic expert pairs + 30 zero pairs labelled as ``reference-cg4``'s (for fits that check the orbit)."""
    import numpy as np

    from learn.demonstrations import synthetic_demonstrations

    meta = {"variant": cg4_orbit.variant, "orbit": cg4_orbit.fingerprint(), "scales": cg4_orbit.scales.tolist()}
    return synthetic_demonstrations(np.random.default_rng(0), n_expert=240, n_zero=30, metadata=meta)


@pytest.fixture()
def one_torch_thread():
    """Fits on one torch thread (their results do not depend on it; the suite's other process keeps the other core)."""
    from learn.trainers import torch_threads

    with torch_threads(1):
        yield
