"""Batched closed-loop Monte-Carlo evaluation of a policy (``reference_learning.md`` section 5.2).

Each period ``k`` (time ``t = kT``), for every run still alive:

1. the policy sees the normalised error ``e = tracking_error(X_meas, X_d) / PV`` of the measured
   state (the true state, or ``X (+) noise``) against the orbit's phase-0 state ``X_d`` (or the
   measured state itself for a policy with ``wants_state = True``);
2. its 60 slopes are post-processed exactly as the Drake ``PeriodicPolicyController`` does
   (:func:`fwuav_drake.slope_policies.postprocess_slopes`: zero-sum projection and the bound
   ``|slope| <= 0.5 f``, both switchable) and integrated over one period with the carried deviation ``Delta``
   (100 Crouch-Grossman steps by default, :func:`fwuav_drake.integrators.integrate`);
3. ``Delta <- Delta + (T/10) sum_s slope_s`` (zero up to round-off with the projection);
4. ``e_i(k+1) = ||X((k+1)T) - X_d||_W`` is recorded.

Divergence: a run whose state becomes non-finite, or whose weighted error exceeds
``divergence_threshold`` (default 1e3, i.e. a thousand perturbation scales: 0.8 m or 14 m/s off
the reference orbit), is marked diverged at that period and no longer integrated. Its error is
recorded at that period when finite, and ``inf`` afterwards, so every row stays in the matrix and
any metric sees it. A policy that returns non-finite slopes is marked the same way with its own
status. Nothing raises mid-run except a policy returning the wrong shape (a programming error).
"""
from __future__ import annotations

import concurrent.futures as cf
import hashlib
import json
import multiprocessing
import os
import sys
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from fwuav_drake.fileio import atomic_savez
from fwuav_drake.integrators import deviation_from_slopes, integrate
from fwuav_drake.model import FlappingWingModel
from fwuav_drake.orbit import HoverOrbit
from fwuav_drake.tracking import normalised_error, tracking_error, weighted_error_norm

from .control import N_CHANNELS, N_SLOPES, policy_name, postprocess_slopes, project_zero_sum, slope_bound
from .initial_conditions import InitialConditions
from .noise import MeasurementNoise, oplus, period_noise, run_noise_seed

__all__ = [
    "ClosedLoopConfig",
    "BatchResult",
    "EvaluationResult",
    "ClosedLoopTrajectory",
    "evaluate_batch",
    "run_evaluation",
    "simulate_closed_loop",
    "STATUS_NAMES",
    "DEFAULT_DIVERGENCE_THRESHOLD",
]

#: Weighted error above which a run counts as diverged and stops being integrated.
DEFAULT_DIVERGENCE_THRESHOLD = 1e3
#: Run status codes.
OK, DIVERGED_THRESHOLD, DIVERGED_NONFINITE, POLICY_NONFINITE = 0, 1, 2, 3
STATUS_NAMES = {OK: "ok", DIVERGED_THRESHOLD: "diverged (error above threshold)",
                DIVERGED_NONFINITE: "diverged (non-finite state)", POLICY_NONFINITE: "policy returned non-finite slopes"}  # fmt: skip
RESULT_FORMAT = "fwuav-evaluation"


