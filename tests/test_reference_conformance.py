"""The ``reference`` variant reproduces the stored reference dynamics to round-off."""
from __future__ import annotations

import numpy as np
import pytest

from fwuav_drake import FlappingWingModel, Morphology, WingKinematics
from fwuav_drake.orbit import load_orbit


def group_error(a: np.ndarray, b: np.ndarray) -> float:
    """Largest deviation relative to the group's largest magnitude over the trajectory."""
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


@pytest.fixture(scope="module")
def terms(reference_json, reference_traj):
    model = FlappingWingModel(
        kinematics=WingKinematics.from_dict(reference_json["wing_kinematics"]),
        variant="reference",
        morphology=Morphology.from_dict(reference_json["morphology"]),
    )
    # stored R is orthogonal to ~3e-7 only: evaluate it as it is
    return model.terms(reference_traj["t"], reference_traj["X"], validate=False)


def test_acceleration_matches_stored_xdot(terms, reference_traj):
    ref = reference_traj["X_dot"][12:18].T
    assert group_error(terms.acceleration[:, 0:3], ref[:, 0:3]) < 1e-11
    assert group_error(terms.acceleration[:, 3:6], ref[:, 3:6]) < 1e-11


@pytest.mark.parametrize(
    "name,index",
    [("Q_R", 0), ("Q_L", 1), ("Q_A", 2)],
)
def test_appendage_attitudes(terms, reference_traj, name, index):
    assert group_error(terms.Q[index], np.moveaxis(reference_traj[name], -1, 0)) < 1e-12


@pytest.mark.parametrize("index,name", [(0, "R"), (1, "L"), (2, "A")])
def test_appendage_rates(terms, reference_traj, index, name):
    assert group_error(terms.W[index], reference_traj[f"W_{name}"].T) < 1e-12
    assert group_error(terms.W_dot[index], reference_traj[f"W_{name}_dot"].T) < 1e-12


@pytest.mark.parametrize("name", ["F_R", "F_L", "M_R", "M_L", "f_a", "f_g"])
def test_forces(terms, reference_traj, name):
    assert group_error(getattr(terms, name), reference_traj[name].T) < 1e-11


def test_wing_euler_angles(terms, reference_traj):
    assert group_error(terms.euler_R, reference_traj["Euler_R"].T) < 1e-12


def test_packaged_reference_orbit_is_the_stored_one(reference_dir, reference_json, reference_orbit):
    converted = load_orbit(reference_dir / "hover_orbit.json")
    assert converted.variant == "reference"
    assert np.array_equal(reference_orbit.X0, converted.X0)
    assert reference_orbit.kinematics == converted.kinematics
    assert reference_orbit.morphology == Morphology.from_dict(reference_json["morphology"])
    assert "fdcl-gwu/FWUAV" in reference_orbit.info["provenance"]
