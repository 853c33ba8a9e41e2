"""Every committed policy checkpoint (``data/policies/**/policy.pt``) still loads, with the kind its
format says (``learn.checkpoints``: ``kind`` from version 4, the version's meaning before), on the
orbit it stores; and a file written now round-trips with its ``kind``."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINTS = sorted((ROOT / "data" / "policies").rglob("policy.pt"))


def test_there_are_committed_checkpoints() -> None:
    assert len(CHECKPOINTS) >= 20


@pytest.mark.parametrize("path", CHECKPOINTS, ids=[p.parent.relative_to(ROOT / "data" / "policies").as_posix()
                                                   for p in CHECKPOINTS])
def test_every_committed_checkpoint_loads_with_its_kind(path: Path) -> None:
    from learn.checkpoints import load_policy_on_its_orbit, policy_kinds, read_policy_metadata

    meta = read_policy_metadata(path)
    assert meta["kind"] in policy_kinds()
    expected = {1: "network", 2: "integral", 3: "ensemble"}.get(meta["format_version"], meta["kind"])
    assert meta["kind"] == expected
    assert (meta["kind"] == "ensemble") == ("ensemble_members" in meta)
    policy, orbit = load_policy_on_its_orbit(path)
    assert policy.variant == orbit.variant == meta["variant"]
    out = policy(np.zeros((1, policy.n_inputs)))
    assert out.shape == (1, 60) and np.all(np.isfinite(out))


#: The raw slopes every 12-input checkpoint gave, before the conditioned kind existed, on the inputs
#: ``numpy.random.default_rng(0).normal(size=(2, n_inputs))`` (written by the code of that commit,
#: loading each checkpoint on its own orbit; the reference smooth-expert BC and COIL, since re-made by
#: their pipeline stages, from the new files); a checkpoint committed since is not in it.
HOVER_OUTPUTS = ROOT / "tests" / "data" / "hover_policy_outputs.json"


@pytest.mark.parametrize("path", CHECKPOINTS, ids=[p.parent.relative_to(ROOT / "data" / "policies").as_posix()
                                                   for p in CHECKPOINTS])
def test_hover_checkpoints_fly_as_before(path: Path) -> None:
    import json

    from learn.checkpoints import load_policy_on_its_orbit

    key = path.relative_to(ROOT / "data" / "policies").as_posix()
    recorded = json.loads(HOVER_OUTPUTS.read_text())
    if key not in recorded:
        from learn.checkpoints import read_policy_metadata

        assert read_policy_metadata(path)["kind"] == "conditioned", f"{key}: a hover checkpoint without recorded outputs"
        pytest.skip("a conditioned checkpoint (tests/test_conditioned_policy.py)")
    policy, _ = load_policy_on_its_orbit(path)
    x = np.random.default_rng(0).normal(size=(2, policy.n_inputs))
    np.testing.assert_array_equal(policy(x), np.array(recorded[key]))


def test_every_recorded_hover_checkpoint_is_still_committed() -> None:
    import json

    recorded = set(json.loads(HOVER_OUTPUTS.read_text()))
    assert recorded <= {p.relative_to(ROOT / "data" / "policies").as_posix() for p in CHECKPOINTS}
    assert len(recorded) >= 32
