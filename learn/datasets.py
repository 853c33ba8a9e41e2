"""Loader adapter: reads the training set of a data-set directory or file into
:class:`~learn.data.Demonstrations`.

Accepted layouts, tried in order:

1. a ``.npz`` file written by :func:`learn.data.save_demonstrations`;
2. a directory holding ``demonstrations.npz``;
3. a directory written by the expert package (``expert/``), when it provides a loader
   (adapter below; the expert data-set format is owned by the MPC-expert engineer).
"""
from __future__ import annotations

import os
from pathlib import Path

from .data import Demonstrations, _read_npz

__all__ = ["load_training_set"]


def load_training_set(path: str | os.PathLike[str]) -> Demonstrations:
    """The demonstrations stored at ``path`` (file or directory); ``ValueError`` naming the
    problem when nothing readable is there."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"data set not found: {p}")
    if p.is_file():
        return _read_npz(p)
    if (p / "demonstrations.npz").exists():
        return _read_npz(p / "demonstrations.npz")
    expert_loaded = _from_expert_package(p)
    if expert_loaded is not None:
        return expert_loaded
    raise ValueError(f"{p} holds no data set this package can read (expected demonstrations.npz or an expert data-set directory)")


def _from_expert_package(p: Path) -> Demonstrations | None:
    """An ``expert.dataset`` directory (``manifest.json``) through the expert package's loader,
    which verifies every shard."""
    if not (p / "manifest.json").exists():
        return None
    try:
        from expert.dataset import load_dataset
    except ImportError as err:  # pragma: no cover - the expert package ships with this one
        raise ValueError(f"{p} is an expert data set but expert.dataset is not importable ({err})") from None
    ds = load_dataset(p)
    m = ds.manifest
    orbit = m.get("orbit")
    meta = {"variant": m.get("variant"), "orbit": orbit, "scales": None if orbit is None else orbit.get("scales"),
            "source": str(p), "expert_dataset": {k: m.get(k) for k in ("format", "format_version", "seed", "n_ics",
                                                                       "periods", "target_pairs", "complete")}}
    return Demonstrations(inputs=ds.inputs, targets=ds.targets, is_zero_pair=ds.is_zero, metadata=meta)
