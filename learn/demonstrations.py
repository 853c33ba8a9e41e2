"""Demonstration data sets for imitation learning.

A :class:`Demonstrations` holds ``(input, target)`` pairs: inputs are normalised 12-dim tracking
errors at a period start (``e / PV``, dimensionless), targets the 60 slopes the expert applied in
that period [rad/s], segment-major (entry ``6 s + j`` is channel ``j`` on segment ``s``).
``is_zero_pair`` marks the appended zero-input/zero-target pairs (``decisions.md``: ``N_0 = 300``).
``metadata`` records what the set belongs to (model variant, orbit fingerprint, scales,
provenance); :attr:`Demonstrations.fingerprint` is a SHA-256 of the arrays. A set for a policy with
a controller state ``z`` of ``n`` entries (a kind registered in :mod:`learn.checkpoint_kinds`) records
it in ``metadata["controller_state"]`` (``{"kind", "settings"}``) and its inputs are ``[e, z]`` (N, 12 + n).
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fwuav_drake.fileio import atomic_savez

__all__ = ["Demonstrations", "load_demonstrations", "load_training_set", "save_demonstrations",
           "synthetic_demonstrations", "DEMONSTRATIONS_FORMAT"]

DEMONSTRATIONS_FORMAT = "fwuav-demonstrations"


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Demonstrations:
    """Imitation-learning pairs.

    Attributes:
        inputs: (N,12) normalised errors (``tracking_error / PV``); (N,12+n) ``[e, z]`` with a
            controller state in the metadata.
        targets: (N,60) slopes [rad/s].
        is_zero_pair: (N,) bool, True for the appended zero pairs.
        metadata: JSON-ready: ``variant``, ``orbit`` (orbit fingerprint), ``scales`` (PV), ``source``.
    """

    inputs: np.ndarray
    targets: np.ndarray
    is_zero_pair: np.ndarray | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        x = np.asarray(self.inputs, dtype=float)
        y = np.asarray(self.targets, dtype=float)
        width = self.n_inputs
        if x.ndim != 2 or x.shape[1] != width:
            raise ValueError(f"demonstration inputs must have shape (N, {width}), got {x.shape}")
        if y.shape != (x.shape[0], 60):
            raise ValueError(f"demonstration targets must have shape ({x.shape[0]}, 60), got {y.shape}")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise ValueError("demonstrations contain non-finite inputs or targets")
        z = np.zeros(x.shape[0], bool) if self.is_zero_pair is None else np.asarray(self.is_zero_pair, dtype=bool)
        if z.shape != (x.shape[0],):
            raise ValueError(f"is_zero_pair must have shape ({x.shape[0]},), got {z.shape}")
        if np.any(x[z][:, :width - self.condition_size]) or np.any(y[z]):
            raise ValueError("rows marked as zero pairs must have zero inputs (but for a flight condition) and zero targets")
        object.__setattr__(self, "inputs", _frozen(x))
        object.__setattr__(self, "targets", _frozen(y))
        object.__setattr__(self, "is_zero_pair", _frozen(z))
        object.__setattr__(self, "metadata", json.loads(json.dumps(self.metadata)))

    def __len__(self) -> int:
        return int(self.inputs.shape[0])

    @property
    def controller_state(self) -> Any:
        """The controller state whose ``z`` the inputs hold after the 12 errors (None: errors only)."""
        record = self.metadata.get("controller_state")
        if record is None:
            return None
        from .checkpoint_kinds import state_from_record

        return state_from_record(record, what="the demonstrations")

    @property
    def condition_size(self) -> int:
        """Entries of the flight condition after the errors: 6 when the metadata record the ``envelope``
        of a conditioned set (inputs: the heading-frame features of :mod:`learn.flight_condition`), else 0."""
        from .flight_condition import CONDITION_SIZE

        return CONDITION_SIZE if self.metadata.get("envelope") is not None else 0

    @property
    def n_inputs(self) -> int:
        """The input width: 12, or ``12 + n`` with a controller state of ``n`` entries, plus the
        flight condition's entries for a conditioned set."""
        spec = self.controller_state
        return 12 + self.condition_size + (0 if spec is None else spec.size)

    @property
    def n_expert(self) -> int:
        """Number of expert (non-zero) pairs."""
        return int(np.count_nonzero(~self.is_zero_pair))

    @property
    def fingerprint(self) -> str:
        """SHA-256 (hex) of the inputs, targets and zero-pair mask."""
        h = hashlib.sha256()
        for a in (self.inputs, self.targets, self.is_zero_pair.astype(np.uint8)):
            h.update(np.ascontiguousarray(a).tobytes())
            h.update(str(a.shape).encode())
        return h.hexdigest()

    @property
    def variant(self) -> str | None:
        return self.metadata.get("variant")

    def append(self, inputs: np.ndarray, targets: np.ndarray, *, source: str | None = None) -> "Demonstrations":
        """A new set with extra expert pairs at the end (the aggregation of DAgger and DART)."""
        x = np.concatenate([self.inputs, np.asarray(inputs, float).reshape(-1, self.n_inputs)])
        y = np.concatenate([self.targets, np.asarray(targets, float).reshape(-1, 60)])
        z = np.concatenate([self.is_zero_pair, np.zeros(len(x) - len(self), bool)])
        meta = dict(self.metadata)
        if source is not None:
            meta["aggregated"] = list(meta.get("aggregated", [])) + [source]
        return Demonstrations(inputs=x, targets=y, is_zero_pair=z, metadata=meta)

    def with_zero_pairs(self, n_zero: int = 300) -> "Demonstrations":
        """This set with ``n_zero`` zero pairs appended."""
        x = np.concatenate([self.inputs, np.zeros((n_zero, self.n_inputs))])
        y = np.concatenate([self.targets, np.zeros((n_zero, 60))])
        z = np.concatenate([self.is_zero_pair, np.ones(n_zero, bool)])
        return Demonstrations(inputs=x, targets=y, is_zero_pair=z, metadata=self.metadata)


