"""Whole evaluation sets: a policy evaluated from every initial condition of a set, in chunks of
:func:`.closed_loop.evaluate_batch`, optionally on a ``spawn`` process pool or a Dask cluster
(:func:`fwuav_drake.executors.open_executor`), resumable from a parts folder (finished chunks and,
locally, chunks in progress); the result file :class:`EvaluationResult`."""
from __future__ import annotations

import concurrent.futures as cf
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from fwuav_drake.closed_loop_period import OK
from fwuav_drake.disturbances import Disturbance
from fwuav_drake.fileio import atomic_savez, atomic_write_text
from fwuav_drake.model import FlappingWingModel
from fwuav_drake.executors import open_executor
from fwuav_drake.orbit import HoverOrbit

from .closed_loop import BatchResult, ClosedLoopConfig, array_sha256, evaluate_batch, plant_model, settings_digest
from .initial_conditions import InitialConditions

__all__ = ["EvaluationResult", "run_evaluation", "auto_chunk_size", "MAX_AUTO_CHUNK", "RESULT_FORMAT"]

RESULT_FORMAT = "fwuav-evaluation"


@dataclass(frozen=True, eq=False)
class EvaluationResult:
    """The error matrix of one policy over a set of initial conditions, with provenance.

    Attributes:
        errors: (n, periods+1) weighted errors at the period ends, ``inf`` after divergence.
        status, diverged_period, clipped_periods: per run, see :class:`BatchResult`.
        run_index, scale, initial_error: per run, from the :class:`InitialConditions`.
        metadata: policy, orbit fingerprint, variant, config, noise seed, wall time, workers, chunks.
    """

    errors: np.ndarray
    status: np.ndarray
    diverged_period: np.ndarray
    clipped_periods: np.ndarray
    run_index: np.ndarray
    scale: np.ndarray
    initial_error: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def diverged(self) -> np.ndarray:
        """Runs marked diverged (any reason), (n,) bool."""
        return self.status != OK

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write an ``.npz`` atomically (metadata as a JSON string)."""
        arrays = {k: getattr(self, k) for k in _ARRAY_FIELDS}
        meta = dict(self.metadata, format=RESULT_FORMAT)
        return atomic_savez(Path(path), metadata=np.array(json.dumps(meta)), **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> "EvaluationResult":
        """Read a file written by :meth:`save`; a corrupt or foreign file raises ``ValueError``."""
        p = Path(path)
        try:
            with np.load(p, allow_pickle=False) as z:
                meta = json.loads(str(z["metadata"]))
                arrays = {k: z[k] for k in _ARRAY_FIELDS}
        except FileNotFoundError:
            raise FileNotFoundError(f"evaluation file not found: {p}") from None
        except Exception as err:  # zipfile/KeyError/JSON errors: all mean a bad file
            raise ValueError(f"evaluation file {p} is unreadable or incomplete: {err}") from None
        if meta.get("format") != RESULT_FORMAT:
            raise ValueError(f"{p} is not an fwuav evaluation file (format {meta.get('format')!r})")
        return cls(metadata=meta, **arrays)


_ARRAY_FIELDS = ("errors", "status", "diverged_period", "clipped_periods", "run_index", "scale", "initial_error")



#: Largest automatic chunk: the batched core's cost per run flattens out near a few thousand.
MAX_AUTO_CHUNK = 2048


def auto_chunk_size(n_runs: int, workers: int) -> int:
    """The default chunk size: ``min(2048, n)`` for one process, else about three chunks per worker."""
    if workers <= 1:
        return max(1, min(MAX_AUTO_CHUNK, n_runs))
    return max(1, min(MAX_AUTO_CHUNK, -(-n_runs // (3 * workers))))


def _chunk_worker(policy, orbit, model, X0, run_index, config, noise_seed, on_period=None,
                  checkpoint=None, checkpoint_every=10) -> tuple[BatchResult, float]:
    t0 = time.perf_counter()
    res = evaluate_batch(policy, orbit, X0, config, model=model, run_index=run_index, noise_seed=noise_seed,
                         on_period=on_period, checkpoint=checkpoint, checkpoint_every=checkpoint_every)
    return res, time.perf_counter() - t0


def run_evaluation(
    policy: Callable[[np.ndarray], np.ndarray],
    orbit: HoverOrbit,
    initial_conditions: InitialConditions,
    config: ClosedLoopConfig = ClosedLoopConfig(),
    *,
    policy_id: str | dict[str, Any] = "unnamed",
    model: FlappingWingModel | None = None,
    disturbance: Disturbance | None = None,
    chunk_size: int | None = None,
    workers: int = 1,
    scheduler: str | None = None,
    parts_dir: str | os.PathLike[str] | None = None,
    rng: np.random.Generator | None = None,
    progress: bool = True,
    checkpoint_every: int = 10,
) -> EvaluationResult:
    """Evaluate ``policy`` from every initial condition, in chunks, optionally on a process pool.

    Args:
        policy: the closed-loop policy; must be picklable when ``workers > 1``.
        orbit: reference orbit.
        initial_conditions: the runs (e.g. ``evaluation_initial_conditions(orbit).kept_only()``).
        config: closed-loop settings.
        policy_id: what identifies the policy in the metadata and in the resume check (a name, a
            checkpoint path and hash, ...).
        model: the plant before ``disturbance`` (default ``orbit.model()``).
        disturbance: wind, gusts and parameter errors applied to the plant only
            (:meth:`fwuav_drake.disturbances.Disturbance.plant_model`); the policy and the orbit stay
            nominal. Recorded in the metadata (``disturbance``) unless it is zero: a zero disturbance
            is the nominal evaluation, metadata and resume digest included.
        chunk_size: runs per batch (memory about 10 kB per run; larger batches are faster per run up to
            a few thousand; the batch size changes the errors by round-off only). None: at most
            ``MAX_AUTO_CHUNK`` runs, and with several workers (or a cluster's worker threads) small
            enough for about three chunks per worker; when resuming, the parts folder's chunk size.
        workers: processes; 1 runs in this process, more use a ``spawn`` process pool (one chunk per
            task). Ignored with ``scheduler``.
        scheduler: Dask scheduler address (``tcp://host:8786``): the chunks run on its workers through
            ``Client.get_executor()``, with the same results as the local pool for the same chunk size.
            The workers need the installed package only: the finished chunks come back here and are
            written to ``parts_dir`` by this process; chunks in progress are not checkpointed there.
        parts_dir: if given, every finished chunk is written there atomically and a restarted call
            with the same settings reuses it (resume); a directory made with other settings is refused.
        rng: generator for the measurement-noise seed (required when ``config.noise`` is set).
        progress: show a progress bar on standard error.
        checkpoint_every: with ``parts_dir``, a chunk in progress saves its loop state
            (``chunk_<start>.partial.npz``) every this many periods and a restarted call continues
            it from there, bit for bit (see :func:`evaluate_batch`).
    """
    if workers <= 0:
        raise ValueError(f"workers must be positive, got {workers}")
    if len(initial_conditions) == 0:
        raise ValueError("no initial conditions to evaluate: the set is empty")
    if chunk_size is not None and chunk_size <= 0:
        raise ValueError(f"chunk_size must be positive, got {chunk_size}")
    noise_seed = None
    if config.noise is not None:
        if rng is None:
            raise ValueError("measurement noise needs rng (a numpy Generator)")
        noise_seed = int(rng.integers(0, 2**63 - 1))
    plant = plant_model(orbit, model, disturbance)
    with open_executor(workers=workers, scheduler=scheduler) as executor:  # a local pool is spawned
        return _run_chunks(policy, orbit, initial_conditions, config, executor=executor, policy_id=policy_id,
                           model=plant, disturbance=disturbance, chunk_size=chunk_size, workers=workers,
                           scheduler=scheduler, parts_dir=parts_dir, noise_seed=noise_seed, progress=progress,
                           checkpoint_every=checkpoint_every)


def _run_chunks(policy, orbit, initial_conditions, config, *, executor, policy_id, model, disturbance, chunk_size,
                workers, scheduler, parts_dir, noise_seed, progress, checkpoint_every) -> EvaluationResult:
    """:func:`run_evaluation` with its executor (None: this process) and the plant ``model``."""
    n_parallel = workers if executor is None else executor.n_parallel
    ics = initial_conditions
    n = len(ics)
    metadata = {
        "policy": policy_id,
        "orbit": orbit.fingerprint(),
        "variant": model.variant,
        "model": model.describe(),
        "config": config.to_dict(),
        "noise_seed": noise_seed,
        "initial_conditions": ics.info,
        "n_runs": n,
    }
    if disturbance is not None and not disturbance.is_zero:  # (the plant's description names it too)
        metadata["disturbance"] = disturbance.to_dict()
    digest = settings_digest({k: metadata[k] for k in ("policy", "orbit", "model", "config", "noise_seed")}
                     | {"run_index": ics.run_index.tolist()})  # fmt: skip
    metadata["digest"] = digest
    results: dict[int, BatchResult] = {}
    parts = None if parts_dir is None else Path(parts_dir)
    manifest = None if parts is None else parts / "manifest.json"
    if chunk_size is None:
        # a resumed run keeps its chunks, whatever the workers now (the chunk size decides round-off)
        recorded = json.loads(manifest.read_text()).get("chunk_size") if manifest is not None and manifest.exists() else None
        chunk_size = int(recorded) if recorded else auto_chunk_size(n, n_parallel)
    starts = list(range(0, n, chunk_size))
    # A chunk in progress keeps its loop state next to the chunks, so an interrupted run loses at
    # most a few periods of it (a full chunk is ~20 min of a core at the paper's budgets).
    _partial = lambda s: None if parts is None else parts / f"chunk_{s:06d}.partial.npz"  # noqa: E731
    if parts is not None:
        if parts.is_symlink():
            raise ValueError(f"refusing to keep partial results in {parts}: it is a symbolic link")
        parts.mkdir(parents=True, exist_ok=True)
        x0_sha = array_sha256(ics.X0)
        if manifest.exists():
            old = json.loads(manifest.read_text())
            # (manifests written before 2026-12-12 17:00 UTC have no initial-state hash: not checked)
            if (old.get("digest") != digest or old.get("chunk_size") != chunk_size
                    or old.get("initial_states_sha256", x0_sha) != x0_sha):
                raise ValueError(f"{parts} holds partial results made with other settings (policy, orbit, config, "
                                 f"runs, initial states or chunk size differ); remove it or choose another output")
        else:
            atomic_write_text(manifest, json.dumps({"digest": digest, "chunk_size": chunk_size, "n_runs": n,
                                                    "initial_states_sha256": x0_sha}))  # fmt: skip
        for s in starts:
            f = parts / f"chunk_{s:06d}.npz"
            if f.exists():
                try:
                    with np.load(f) as z:
                        results[s] = BatchResult(**{k: z[k] for k in ("errors", "status", "diverged_period", "clipped_periods")})
                except Exception:
                    f.unlink()  # a torn file from an interrupted write: redo that chunk
                else:
                    _partial(s).unlink(missing_ok=True)  # stale
    todo = [s for s in starts if s not in results]
    t_wall = time.perf_counter()
    chunk_time = 0.0
    P = int(config.periods)
    bar = _progress(total=n * P, initial=P * sum(len(results[s].status) for s in results), enabled=progress)
    shown = {"n": 0}  # run-periods of the current chunk already shown (single-process mode)

    def finish(s: int, res: BatchResult) -> None:
        results[s] = res
        if parts is not None:
            atomic_savez(parts / f"chunk_{s:06d}.npz", **asdict(res))
            _partial(s).unlink(missing_ok=True)  # only once the chunk itself is on disk
        bar.update(len(res.status) * P - shown["n"])
        shown["n"] = 0

    in_process = executor is None or (scheduler is None and len(todo) <= 1)
    # Workers get a fresh copy of the model: caches the core adds lazily to a used model do not
    # survive pickling (seen with the core of 2026-12-12: a pickled, used model failed on B = 1).
    sent_model = model if in_process else model.replace()
    args = lambda s: (policy, orbit, sent_model, ics.X0[s:s + chunk_size], ics.run_index[s:s + chunk_size], config, noise_seed)  # noqa: E731
    try:
        if in_process:
            for s in todo:
                b = len(ics.X0[s:s + chunk_size])

                def tick(k: int, b: int = b) -> None:
                    bar.update(b)
                    shown["n"] += b

                res, dt = _chunk_worker(*args(s), on_period=tick, checkpoint=_partial(s),
                                        checkpoint_every=checkpoint_every)
                chunk_time += dt
                finish(s, res)
        else:
            # a Dask worker may be another machine: it checkpoints nowhere, this process writes the chunks
            partial = (lambda s: None) if scheduler else _partial  # noqa: E731
            futures = {executor.submit(_chunk_worker, *args(s), checkpoint=partial(s),
                                       checkpoint_every=checkpoint_every): s for s in todo}
            for fut in cf.as_completed(futures):
                res, dt = fut.result()
                chunk_time += dt
                finish(futures[fut], res)
    finally:
        bar.close()
    wall = time.perf_counter() - t_wall
    cat = lambda name: np.concatenate([getattr(results[s], name) for s in starts], 0)  # noqa: E731
    metadata.update({"wall_s": wall, "chunk_compute_s": chunk_time, "workers": n_parallel, "chunk_size": chunk_size,
                     "chunks_reused": len(starts) - len(todo)})  # fmt: skip
    if scheduler:
        metadata["scheduler"] = scheduler
    return EvaluationResult(
        errors=cat("errors"), status=cat("status"), diverged_period=cat("diverged_period"),
        clipped_periods=cat("clipped_periods"), run_index=ics.run_index.copy(), scale=ics.scale.copy(),
        initial_error=ics.initial_error.copy(), metadata=metadata,
    )  # fmt: skip


def _progress(*, total: int, initial: int, enabled: bool):
    from fwuav_drake.progress import progress_bar

    return progress_bar(total=total, initial=initial, unit=" run-period", desc="evaluate", enabled=enabled,
                        unit_scale=True, smoothing=0.1)
