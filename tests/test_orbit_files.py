"""Orbit files: round trip, and refusal of corrupt or mismatched content."""
from __future__ import annotations

import json

import numpy as np
import pytest

from fwuav_drake.orbit import default_orbit, load_orbit, save_orbit


def test_round_trip(tmp_path):
    orbit = default_orbit("consistent")
    path = save_orbit(orbit, tmp_path / "o.json")
    back = load_orbit(path)
    assert np.array_equal(back.X0, orbit.X0) and np.array_equal(back.scales, orbit.scales)
    assert back.kinematics == orbit.kinematics and back.morphology == orbit.morphology
    assert back.variant == "consistent"


@pytest.mark.parametrize("mechanics", [None, "published"])
def test_orbit_made_under_other_mechanics_is_refused(tmp_path, mechanics):
    data = default_orbit("consistent").to_dict()
    if mechanics is None:
        del data["model"]["mechanics"]
    else:
        data["model"]["mechanics"] = mechanics
    (tmp_path / "o.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match="mechanics.*re-solve"):
        load_orbit(tmp_path / "o.json")


def test_corrupt_and_incomplete_files(tmp_path):
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_orbit(tmp_path / "bad.json")
    data = default_orbit("reference").to_dict()
    del data["X0"]
    (tmp_path / "inc.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match="missing field 'X0'"):
        load_orbit(tmp_path / "inc.json")
    data = default_orbit("reference").to_dict()
    data["X0"][4] = 0.5  # R no longer a rotation
    (tmp_path / "rot.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match="not a rotation"):
        load_orbit(tmp_path / "rot.json")
    with pytest.raises(FileNotFoundError):
        load_orbit(tmp_path / "missing.json")


def test_atomic_writes_make_ordinary_files(tmp_path):
    """Saved artefacts get the usual permissions (not mkstemp's 0600) and no temporary is left."""
    import os

    from fwuav_drake.fileio import atomic_write_json

    path = atomic_write_json(tmp_path / "sub" / "a.json", {"a": 1})
    mask = os.umask(0)
    os.umask(mask)
    assert os.stat(path).st_mode & 0o777 == 0o666 & ~mask
    assert json.loads(path.read_text()) == {"a": 1}
    assert [p.name for p in path.parent.iterdir()] == ["a.json"]


def test_fingerprint_difference_names_the_first_differing_entry():
    from fwuav_drake.orbit import fingerprint_difference

    fp = default_orbit("consistent").fingerprint()
    assert fingerprint_difference(json.loads(json.dumps(fp)), fp) is None  # a JSON round trip agrees
    moved = dict(fp, frequency=fp["frequency"] * (1 + 1e-9))
    assert fingerprint_difference(fp, moved) == ("frequency", fp["frequency"], moved["frequency"])
    key, a, b = fingerprint_difference(fp, dict(fp, variant="reference", X0=fp["X0"][:17]))
    assert (key, a, b) == ("X0", fp["X0"], fp["X0"][:17])  # sorted order: "X0" before "variant"
    assert fingerprint_difference(fp, {k: v for k, v in fp.items() if k != "scales"})[0] == "scales"
