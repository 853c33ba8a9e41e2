"""Every committed data set and policy checkpoint loads, verifies and belongs to its shipped orbit:
the default orbit of its variant, or ``reference-verbatim`` for a ``*-verbatim-orbit`` folder (made
before the reference variant's default became the CG4-periodic orbit)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from expert.mpc import MPCConfig
from expert.mpc_dataset import load_dataset
from fwuav_drake.orbit import DEFAULT_ORBITS, shipped_orbit, shipped_orbit_name, stored_orbit
from learn.checkpoints import load_policy, policy_orbit

ROOT = Path(__file__).resolve().parents[1]
DATA_SETS = sorted(p for p in (ROOT / "data" / "expert").iterdir() if (p / "manifest.json").exists())
POLICIES = sorted((ROOT / "data" / "policies").glob("*/*/train-*/policy.pt"))


def _variant(folder_name: str) -> str:
    return folder_name.split("-")[0]  # "consistent", "consistent-smooth-expert", "reference-verbatim-orbit", ...


def _orbit_name(folder_name: str) -> str:
    """The shipped orbit the folder's name says its artefacts were made on."""
    return "reference-verbatim" if folder_name.endswith("-verbatim-orbit") else DEFAULT_ORBITS[_variant(folder_name)]


def _envelope_member(folder_name: str):
    """``(recipe, air speed)`` of an envelope recipe's forward-orbit data set
    (``<variant>-<recipe>-forward-<speed>``), or None."""
    from learn.recipes import RECIPES

    head, sep, speed = folder_name.rpartition("-forward-")
    recipe = RECIPES.get(head.partition("-")[2]) if sep else None
    return None if recipe is None or not recipe.envelope else (recipe, float(speed))


def _in_recipe(folder_name: str) -> bool:
    """An envelope data set at one of its recipe's air speeds (else one made for a denser envelope)."""
    recipe, speed = _envelope_member(folder_name)
    return speed in dict(recipe.envelope)


def _envelope_set_name(recipe, variant: str, speed: float) -> str:
    """``<variant>-<recipe>-forward-<speed>``, also at a speed the recipe does not (yet) name."""
    return recipe.envelope_data_name(variant, speed) if speed in dict(recipe.envelope) else \
        f"{variant}-{recipe.name}-forward-{speed:g}"


@pytest.mark.parametrize("path", [p for p in DATA_SETS if _envelope_member(p.name) and _in_recipe(p.name)],
                         ids=lambda p: p.name)
def test_committed_envelope_data_set_loads_complete_on_its_orbit(path):
    recipe, speed = _envelope_member(path.name)
    variant = _variant(path.name)
    assert path.name == recipe.envelope_data_name(variant, speed)
    orbit = shipped_orbit(variant, velocity=(speed, 0.0, 0.0))
    ds = load_dataset(path, orbit=orbit, variant=variant, allow_incomplete=False)  # every shard's hash, the orbit
    want = dict(recipe.envelope)[speed]
    assert ds.manifest["target_pairs"] == want and int(np.sum(~ds.is_zero)) == want
    assert ds.manifest["mpc"] == recipe.mpc_config().to_dict()


@pytest.mark.parametrize("path", [p for p in DATA_SETS if _envelope_member(p.name) and not _in_recipe(p.name)],
                         ids=lambda p: p.name)
def test_committed_denser_envelope_data_set_is_made_as_its_recipes(path):
    """A data set at an air speed inside its recipe's envelope that the recipe does not name (made for a
    denser envelope, used by no recipe yet) loads complete on the forward orbit at that speed and has
    the settings of the recipe's data set of that variant at its first forward speed: expert, seed,
    periods, target and zero pairs, sampling."""
    from expert.dataset_files import read_manifest

    recipe, speed = _envelope_member(path.name)
    variant = _variant(path.name)
    assert path.name == _envelope_set_name(recipe, variant, speed)
    assert 0 < speed < max(recipe.air_speeds), (speed, recipe.air_speeds)
    orbit = shipped_orbit(variant, velocity=(speed, 0.0, 0.0))
    ds = load_dataset(path, orbit=orbit, variant=variant, allow_incomplete=False)  # every shard's hash, the orbit
    sibling = path.parent / recipe.envelope_data_name(variant, recipe.envelope[0][0])
    mine, theirs = read_manifest(path / "manifest.json"), read_manifest(sibling / "manifest.json")
    assert _same_machinery(mine) == _same_machinery(theirs)
    assert mine["mpc"] == recipe.mpc_config().to_dict()
    assert int(np.sum(~ds.is_zero)) == mine["target_pairs"] and int(np.sum(ds.is_zero)) == mine["n_zero_pairs"]


