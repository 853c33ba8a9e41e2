"""A bad policy file is one line naming the file, whichever loader reads it."""
import pytest

from fwuav_drake.slope_policies import load_slope_policy
from learn.checkpoints import load_any_policy


def test_corrupt_json_policy_names_the_file(tmp_path):
    bad = tmp_path / "slopes.json"
    bad.write_text("{\n")
    with pytest.raises(ValueError) as info:
        load_slope_policy(str(bad))
    assert str(bad) in str(info.value) and "\n" not in str(info.value)


def test_corrupt_checkpoint_is_one_line(tmp_path):
    bad = tmp_path / "policy.pt"
    bad.write_bytes(b"PK\x03\x04 truncated zip")
    with pytest.raises(ValueError) as info:
        load_any_policy(str(bad))
    assert str(info.value) == f"not a policy checkpoint (or corrupt): {bad}"