@dataclass(frozen=True)
class ClosedLoopConfig:
    """Settings of the closed loop (identical for every method evaluated).

    Attributes:
        periods: flapping periods per run (200 in the reference).
        steps_per_period: integration steps per period (multiple of 10).
        zero_sum_projection: subtract each channel's mean slope before applying (``decisions.md``);
            False reproduces the reference's drifting deviation.
        clip: clip applied slopes to ``|slope| <= slope_bound``.
        slope_bound: the bound [rad/s]; None means ``0.5 f`` of the model.
        divergence_threshold: weighted error above which a run is marked diverged; None: only
            non-finite states count as diverged.
        method: ``"cg4"`` (Crouch-Grossman, default) or ``"rk4"``.
        noise: measurement noise on the policy input, or None.
    """

    periods: int = 200
    steps_per_period: int = 100
    zero_sum_projection: bool = True
    clip: bool = True
    slope_bound: float | None = None
    divergence_threshold: float | None = DEFAULT_DIVERGENCE_THRESHOLD
    method: str = "cg4"
    noise: MeasurementNoise | None = None

    def __post_init__(self) -> None:
        if int(self.periods) != self.periods or self.periods < 0:
            raise ValueError(f"periods must be a non-negative integer, got {self.periods}")
        if self.steps_per_period <= 0 or self.steps_per_period % 10:
            raise ValueError(f"steps_per_period must be a positive multiple of 10, got {self.steps_per_period}")
        if self.slope_bound is not None and not (self.slope_bound > 0):
            raise ValueError(f"slope_bound must be positive, got {self.slope_bound}")
        if self.divergence_threshold is not None and not (self.divergence_threshold > 0):
            raise ValueError(f"divergence_threshold must be positive, got {self.divergence_threshold}")

    def bound_for(self, model: FlappingWingModel) -> float | None:
        """The clipping bound used with ``model`` (None when clipping is off)."""
        if not self.clip:
            return None
        return float(self.slope_bound) if self.slope_bound is not None else slope_bound(model.frequency)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["noise"] = None if self.noise is None else self.noise.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ClosedLoopConfig":
        d = dict(d)
        if d.get("noise") is not None:
            d["noise"] = MeasurementNoise(**d["noise"])
        return cls(**d)


@dataclass(frozen=True, eq=False)
class BatchResult:
    """Closed-loop errors of a batch of runs.

    Attributes:
        errors: ``||X(kT) - X_d||_W`` (B, periods+1), k = 0..periods; ``inf`` after divergence.
        status: run status code (B,) (see ``STATUS_NAMES``).
        diverged_period: period index at which the run was marked diverged, -1 if never (B,).
        clipped_periods: number of periods in which at least one slope was clipped (B,).
    """

    errors: np.ndarray
    status: np.ndarray
    diverged_period: np.ndarray
    clipped_periods: np.ndarray


def _call_policy(policy: Any, X_meas: np.ndarray, X_d: np.ndarray, pv: np.ndarray, k: int) -> np.ndarray:
    """The policy's raw slopes (n,60) for measured states (n,18) at the start of period ``k``."""
    inp = X_meas if getattr(policy, "wants_state", False) else normalised_error(X_meas, X_d, pv)
    out = policy(inp)
    if hasattr(out, "detach"):  # a torch tensor
        out = out.detach().cpu().numpy()
    s = np.asarray(out, dtype=float)
    n = X_meas.shape[0]
    if s.shape != (n, N_SLOPES):
        raise ValueError(f"policy {policy_name(policy)!r} returned shape {s.shape} at period {k}; "
                         f"expected ({n}, {N_SLOPES})")
    return s


def _apply(raw: np.ndarray, config: "ClosedLoopConfig", bound: float | None) -> tuple[np.ndarray, np.ndarray]:
    """(applied slopes, whether the bound was active) for finite raw slopes (n,60)."""
    applied = postprocess_slopes(raw, bound=bound, zero_sum_projection=config.zero_sum_projection,
                                 clip=bound is not None)  # fmt: skip
    if bound is None:
        return applied, np.zeros(raw.shape[0], bool)
    centred = project_zero_sum(raw) if config.zero_sum_projection else raw
    return applied, np.any(np.abs(centred) > bound, axis=1)


def _advance(model: FlappingWingModel, X: np.ndarray, delta: np.ndarray, slopes: np.ndarray, t0: float,
             config: ClosedLoopConfig, record_every: int):
    """Integrate one period of every row; returns (recorded states (B, n_rec, 18), times, per-step
    deviation (K, B, 6), deviation at the period end (B, 6))."""
    K = config.steps_per_period
    T = model.period
    d_steps, rates, d_end = deviation_from_slopes(slopes[:, None, :], K, T, delta)
    traj = integrate(model, X, h=T / K, n_steps=K, t0=t0, delta=d_steps, delta_rate=rates,
                     method=config.method, record_every=record_every, validate=False)  # fmt: skip
    return traj, d_steps, d_end