@pytest.mark.parametrize("path", [p for p in DATA_SETS if not _envelope_member(p.name)], ids=lambda p: p.name)
def test_committed_data_set_loads_complete(path):
    from learn.recipes import PAPER, RECIPES

    ds = load_dataset(path)  # verifies every shard's hash
    assert ds.manifest["variant"] == _variant(path.name)
    assert shipped_orbit_name(ds.manifest["orbit"]) == _orbit_name(path.name)
    # loading it without an orbit gives its own (stored) orbit, and loading it with that orbit verifies
    orbit = stored_orbit(ds.manifest["orbit"], variant=ds.manifest["variant"], what=str(path))
    assert orbit.fingerprint() == shipped_orbit(_orbit_name(path.name)).fingerprint()
    load_dataset(path, orbit=orbit, variant=orbit.variant)
    # complete at its own target: the paper's 1287 + 300, or the size its recipe names
    recipe = next((r for n, r in RECIPES.items() if path.name.endswith("-" + n)), PAPER)
    want = (recipe.dataset_value("target_pairs", 1287), recipe.dataset_value("n_zero", 300))
    assert (ds.manifest["target_pairs"], ds.manifest["n_zero_pairs"]) == want
    assert int(np.sum(~ds.is_zero)) == want[0] and int(np.sum(ds.is_zero)) == want[1]
    # the recorded MPC settings are a valid configuration of today's code, which reproduces every
    # recorded value (settings added since then are absent from older manifests: their defaults)
    recorded = ds.manifest["mpc"]
    cfg = MPCConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in recorded.items()}).to_dict()
    assert {k: cfg[k] for k in recorded} == recorded


@pytest.mark.parametrize("path", POLICIES, ids=lambda p: f"{p.parent.parent.parent.name}/{p.parent.parent.name}/{p.parent.name}")
def test_committed_policy_loads_for_its_orbit(path):
    from learn.checkpoints import read_policy_metadata
    from learn.recipes import RECIPES

    # the folder says the recipe: a recipe's name, or one followed by what else differs (-verbatim-orbit), or robust
    folder = path.parent.parent.name
    # (checkpoints that `fwuav train` made on a recipe's data set before it took --recipe record none)
    recipe = read_policy_metadata(path)["hyperparameters"].get("recipe")
    if recipe is not None and folder != "robust":
        assert folder.startswith(recipe) and (folder == recipe or folder not in RECIPES), (folder, recipe)
    variant, folder = path.parent.parent.parent.name, path.parent.parent.name  # <variant>/<recipe>/train-<method>
    orbit = policy_orbit(path, variant=variant)  # the orbit stored in the checkpoint, not the variant's default
    name = "reference-verbatim" if folder.endswith("-verbatim-orbit") else DEFAULT_ORBITS[variant]
    assert orbit.fingerprint() == shipped_orbit(name).fingerprint()
    policy = load_policy(path, orbit=orbit, variant=variant)
    out = policy(np.zeros((2, 12)))
    assert out.shape == (2, 60) and np.all(np.isfinite(out))


def _same_machinery(manifest: dict) -> dict:
    """A data set's settings apart from what names its model and orbit (and its shards)."""
    return {k: v for k, v in manifest.items() if k not in ("variant", "orbit", "model", "shards", "complete")}


@pytest.mark.parametrize("path", [p for p in DATA_SETS if _envelope_member(p.name) and _variant(p.name) != "consistent"],
                         ids=lambda p: p.name)
def test_envelope_data_sets_of_both_variants_are_made_alike(path):
    """Each variant's envelope data set at a speed has the consistent one's settings (expert, seed,
    periods, target pairs, zero pairs, sampling): only the model and the orbit differ."""
    from expert.dataset_files import read_manifest

    recipe, speed = _envelope_member(path.name)
    twin = path.parent / _envelope_set_name(recipe, "consistent", speed)
    if not (twin / "manifest.json").exists():
        pytest.skip(f"no consistent twin {twin.name}")
    mine, theirs = read_manifest(path / "manifest.json"), read_manifest(twin / "manifest.json")
    assert _same_machinery(mine) == _same_machinery(theirs)
    assert mine["complete"] and mine["variant"] == _variant(path.name) != theirs["variant"]


CONDITIONED = [p for p in POLICIES if "envelope" in p.parent.parent.name]


@pytest.mark.parametrize("path", CONDITIONED, ids=lambda p: f"{p.parent.parent.parent.name}/{p.parent.name}")
def test_committed_conditioned_policy_flies_its_envelope_and_refuses_outside(path):
    """A committed envelope policy loads bound to every forward orbit of its variant in its envelope
    (the 0.25 m/s member, between its training speeds, included) with finite slopes, and refuses the
    other variant's orbit and a speed beyond its envelope in one line."""
    from learn.checkpoints import read_policy_metadata
    from learn.flight_condition import FlightEnvelope

    variant = path.parent.parent.parent.name
    envelope = FlightEnvelope.from_dict(read_policy_metadata(path)["envelope"])
    assert envelope.variant == variant and envelope.air_speeds == (0.0, 0.3, 0.5, 1.0)
    for speed in (0.0, 0.25, 0.5, 1.0):
        orbit = shipped_orbit(variant, velocity=(speed, 0.0, 0.0))
        out = load_policy(path, orbit=orbit)(np.zeros((2, 12)))
        assert out.shape == (2, 60) and np.all(np.isfinite(out))
    other = "consistent" if variant == "reference" else "reference"
    for orbit, why in ((shipped_orbit(other, velocity=(0.5, 0.0, 0.0)), f"of the {other!r} variant"),
                       (shipped_orbit(variant, velocity=(1.5, 0.0, 0.0)), "beyond the envelope's 1 m/s")):
        with pytest.raises(ValueError, match=why) as err:
            load_policy(path, orbit=orbit)
        assert "\n" not in str(err.value)
