"""The schema of a policy checkpoint's fields (``learn/checkpoints.py``), checked like its weights.

:func:`check_fields` runs on every loaded payload, before anything reads a field: each field has
its type (``format_version`` an integer, ``state_dict`` tensors by name, ``architecture`` an
object the network accepts, ``orbit``/``hyperparameters``/``history`` and each registered controller-state kind's
settings field (:mod:`learn.checkpoint_kinds`) JSON text of the right kind, ``scales`` positive finite numbers). :func:`check_content` runs once the
version's own rules have passed: every weight tensor has its architecture's name and shape and is
finite, and the ``metadata_checksum`` (SHA-256 of every field but the weights and the two
checksums, :func:`metadata_checksum`) matches when the file has one (files written before it was
recorded are read as before). Each refusal is one ``ValueError`` line naming the file.
"""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

import torch

__all__ = ["check_fields", "check_content", "metadata_checksum"]

#: the fields stored as JSON text, and the JSON kinds each may hold
_JSON_FIELDS = {"orbit": (dict, type(None)), "hyperparameters": (dict,), "history": (dict, list, type(None)),
                "envelope": (dict,)}
_TEXT_OR_NONE = ("variant", "dataset_fingerprint", "package_version")
_NOT_METADATA = ("state_dict", "checksum", "metadata_checksum")


def metadata_checksum(payload: dict[str, Any]) -> str:
    """SHA-256 of the canonical JSON of every field but the weights and the checksums."""
    meta = {k: v for k, v in payload.items() if k not in _NOT_METADATA}
    return hashlib.sha256(json.dumps(meta, sort_keys=True, default=str).encode()).hexdigest()


def _kind(value: Any) -> str:
    return "null" if value is None else type(value).__name__


def check_fields(payload: dict[str, Any], path: Path) -> None:
    """One ``ValueError`` line unless every field present has its type (see the module docstring)."""
    where = f"policy file {path}"
    v = payload.get("format_version")
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ValueError(f"{where} is corrupt: format_version must be an integer >= 1, got {v!r}")
    sd = payload.get("state_dict")
    if "state_dict" in payload:
        if not isinstance(sd, dict) or not sd:
            raise ValueError(f"{where} is corrupt: its state_dict is not a mapping of named tensors ({_kind(sd)})")
        for name, t in sd.items():
            if not isinstance(name, str) or not isinstance(t, torch.Tensor):
                raise ValueError(f"{where} is corrupt: state_dict entry {name!r} is a {_kind(t)}, not a tensor")
    if "architecture" in payload:
        from .network import Architecture

        arch = payload["architecture"]
        if not isinstance(arch, dict) or not arch:
            raise ValueError(f"{where} is corrupt: its architecture must be a non-empty object, got {arch!r}")
        try:
            Architecture.from_dict(arch)
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{where} has an unusable architecture {arch!r} ({type(err).__name__}: {err})") from None
    for name in ("algorithm", "checksum"):
        if name in payload and not isinstance(payload[name], str):
            raise ValueError(f"{where} is corrupt: {name} must be text, got {_kind(payload[name])}")
    for name in _TEXT_OR_NONE:
        if payload.get(name) is not None and not isinstance(payload[name], str):
            raise ValueError(f"{where} is corrupt: {name} must be text or null, got {_kind(payload[name])}")
    from .checkpoint_kinds import state_kinds

    json_fields = {**_JSON_FIELDS, **{cls.record_key: (dict,) for cls in state_kinds().values()}}
    for name, kinds in json_fields.items():
        if name not in payload:
            continue
        text = payload[name]
        if not isinstance(text, str):
            raise ValueError(f"{where} is corrupt: {name} must be stored as JSON text, got a {_kind(text)}")
        try:
            value = json.loads(text)
        except json.JSONDecodeError as err:
            raise ValueError(f"{where} is corrupt: its {name} is not valid JSON ({err.msg} at character {err.pos})") from None
        if not isinstance(value, kinds):
            raise ValueError(f"{where} is corrupt: its {name} must hold a JSON "
                             f"{' or '.join('null' if k is type(None) else {'dict': 'object', 'list': 'array'}[k.__name__] for k in kinds)}, "
                             f"got {_kind(value)}")
    scales = payload.get("scales")
    if scales is not None:
        if not isinstance(scales, (list, tuple)) or not scales or not all(
                isinstance(s, (int, float)) and not isinstance(s, bool) and math.isfinite(s) and s > 0 for s in scales):
            raise ValueError(f"{where} is corrupt: scales must be positive finite numbers, got {scales!r}"[:300])


def check_content(payload: dict[str, Any], path: Path) -> None:
    """One ``ValueError`` line unless the weights fit the architecture by name and shape, are
    finite, and the metadata match their checksum (when recorded)."""
    from .ensemble_net import EnsembleNet
    from .network import Architecture, CascadeForwardNet

    where = f"policy file {path}"
    arch = Architecture.from_dict(payload["architecture"])
    n = payload.get("ensemble_members")
    expected = (EnsembleNet.empty(arch, n) if n is not None else CascadeForwardNet(arch)).state_dict()
    sd = payload["state_dict"]
    missing, unexpected = sorted(set(expected) - set(sd)), sorted(set(sd) - set(expected))
    if missing or unexpected:
        raise ValueError(f"{where} has weights that do not fit its architecture (hidden {arch.hidden}, "
                         f"{arch.n_inputs} inputs): missing {missing[:4]}, unexpected {unexpected[:4]}")
    for name, want in expected.items():
        t = sd[name]
        if tuple(t.shape) != tuple(want.shape):
            raise ValueError(f"{where} has weights that do not fit its architecture: {name} has shape "
                             f"{tuple(t.shape)}, expected {tuple(want.shape)}")
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise ValueError(f"{where} is corrupt: {name} holds non-finite values (NaN or inf)")
    recorded = payload.get("metadata_checksum")
    if recorded is not None and recorded != metadata_checksum(payload):
        raise ValueError(f"{where} is corrupt: its metadata do not match the stored metadata checksum")
