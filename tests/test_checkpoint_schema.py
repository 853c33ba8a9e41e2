"""Checkpoint metadata are checked like the weights (``learn/checkpoint_schema.py``, issue 29 item 6):
every field's type, non-finite weights and scales, the architecture by name and shape, and a
metadata checksum; each refusal one line naming the file."""
from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from fwuav_drake.cli import main
from learn.checkpoint_schema import metadata_checksum
from learn.checkpoints import _checksum, load_policy, read_policy_metadata, save_policy
from learn.demonstrations import synthetic_demonstrations
from learn.ensemble_net import EnsembleNet
from learn.learned_policy import LearnedPolicy
from learn.network import CascadeForwardNet

SCALES = [0.1] * 12


def _net(seed: int) -> CascadeForwardNet:
    data = synthetic_demonstrations(np.random.default_rng(seed), n_expert=30, n_zero=3)
    net = CascadeForwardNet(hidden=3).configure(data.inputs, data.targets)
    return net.initialise(torch.Generator().manual_seed(seed))


@pytest.fixture(scope="module")
def payloads(tmp_path_factory) -> dict[str, dict]:
    d = tmp_path_factory.mktemp("ckpt")
    single = LearnedPolicy(_net(0), scales=np.array(SCALES), variant="reference", orbit={"variant": "reference"},
                           algorithm="bc", hyperparameters={"hidden": 3})
    ensemble = LearnedPolicy(EnsembleNet([_net(1), _net(2)]), scales=np.array(SCALES), variant="reference",
                             orbit={"variant": "reference"}, algorithm="bc")
    out = {}
    for name, policy in (("v1", single), ("v3", ensemble)):
        p = save_policy(policy, d / f"{name}.pt")
        load_policy(p)  # a good file loads
        out[name] = torch.load(p, weights_only=True)
    return out


def _write(tmp_path: Path, payload: dict, *, resign: bool = False) -> Path:
    """``payload`` as a checkpoint; ``resign``: an attacker's file, both checksums recomputed."""
    if resign:
        payload["checksum"] = _checksum(payload["state_dict"])
        payload["metadata_checksum"] = metadata_checksum(payload)
    path = tmp_path / "crafted.pt"
    torch.save(payload, path)
    return path


def _refused(path: Path, *words: str) -> None:
    with pytest.raises(ValueError) as err:
        load_policy(path)
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg, msg
    for w in words:
        assert w in msg, msg


def _set(key, value):
    return lambda p: p.update({key: value})


@pytest.mark.parametrize("edit, words", [
    (_set("format_version", None), ["format_version must be an integer"]),
    (_set("format_version", "abc"), ["format_version must be an integer"]),
    (lambda p: p.pop("format_version"), ["format_version must be an integer"]),
    (_set("architecture", {}), ["architecture must be a non-empty object"]),
    (_set("architecture", None), ["architecture must be a non-empty object"]),
    (lambda p: p["architecture"].pop("hidden"), ["unusable architecture"]),
    (lambda p: p["state_dict"].update(W1=[[1.0]]), ["state_dict entry 'W1' is a list, not a tensor"]),
    (_set("state_dict", [1, 2]), ["not a mapping of named tensors"]),
    (_set("error_integral", {"channels": [0], "leak": 0.1}), ["error_integral must be stored as JSON text"]),
    (_set("orbit", "not json"), ["orbit is not valid JSON"]),
    (_set("hyperparameters", "{"), ["hyperparameters is not valid JSON"]),
    (_set("history", "x"), ["history is not valid JSON"]),
    (_set("hyperparameters", "[1]"), ["hyperparameters must hold a JSON object"]),
    (_set("scales", [math.nan] * 12), ["scales must be positive finite numbers"]),
    (_set("scales", [math.inf] * 12), ["scales must be positive finite numbers"]),
    (_set("scales", [-1.0] * 12), ["scales must be positive finite numbers"]),
    (_set("algorithm", 3), ["algorithm must be text"]),
    (_set("variant", ["reference"]), ["variant must be text or null"]),
])
def test_a_malformed_field_is_one_line(payloads, tmp_path, edit, words) -> None:
    payload = copy.deepcopy(payloads["v1"])
    edit(payload)
    _refused(_write(tmp_path, payload), *words)


@pytest.mark.parametrize("kind, key", [("v1", "W2"), ("v1", "b2"), ("v3", "members.1.W1")])
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_weights_are_refused_even_with_their_checksums_redone(payloads, tmp_path, kind, key, bad) -> None:
    payload = copy.deepcopy(payloads[kind])
    payload["state_dict"][key].view(-1)[0] = bad
    _refused(_write(tmp_path, payload, resign=True), f"{key} holds non-finite values")


def test_an_architecture_mismatch_is_one_line(payloads, tmp_path) -> None:
    payload = copy.deepcopy(payloads["v1"])
    payload["architecture"]["hidden"] = 4
    _refused(_write(tmp_path, payload, resign=True), "do not fit its architecture", "W1 has shape (3, 12), expected (4, 12)")
    payload = copy.deepcopy(payloads["v1"])
    payload["state_dict"]["extra"] = torch.zeros(2, dtype=torch.float64)
    _refused(_write(tmp_path, payload, resign=True), "unexpected ['extra']")


def test_the_checksum_covers_the_metadata(payloads, tmp_path) -> None:
    payload = copy.deepcopy(payloads["v1"])
    payload["variant"] = "consistent"  # weights untouched: the weight checksum still matches
    _refused(_write(tmp_path, payload), "metadata do not match the stored metadata checksum")
    payload = copy.deepcopy(payloads["v1"])
    payload["hyperparameters"] = json.dumps({"hidden": 99})
    _refused(_write(tmp_path, payload), "metadata checksum")
    # a file written before the metadata checksum existed is read as before
    old = copy.deepcopy(payloads["v1"])
    del old["metadata_checksum"]
    assert read_policy_metadata(_write(tmp_path, old))["variant"] == "reference"


def test_the_cli_names_the_file(payloads, tmp_path, capsys) -> None:
    payload = copy.deepcopy(payloads["v1"])
    payload["orbit"] = "{"
    path = _write(tmp_path, payload)
    assert main(["policy", "info", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(path) in err and "orbit is not valid JSON" in err