def evaluate_batch(
    policy: Callable[[np.ndarray], np.ndarray],
    orbit: HoverOrbit,
    X0: np.ndarray,
    config: ClosedLoopConfig = ClosedLoopConfig(),
    *,
    model: FlappingWingModel | None = None,
    run_index: np.ndarray | None = None,
    noise_seed: int | None = None,
    on_period: Callable[[int], None] | None = None,
    checkpoint: str | os.PathLike[str] | None = None,
    checkpoint_every: int = 10,
) -> BatchResult:
    """Close the loop with ``policy`` from every state of ``X0`` (B,18) for ``config.periods`` periods.

    Args:
        policy: (b,12) normalised errors -> (b,60) slopes [rad/s]; called once per period with the
            rows still alive.
        orbit: the reference orbit (``X_d`` = its phase-0 state, ``PV`` = its scales).
        X0: initial states (B,18).
        config: closed-loop settings.
        model: the plant (default ``orbit.model()``).
        run_index: global index of each run (B,), which seeds its measurement noise.
        noise_seed: base seed of the measurement noise (needed when ``config.noise`` is set).
        on_period: called with the number of periods done after each period (progress reporting).
        checkpoint: file for the loop state (states, deviations, errors, status) every
            ``checkpoint_every`` periods, written atomically; when it exists, the batch resumes from it
            and gives the errors of an uninterrupted run bit for bit (the noise depends only on the
            run index and the period). It is checked against ``X0``, ``run_index``, ``config``,
            ``noise_seed``, the orbit and the model; the caller keeps the policy the same
            (:func:`run_evaluation` does, through its parts manifest). It is left in place after the last period: the caller deletes it once the
            result is saved.
        checkpoint_every: periods between two checkpoint writes.
    """
    model = orbit.model() if model is None else model
    X = np.array(X0, dtype=float, copy=True)
    if X.ndim != 2 or X.shape[1] != 18:
        raise ValueError(f"initial states must have shape (B, 18), got {X.shape}")
    B, P = X.shape[0], int(config.periods)
    Xd, pv = np.asarray(orbit.X0), np.asarray(orbit.scales)
    run_index = np.arange(B) if run_index is None else np.asarray(run_index)
    run_seeds = None
    if config.noise is not None:
        if noise_seed is None:
            raise ValueError("measurement noise needs a noise_seed")
        run_seeds = [run_noise_seed(noise_seed, i) for i in run_index]
    bound = config.bound_for(model)
    thr = np.inf if config.divergence_threshold is None else float(config.divergence_threshold)

    errors = np.full((B, P + 1), np.inf)
    status = np.zeros(B, dtype=np.int8)
    diverged_period = np.full(B, -1, dtype=np.int32)
    clipped = np.zeros(B, dtype=np.int32)
    delta = np.zeros((B, N_CHANNELS))
    e0 = weighted_error_norm(X, Xd, pv)
    errors[:, 0] = np.where(np.isfinite(e0), e0, np.inf)
    bad0 = ~np.isfinite(e0)
    status[bad0], diverged_period[bad0] = DIVERGED_NONFINITE, 0
    over0 = np.isfinite(e0) & (e0 > thr)
    status[over0], diverged_period[over0] = DIVERGED_THRESHOLD, 0
    T = model.period
    start = 0
    if checkpoint is not None:
        if int(checkpoint_every) != checkpoint_every or checkpoint_every <= 0:
            raise ValueError(f"checkpoint_every must be a positive integer, got {checkpoint_every}")
        batch_id = {"X0": _array_sha256(X0), "run_index": run_index.tolist(), "config": config.to_dict()}
        fingerprint = _digest(batch_id | {"noise_seed": noise_seed, "orbit": orbit.fingerprint(), "model": model.describe()})
        # checkpoints of the first version (2026-12-12, before 17:00 UTC) hashed the batch only
        state = _read_batch_checkpoint(Path(checkpoint), (fingerprint, _digest(batch_id)), B, P)
        if state is not None:
            start = state.pop("periods_done")
            X, delta, errors = state["X"], state["delta"], state["errors"]
            status, diverged_period, clipped = state["status"], state["diverged_period"], state["clipped"]
    with np.errstate(all="ignore"):
        for k in range(start, P):
            alive = np.flatnonzero(status == OK)
            if alive.size == 0:
                break
            Xa = X[alive]
            Xm = Xa
            if run_seeds is not None:
                dn = np.stack([period_noise(config.noise, run_seeds[i], k) for i in alive])
                Xm = oplus(Xa, dn * pv)
            raw = _call_policy(policy, Xm, Xd, pv, k)
            finite = np.all(np.isfinite(raw), axis=1)
            if not np.all(finite):
                bad = alive[~finite]
                status[bad], diverged_period[bad] = POLICY_NONFINITE, k
                alive, Xa, raw = alive[finite], Xa[finite], raw[finite]
                if alive.size == 0:
                    break
            applied, active = _apply(raw, config, bound)
            clipped[alive] += active
            traj, _, d_end = _advance(model, Xa, delta[alive], applied, k * T, config, config.steps_per_period)
            Xn = traj.X[:, -1, :]
            e = weighted_error_norm(Xn, Xd, pv)
            X[alive], delta[alive] = Xn, d_end
            nonfinite = ~(np.all(np.isfinite(Xn), axis=1) & np.isfinite(e))
            errors[alive, k + 1] = np.where(nonfinite, np.inf, e)
            over = ~nonfinite & (e > thr)
            status[alive[nonfinite]], diverged_period[alive[nonfinite]] = DIVERGED_NONFINITE, k + 1
            status[alive[over]], diverged_period[alive[over]] = DIVERGED_THRESHOLD, k + 1
            if checkpoint is not None and (k + 1) % checkpoint_every == 0 and k + 1 < P:
                atomic_savez(Path(checkpoint), fingerprint=np.array(fingerprint), periods_done=np.array(k + 1),
                             X=X, delta=delta, errors=errors, status=status, diverged_period=diverged_period,
                             clipped=clipped)  # fmt: skip
            if on_period is not None:
                on_period(k + 1)
    return BatchResult(errors=errors, status=status, diverged_period=diverged_period, clipped_periods=clipped)


