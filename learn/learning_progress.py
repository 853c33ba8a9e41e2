"""The resumable state of an interactive learner (DAgger, DART) in its ``checkpoint_dir``:
``aggregated.npz`` (the data so far) and ``progress.json`` (records, rng state, the last fit, elapsed
wall time), written atomically after every finished iteration."""
from __future__ import annotations

from typing import Any

import numpy as np

from .demonstrations import Demonstrations
from .network import CascadeForwardNet

__all__ = ["save_progress", "load_progress", "check_progress_owner", "aggregated_demonstrations", "redo_fit"]


def save_progress(directory: Any, *, algorithm: str, hyperparameters: dict[str, Any], iteration: int,
                   demos: Demonstrations, records: list[dict[str, Any]], rng: np.random.Generator,
                   initial_fingerprint: str, last_fit: dict[str, Any], elapsed_s: float) -> None:
    """Atomically write the state after a finished iteration (aggregated data, records, rng, and
    ``elapsed_s``, the wall time [s] of the run so far over all its processes)."""
    import json
    from pathlib import Path

    from fwuav_drake.fileio import atomic_write_text

    from .demonstrations import save_demonstrations

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    save_demonstrations(demos, d / "aggregated.npz")
    state = {"format": "fwuav-learning-progress", "algorithm": algorithm, "hyperparameters": hyperparameters,
             "initial_dataset_fingerprint": initial_fingerprint, "iteration": iteration,
             "aggregated_fingerprint": demos.fingerprint, "records": records, "rng_state": rng.bit_generator.state,
             "last_fit": last_fit, "elapsed_s": float(elapsed_s)}
    atomic_write_text(d / "progress.json", json.dumps(state, default=float))


def load_progress(directory: Any, *, algorithm: str, hyperparameters: dict[str, Any], initial_fingerprint: str,
                   rng: np.random.Generator) -> tuple[int, Demonstrations | None, list[dict[str, Any]], dict[str, Any], float]:
    """Resume point: ``(iterations done, aggregated data, records, last fit, elapsed [s])``; ``rng``
    is restored in place. ``last fit`` holds the rng state and data size of the last network fit, to
    redo it; ``elapsed`` is the wall time of the finished iterations in earlier processes (a progress
    file from before this field was recorded gives the sum of its records' phase times).
    A progress file of another run (algorithm, settings or initial data) is refused by name."""
    import json
    from pathlib import Path

    if directory is None or not (Path(directory) / "progress.json").exists():
        return 0, None, [], {}, 0.0
    state = check_progress_owner(directory, algorithm=algorithm, hyperparameters=hyperparameters,
                                 initial_fingerprint=initial_fingerprint)
    demos = _verified_aggregate(Path(directory), state)
    rng.bit_generator.state = state["rng_state"]
    records = list(state["records"])
    elapsed = state.get("elapsed_s")
    if elapsed is None:
        elapsed = sum(v for r in records for k, v in r.items() if k.startswith("wall_"))
    return int(state["iteration"]), demos, records, dict(state["last_fit"]), float(elapsed)


def check_progress_owner(directory: Any, *, algorithm: str, hyperparameters: dict[str, Any],
                         initial_fingerprint: str) -> dict[str, Any]:
    """The ``progress.json`` state of ``directory`` if it is this run's (algorithm, settings and
    initial data), else a one-line ``ValueError`` naming what differs (or a corrupt file)."""
    import json
    from pathlib import Path

    state = _read_state(Path(directory))
    for key, mine in (("algorithm", algorithm), ("initial_dataset_fingerprint", initial_fingerprint),
                      ("hyperparameters", json.loads(json.dumps(hyperparameters, default=float)))):
        if state.get(key) != mine:
            raise ValueError(f"progress in {directory} belongs to another run: its {key} differs "
                             f"(use another directory or delete it)")
    return state


def aggregated_demonstrations(directory: Any) -> "Demonstrations":
    """The aggregated data a DAgger/DART run left in its progress ``directory``, checked against the
    fingerprint its ``progress.json`` records (one-line ``ValueError`` otherwise)."""
    from pathlib import Path

    d = Path(directory)
    if not (d / "progress.json").exists():
        raise ValueError(f"no DAgger/DART progress in {directory} (progress.json is missing)")
    return _verified_aggregate(d, _read_state(d))


def _read_state(directory: Any) -> dict[str, Any]:
    """``progress.json`` of ``directory`` (a ``Path``), or a one-line ``ValueError`` if corrupt."""
    import json

    p = directory / "progress.json"
    try:
        state = json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"progress file {p} is corrupt: {err}") from None
    if not isinstance(state, dict):
        raise ValueError(f"progress file {p} is corrupt: not a JSON object")
    return state


def _verified_aggregate(directory: Any, state: dict[str, Any]) -> "Demonstrations":
    """``aggregated.npz`` of ``directory`` (a ``Path``), checked against the digest ``state`` records."""
    from .demonstrations import _read_npz

    demos = _read_npz(directory / "aggregated.npz")
    if demos.fingerprint != state.get("aggregated_fingerprint"):
        raise ValueError(f"progress in {directory} is inconsistent: aggregated.npz does not match progress.json")
    return demos


def redo_fit(trainer: Any, net: CascadeForwardNet, demos: Demonstrations, rng: np.random.Generator,
              last_fit: dict[str, Any]) -> None:
    """Re-run a saved fit bit-exactly (same rng state, same data prefix), leaving ``rng`` as it is."""
    after = rng.bit_generator.state
    rng.bit_generator.state = last_fit["rng_state"]
    n = int(last_fit["n_pairs"])
    trainer.fit(net, demos.inputs[:n], demos.targets[:n], rng=rng)
    rng.bit_generator.state = after
