"""Whole evaluation sets: a policy evaluated from every initial condition of a set, in chunks of
:func:`.closed_loop.evaluate_batch`, optionally on a ``spawn`` process pool, resumable from a parts
folder (finished chunks and chunks in progress); the result file :class:`EvaluationResult`."""
from __future__ import annotations

import concurrent.futures as cf
import json
import multiprocessing
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from fwuav_drake.closed_loop_period import OK
from fwuav_drake.fileio import atomic_savez
from fwuav_drake.model import FlappingWingModel
from fwuav_drake.processes import exit_with_parent
from fwuav_drake.orbit import HoverOrbit

from .closed_loop import BatchResult, ClosedLoopConfig, array_sha256, evaluate_batch, settings_digest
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


def _init_worker() -> None:
    exit_with_parent()  # a killed evaluation leaves no worker behind
    # One process per core: keep torch (if a learned policy brings it) single-threaded.
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def run_evaluation(
    policy: Callable[[np.ndarray], np.ndarray],
    orbit: HoverOrbit,
    initial_conditions: InitialConditions,
    config: ClosedLoopConfig = ClosedLoopConfig(),
    *,
    policy_id: str | dict[str, Any] = "unnamed",
    model: FlappingWingModel | None = None,
    chunk_size: int | None = None,
    workers: int = 1,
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
        model: the plant (default ``orbit.model()``).
        chunk_size: runs per batch (memory about 10 kB per run; larger batches are faster per run up to
            a few thousand). None: at most ``MAX_AUTO_CHUNK`` runs, and with several workers small
            enough for about three chunks per worker.
        workers: processes; 1 runs in this process, more use a ``spawn`` process pool (one chunk per
            task).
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
    if chunk_size is None:
        chunk_size = auto_chunk_size(len(initial_conditions), workers)
    if chunk_size <= 0:
        raise ValueError(f"chunk_size must be positive, got {chunk_size}")
    model = orbit.model() if model is None else model
    noise_seed = None
    if config.noise is not None:
        if rng is None:
            raise ValueError("measurement noise needs rng (a numpy Generator)")
        noise_seed = int(rng.integers(0, 2**63 - 1))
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
    digest = settings_digest({k: metadata[k] for k in ("policy", "orbit", "model", "config", "noise_seed")}
                     | {"run_index": ics.run_index.tolist()})  # fmt: skip
    metadata["digest"] = digest
    starts = list(range(0, n, chunk_size))
    results: dict[int, BatchResult] = {}
    parts = None if parts_dir is None else Path(parts_dir)
    # A chunk in progress keeps its loop state next to the chunks, so an interrupted run loses at
    # most a few periods of it (a full chunk is ~20 min of a core at the paper's budgets).
    _partial = lambda s: None if parts is None else parts / f"chunk_{s:06d}.partial.npz"  # noqa: E731
    if parts is not None:
        parts.mkdir(parents=True, exist_ok=True)
        manifest = parts / "manifest.json"
        x0_sha = array_sha256(ics.X0)
        if manifest.exists():
            old = json.loads(manifest.read_text())
            # (manifests written before 2026-12-12 17:00 UTC have no initial-state hash: not checked)
            if (old.get("digest") != digest or old.get("chunk_size") != chunk_size
                    or old.get("initial_states_sha256", x0_sha) != x0_sha):
                raise ValueError(f"{parts} holds partial results made with other settings (policy, orbit, config, "
                                 f"runs, initial states or chunk size differ); remove it or choose another output")
        else:
            manifest.write_text(json.dumps({"digest": digest, "chunk_size": chunk_size, "n_runs": n,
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

    # Workers get a fresh copy of the model: caches the core adds lazily to a used model do not
    # survive pickling (seen with the core of 2026-12-12: a pickled, used model failed on B = 1).
    sent_model = model.replace() if workers > 1 else model
    args = lambda s: (policy, orbit, sent_model, ics.X0[s:s + chunk_size], ics.run_index[s:s + chunk_size], config, noise_seed)  # noqa: E731
    try:
        if workers == 1 or len(todo) <= 1:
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
            ctx = multiprocessing.get_context("spawn")
            pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker)
            try:
                futures = {pool.submit(_chunk_worker, *args(s), checkpoint=_partial(s),
                                       checkpoint_every=checkpoint_every): s for s in todo}
                for fut in cf.as_completed(futures):
                    res, dt = fut.result()
                    chunk_time += dt
                    finish(futures[fut], res)
            except BaseException:
                # Interrupted or failed: stop our workers now instead of waiting for every queued
                # chunk (finished chunks are already on disk when parts_dir is given).
                for proc in list(getattr(pool, "_processes", {}).values()):
                    proc.terminate()
                pool.shutdown(wait=False, cancel_futures=True)
                raise
            pool.shutdown()
    finally:
        bar.close()
    wall = time.perf_counter() - t_wall
    cat = lambda name: np.concatenate([getattr(results[s], name) for s in starts], 0)  # noqa: E731
    metadata.update({"wall_s": wall, "chunk_compute_s": chunk_time, "workers": workers, "chunk_size": chunk_size,
                     "chunks_reused": len(starts) - len(todo)})  # fmt: skip
    return EvaluationResult(
        errors=cat("errors"), status=cat("status"), diverged_period=cat("diverged_period"),
        clipped_periods=cat("clipped_periods"), run_index=ics.run_index.copy(), scale=ics.scale.copy(),
        initial_error=ics.initial_error.copy(), metadata=metadata,
    )  # fmt: skip


def _progress(*, total: int, initial: int, enabled: bool):
    from fwuav_drake.progress import progress_bar

    return progress_bar(total=total, initial=initial, unit=" run-period", desc="evaluate", enabled=enabled,
                        unit_scale=True, smoothing=0.1)