_CHECKPOINT_FIELDS = ("X", "delta", "errors", "status", "diverged_period", "clipped")


def _array_sha256(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a, dtype=float).tobytes()).hexdigest()


def _read_batch_checkpoint(path: Path, accepted: tuple[str, ...], B: int, P: int) -> dict[str, Any] | None:
    """The loop state saved in ``path``, or None when there is none (or it is torn: the batch starts
    over, with a warning). A readable checkpoint whose fingerprint is not in ``accepted`` (made for
    another batch) is an error."""
    if not path.exists():
        return None
    try:
        with np.load(path) as z:
            state = {k: z[k].copy() for k in _CHECKPOINT_FIELDS}
            stored, done = str(z["fingerprint"]), int(z["periods_done"])
    except Exception as exc:  # an interrupted write (atomic writes make this unlikely)
        warnings.warn(f"unreadable evaluation checkpoint {path} ({exc}); the batch starts over")
        return None
    if stored not in accepted:
        raise ValueError(f"evaluation checkpoint {path} was made for other initial states, run indices, "
                         f"closed-loop settings, noise seed, orbit or model; remove it (or, under "
                         f"run_evaluation, its parts folder {path.parent}) to start that batch over")
    if not (0 < done <= P) or state["X"].shape != (B, 18) or state["errors"].shape != (B, P + 1):
        raise ValueError(f"evaluation checkpoint {path} is inconsistent: {done} periods done of {P}, "
                         f"states {state['X'].shape} for a batch of {B}")
    state["periods_done"] = done
    return state


