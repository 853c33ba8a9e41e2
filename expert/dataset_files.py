"""The files of an expert data-set directory (``expert/mpc_dataset.py``): manifest, shards, lock.

* :func:`read_manifest` reads ``manifest.json`` and checks its structure; a truncated, ``null``
  or mis-shaped manifest is refused with one line saying what is wrong and how to recover.
* Each shard written since settings fingerprints exist carries ``settings``: the JSON of what
  its content depends on (variant, orbit fingerprint, model description, MPC settings, seed,
  periods; :func:`shard_settings`). A resume adopts a shard only if that fingerprint equals the
  run's (:func:`shard_mismatch`); a shard from before (no ``settings``) only when a valid manifest
  of the same run lists it with its SHA-256, never on its own (``docs/expert.md``).
* :func:`writer_lock`: one writer per directory; the lock file is opened without following links.
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from fwuav_drake.fileio import exclusive_lock

__all__ = ["DATASET_FORMAT", "DATASET_FORMAT_VERSION", "SHARD_KEYS", "npz_bytes", "sha256_hex", "shard_name",
           "read_manifest", "check_same_run", "shard_settings", "settings_array", "shard_mismatch", "read_shard",
           "writer_lock"]  # fmt: skip

DATASET_FORMAT = "fwuav-expert-dataset"
DATASET_FORMAT_VERSION = 1  # shards gained the optional `settings` array; older readers ignore it
SHARD_KEYS = {
    "ic_index": (), "period_states": ("P1", 18), "normalised_errors": ("P1", 12), "weighted_errors": ("P1",),
    "slopes": ("P", 60), "accepted": ("P",), "status": ("P",), "solve_s": ("P",), "cost": ("P",),
    "attempts": ("P",),
}
#: Manifest entries that must agree for a resume (``n_ics``, ``target_pairs``, ``n_zero_pairs``
#: decide how much is made, the rest what each shard holds).
IDENTITY_KEYS = ("format", "variant", "orbit", "mpc", "seed", "n_ics", "periods", "target_pairs", "n_zero_pairs")
#: What a shard's content depends on: its settings fingerprint.
SHARD_SETTINGS_KEYS = ("variant", "orbit", "model", "mpc", "seed", "periods")
#: MPC settings added after data sets were made, with the value that every earlier run used.
MPC_SETTINGS_ADDED = {"fd_scheme": "central"}
_RECOVER = ("move it aside and rerun the same `fwuav expert dataset` command: it is rebuilt from the shards "
            "that carry this run's settings fingerprint (older shards are recomputed), or restore it "
            "(e.g. `git checkout` of a committed data set)")


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """The compressed ``.npz`` bytes of ``arrays``."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def shard_name(i: int) -> str:
    return f"ic_{i:06d}.npz"


def _json_norm(obj: Any) -> Any:
    return json.loads(json.dumps(obj))


def _with_added_settings(d: dict[str, Any]) -> dict[str, Any]:
    if isinstance(d.get("mpc"), dict):  # made before a setting existed: it ran that setting's default
        return {**d, "mpc": {**MPC_SETTINGS_ADDED, **d["mpc"]}}
    return d


# ------------------------------------------------------------------------------ manifest ----
_MANIFEST_FIELDS = (("variant", str), ("orbit", dict), ("mpc", dict), ("seed", int), ("n_ics", int),
                    ("periods", int), ("shards", dict))  # fmt: skip


def read_manifest(path: Path) -> dict[str, Any]:
    """The manifest at ``path`` with its structure checked; ``ValueError`` naming the problem."""
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ValueError(f"manifest {path} is corrupt (not UTF-8 text); {_RECOVER}") from None
    try:
        m = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"manifest {path} is truncated or corrupt (invalid JSON at character {err.pos} of "
                         f"{len(text)}: {err.msg}); {_RECOVER}") from None
    if not isinstance(m, dict):
        raise ValueError(f"manifest {path} does not hold a JSON object (it holds {type(m).__name__} "
                         f"{json.dumps(m)[:40]}); {_RECOVER}")
    if m.get("format") != DATASET_FORMAT:
        raise ValueError(f"{path} is not an fwuav expert data-set manifest (format {m.get('format')!r})")
    if not isinstance(m.get("format_version", 0), int) or m.get("format_version", 0) > DATASET_FORMAT_VERSION:
        raise ValueError(f"{path} has format_version {m.get('format_version')!r}, newer than this package reads")
    for key, kind in _MANIFEST_FIELDS:
        if key not in m:
            raise ValueError(f"manifest {path} is incomplete: it has no {key!r}; {_RECOVER}")
        v = m[key]
        if not isinstance(v, kind) or isinstance(v, bool):
            raise ValueError(f"manifest {path} is invalid: {key!r} must be a JSON "
                             f"{'object' if kind is dict else kind.__name__}, got {type(v).__name__}; {_RECOVER}")
    for name, rec in m["shards"].items():
        if not (isinstance(rec, dict) and isinstance(rec.get("ic_index"), int) and isinstance(rec.get("sha256"), str)
                and name == shard_name(rec["ic_index"])):
            raise ValueError(f"manifest {path} is invalid: shard entry {name!r} must be "
                             f"{{\"ic_index\": i, \"sha256\": ...}} with the name ic_<i>.npz; {_RECOVER}")
    return m