def save_demonstrations(demos: Demonstrations, path: str | os.PathLike[str]) -> Path:
    """Write ``demos`` as one ``.npz`` (atomic): arrays plus a JSON ``metadata`` string."""
    meta = dict(demos.metadata, format=DEMONSTRATIONS_FORMAT, fingerprint=demos.fingerprint)
    return atomic_savez(path, inputs=demos.inputs, targets=demos.targets, is_zero_pair=demos.is_zero_pair,
                        metadata=np.array(json.dumps(meta)))


def load_demonstrations(path: str | os.PathLike[str]) -> Demonstrations:
    """Read a data set: a ``.npz`` written by :func:`save_demonstrations`, or a directory holding
    one (``demonstrations.npz``), or the expert package's data-set directory when its loader is
    installed; see :func:`load_training_set`)."""
    return load_training_set(path)


def load_training_set(path: str | os.PathLike[str]) -> Demonstrations:
    """The demonstrations stored at ``path``; ``ValueError`` naming the problem when nothing
    readable is there. Accepted layouts, tried in order: a ``.npz`` written by
    :func:`save_demonstrations`; a directory holding ``demonstrations.npz``; a directory written
    by the MPC expert (``expert.mpc_dataset``, with a ``manifest.json``), read through its loader,
    which verifies every shard."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"data set not found: {p}")
    if p.is_file():
        return _read_npz(p)
    if (p / "demonstrations.npz").exists():
        return _read_npz(p / "demonstrations.npz")
    if (p / "manifest.json").exists():
        return _from_expert_dataset(p)
    raise ValueError(f"{p} holds no data set this package can read (expected demonstrations.npz or an expert data-set directory)")


def _from_expert_dataset(p: Path) -> Demonstrations:
    from expert.mpc_dataset import load_dataset

    ds = load_dataset(p)
    return Demonstrations(inputs=ds.inputs, targets=ds.targets, is_zero_pair=ds.is_zero,
                          metadata=expert_dataset_metadata(ds.manifest, p))


#: The project's root in a source checkout: records name paths inside it relative to it.
PROJECT_ROOT = Path(__file__).resolve().parents[1]


def project_path(path: str | os.PathLike[str]) -> str:
    """How records name ``path``: relative to the project (``data/expert/consistent``) when it lies
    inside it, so that a copy of the repository at another path writes the same records and reuses
    the same stages; else the absolute path (a directory outside the project)."""
    p, root = Path(path).absolute(), Path(PROJECT_ROOT).absolute()
    try:
        return p.relative_to(root).as_posix()
    except ValueError:
        return str(p)


def resolve_project_path(text: str | os.PathLike[str]) -> Path:
    """The path a record names (:func:`project_path`): a relative one is the project's."""
    p = Path(text)
    return p if p.is_absolute() else Path(PROJECT_ROOT) / p