# --------------------------------------------------------------------------------------------
# Whole evaluation sets: chunks, worker processes, resumable partial files.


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


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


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
    digest = _digest({k: metadata[k] for k in ("policy", "orbit", "model", "config", "noise_seed")}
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
        x0_sha = _array_sha256(ics.X0)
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


# --------------------------------------------------------------------------------------------
# One recorded closed-loop trajectory (for the hover-control figure).


@dataclass(frozen=True, eq=False)
class ClosedLoopTrajectory:
    """A closed-loop run recorded at every integration step.

    Attributes:
        t: times [s] (N,).
        X: states (N,18).
        delta: wing deviations [rad] at the sample times (N,6) (channel order of ``DEVIATION_CHANNELS``).
        slopes: applied slopes per period [rad/s] (P,60).
        tracking_error: the 12-dim error against the orbit sampled at the same phase (N,12)
            [m, rad, m/s, rad/s].
        period_errors: ``||X(kT) - X_d||_W`` (P+1,).
    """

    t: np.ndarray
    X: np.ndarray
    delta: np.ndarray
    slopes: np.ndarray
    tracking_error: np.ndarray
    period_errors: np.ndarray


def simulate_closed_loop(
    policy: Callable[[np.ndarray], np.ndarray],
    orbit: HoverOrbit,
    X0: np.ndarray,
    config: ClosedLoopConfig = ClosedLoopConfig(),
    *,
    model: FlappingWingModel | None = None,
    rng: np.random.Generator | None = None,
) -> ClosedLoopTrajectory:
    """One closed-loop run from ``X0`` (18,), recorded at every step, with the same loop as
    :func:`evaluate_batch` (stops early if the run diverges)."""
    model = orbit.model() if model is None else model
    X = np.asarray(X0, dtype=float).reshape(1, 18)
    K, T = config.steps_per_period, model.period
    Xd, pv = np.asarray(orbit.X0), np.asarray(orbit.scales)
    orbit_steps = orbit.reference_states(K, 1)[:-1]  # phase samples 0..K-1
    run_seed = None
    if config.noise is not None:
        if rng is None:
            raise ValueError("measurement noise needs rng (a numpy Generator)")
        run_seed = int(rng.integers(0, 2**63 - 1))
    bound = config.bound_for(model)
    thr = np.inf if config.divergence_threshold is None else config.divergence_threshold
    ts, Xs, Ds, S, E = [0.0], [X[0]], [np.zeros(N_CHANNELS)], [], [float(weighted_error_norm(X[0], Xd, pv))]
    delta = np.zeros((1, N_CHANNELS))
    with np.errstate(all="ignore"):
        for k in range(config.periods):
            Xm = X if run_seed is None else oplus(X, period_noise(config.noise, run_seed, k)[None] * pv)
            raw = _call_policy(policy, Xm, Xd, pv, k)
            if not np.all(np.isfinite(raw)):
                break
            applied, _ = _apply(raw, config, bound)
            traj, d_steps, d_end = _advance(model, X, delta, applied, k * T, config, 1)
            ts.extend(traj.t[1:])
            Xs.extend(traj.X[0, 1:])
            Ds.extend(list(d_steps[1:, 0]) + [d_end[0]])
            S.append(applied[0])
            X, delta = traj.X[:, -1], d_end
            E.append(float(weighted_error_norm(X[0], Xd, pv)))
            if not np.isfinite(E[-1]) or E[-1] > thr:
                break
    Xs = np.asarray(Xs)
    phase = np.arange(len(Xs)) % K
    return ClosedLoopTrajectory(
        t=np.asarray(ts), X=Xs, delta=np.asarray(Ds), slopes=np.asarray(S).reshape(-1, N_SLOPES),
        tracking_error=tracking_error(Xs, orbit_steps[phase]), period_errors=np.asarray(E),
    )  # fmt: skip