def check_same_run(old: dict[str, Any], new: dict[str, Any], where: Path) -> None:
    """Refuse to resume ``where`` (manifest ``old``) with another run's header ``new``."""
    old = _with_added_settings(old)
    for k in IDENTITY_KEYS + ("plant_disturbance",):
        if _json_norm(old.get(k)) != _json_norm(new.get(k)):
            if k == "variant":
                raise ValueError(f"data set {where} was made with the {old.get(k)!r} variant, not {new.get(k)!r}")
            raise ValueError(f"data set {where} was made with different {k!r}; use another --out directory "
                             f"(existing: {json.dumps(old.get(k))[:200]}, requested: {json.dumps(new.get(k))[:200]})")


# ------------------------------------------------------------------------ shard settings ----
def shard_settings(header: dict[str, Any]) -> dict[str, Any]:
    """The settings fingerprint of the shards of a run with manifest header ``header`` (a disturbed
    plant's ``plant_disturbance`` too, only when there is one: nominal shards keep theirs)."""
    out = {k: header.get(k) for k in SHARD_SETTINGS_KEYS}
    if header.get("plant_disturbance") is not None:
        out["plant_disturbance"] = header["plant_disturbance"]
    return out


def settings_array(settings: dict[str, Any]) -> np.ndarray:
    """The fingerprint as stored in a shard: a 0-d unicode array of its JSON."""
    return np.array(json.dumps(settings, sort_keys=True))


def shard_mismatch(arrays: dict[str, np.ndarray], settings: dict[str, Any], *, vouched: bool) -> str | None:
    """Why a shard with ``arrays`` must not be used in a run of ``settings`` (None: it may).

    ``vouched``: a valid manifest of this run lists the shard with a matching SHA-256, which is
    what admits a shard written before fingerprints existed."""
    if "settings" not in arrays:
        return None if vouched else ("it carries no settings fingerprint (written before they were recorded) "
                                     "and no manifest lists it")
    try:
        mine = json.loads(str(arrays["settings"]))
    except json.JSONDecodeError:
        return "its settings fingerprint is unreadable"
    mine, want = _json_norm(_with_added_settings(mine)), _json_norm(_with_added_settings(settings))
    differ = [k for k in SHARD_SETTINGS_KEYS if mine.get(k) != want.get(k)]
    return f"it was made with other settings ({', '.join(differ)} differ)" if differ else None


# --------------------------------------------------------------------------------- shards ----
def _validate_shard(arrays: dict[str, np.ndarray], periods: int, name: str) -> None:
    for k, shape in SHARD_KEYS.items():
        if k not in arrays:
            raise ValueError(f"shard {name} is corrupt: missing array {k!r}")
        want = tuple(periods + 1 if s == "P1" else periods if s == "P" else s for s in shape)
        if arrays[k].shape != want:
            raise ValueError(f"shard {name} is corrupt: {k} has shape {arrays[k].shape}, expected {want}")
    diverged = bool(arrays.get("diverged", False))
    if not diverged:
        for k in ("period_states", "normalised_errors", "weighted_errors", "slopes", "solve_s"):
            if not np.all(np.isfinite(arrays[k])):
                raise ValueError(f"shard {name} is corrupt: {k} has non-finite values")


def read_shard(path: Path, periods: int, sha256: str | None = None) -> dict[str, np.ndarray]:
    """The arrays of the shard at ``path`` (shapes and finiteness checked; the SHA-256 too if given)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ValueError(f"shard {path} listed in the manifest is missing") from None
    if sha256 is not None and sha256_hex(data) != sha256:
        raise ValueError(f"shard {path} is corrupt: its SHA-256 does not match the manifest")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as err:  # zipfile/npy errors of a truncated or overwritten file
        raise ValueError(f"shard {path} is corrupt: {type(err).__name__}: {err}") from None
    _validate_shard(arrays, periods, str(path))
    return arrays


# ----------------------------------------------------------------------------------- lock ----
@contextlib.contextmanager
def writer_lock(out: Path) -> Iterator[None]:
    """One writer per data-set directory (:func:`fwuav_drake.fileio.exclusive_lock` on ``out/.lock``):
    two generators never interleave shards; a ``.lock`` that is a link or not a plain file is refused."""
    with exclusive_lock(out / ".lock", refusing=f"refusing to write data set {out}", busy=f"data set {out}"):
        yield
