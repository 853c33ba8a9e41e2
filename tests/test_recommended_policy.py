"""One place says which policy to use: ``data/policies/recommended.json`` (``{variant: {method:
path}}``), read by :func:`learn.checkpoints.recommended_policy`, the examples and the docs."""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from learn.checkpoints import RECOMMENDED_FILE, read_policy_metadata, recommended_policy

ROOT = Path(__file__).resolve().parents[1]


def _table() -> dict[str, dict[str, str]]:
    return json.loads(RECOMMENDED_FILE.read_text())


def test_every_recommended_policy_is_a_committed_checkpoint_of_its_variant_and_method() -> None:
    table = _table()
    assert set(table) == {"consistent", "reference"}
    for variant, methods in table.items():
        assert set(methods) == {"bc", "dagger", "dart", "coil"}
        for method, rel in methods.items():
            path = recommended_policy(variant, method)
            assert path == ROOT / rel and re.fullmatch(rf"data/policies/{variant}/[\w-]+/train-{method}/policy\.pt", rel)
            meta = read_policy_metadata(path)
            assert meta["variant"] == variant and meta["algorithm"] == method


def test_unknown_pairs_are_refused_in_one_line() -> None:
    with pytest.raises(ValueError, match=r"^no recommended policy for variant 'consistent' and method 'ppo' \(known: "):
        recommended_policy("consistent", "ppo")


def test_the_policies_readme_table_is_the_file() -> None:
    text = (ROOT / "data" / "policies" / "README.md").read_text()
    block = text.split("<!-- recommended -->")[1].split("<!-- /recommended -->")[0]
    rows = re.findall(r"^\| (\w+) \| (\w+) \| `([^`]+)` \|$", block, flags=re.M)
    assert rows == [(v, m, p) for v, ms in _table().items() for m, p in ms.items()]


def test_the_examples_read_the_file() -> None:
    for example in ("learned_policy_in_drake.py", "gust_in_drake.py"):
        assert "recommended_policy(" in (ROOT / "examples" / example).read_text()