def expert_dataset_metadata(manifest: dict[str, Any], path: str | os.PathLike[str]) -> dict[str, Any]:
    """The demonstrations' metadata of the expert data set at ``path`` with ``manifest``."""
    m = manifest
    orbit = m.get("orbit")
    keys = ("format", "format_version", "seed", "n_ics", "periods", "target_pairs", "complete")
    keys += ("plant_disturbance",) if m.get("plant_disturbance") is not None else ()
    return {"variant": m.get("variant"), "orbit": orbit, "scales": None if orbit is None else orbit.get("scales"),
            "source": project_path(path), "expert_dataset": {k: m.get(k) for k in keys}}


def _read_npz(p: Path) -> Demonstrations:
    try:
        with np.load(p, allow_pickle=False) as f:
            meta = json.loads(str(f["metadata"])) if "metadata" in f else {}
            demos = Demonstrations(inputs=f["inputs"], targets=f["targets"],
                                   is_zero_pair=f["is_zero_pair"] if "is_zero_pair" in f else None,
                                   metadata={k: v for k, v in meta.items() if k not in ("format", "fingerprint")})
    except (OSError, KeyError, ValueError, EOFError) as err:
        raise ValueError(f"demonstration file {p} is unreadable or corrupt: {err}") from None
    if "fingerprint" in meta and meta["fingerprint"] != demos.fingerprint:
        raise ValueError(f"demonstration file {p} is corrupt: its content does not match its stored fingerprint")
    return demos


def synthetic_demonstrations(rng: np.random.Generator, *, n_expert: int = 1287, n_zero: int = 300,
                             input_scales: tuple[float, ...] = (1.0, 0.5, 2.0), slope_bound: float = 5.8788,
                             metadata: dict[str, Any] | None = None) -> Demonstrations:
    """A smooth synthetic regression of the paper's size and shape, for tests and benchmarks.

    Inputs are radial-uniform 3-blocks (as the expert's perturbations) times a random scale from
    ``input_scales``; targets are ``b tanh(A x + c (x . x)) - b tanh(0)`` per output, channel
    zero-sum over the 10 segments (like the expert), so the exact map has ``f*(0) = 0``.
    """
    from fwuav_drake.tracking import sample_unit_blocks

    x = sample_unit_blocks(rng, n_expert) * rng.choice(np.asarray(input_scales), size=(n_expert, 1))
    A = rng.normal(size=(60, 12)) / np.sqrt(12)
    c = rng.normal(size=60) * 0.3
    y = 0.3 * slope_bound * np.tanh(x @ A.T + c * np.sum(x * x, 1, keepdims=True))
    y = y.reshape(-1, 10, 6)
    y = (y - y.mean(1, keepdims=True)).reshape(-1, 60)
    meta = {"source": "synthetic", "variant": None}
    meta.update(metadata or {})
    return Demonstrations(inputs=x, targets=y, metadata=meta).with_zero_pairs(n_zero)
