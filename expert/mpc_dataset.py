"""Demonstration data sets of the MPC expert: generation (parallel, kill-safe, resumable) and loading.

Layout of a data-set directory
------------------------------
* ``manifest.json``: format, the orbit fingerprint (variant, frequency, ``X0``, ``PV``), the full
  model parameters, the MPC settings, the seed, the number of initial conditions, the periods per
  run, the target number of expert pairs, the finished shards with their SHA-256, and
  ``complete``. Written atomically (temporary file, fsync, rename) after every shard.
* ``shards/ic_NNNNNN.npz``: everything about initial condition ``NNNNNN`` (one closed-loop run of
  ``periods`` MPC periods): period-start states (P+1,18), normalised errors (P+1,12), weighted
  errors (P+1,), applied slopes (P,60), and per solve the acceptance, status, time, cost,
  attempts, and ``settings``: the JSON fingerprint of what the run depends on (variant, orbit,
  model, MPC settings, seed, periods; shards written before it existed lack it). Written
  atomically, so a shard is either complete or absent. File handling: ``expert/dataset_files.py``.
* ``summary.json``: acceptance rate, median solve time, error reduction per period (rewritten after
  every shard; its ``complete`` flag is the manifest's).

Kill-safety and determinism: the work unit is one initial condition, its shard name is its index,
and its retries are seeded from ``(seed, index)``; a run killed at any moment (SIGKILL included)
and restarted with the same arguments keeps every finished shard, recomputes only missing ones and
ends with the same data set. Shards present on disk but not yet in the manifest (killed between
the two renames) are verified and adopted if their settings fingerprint is this run's; a shard of
other settings, or one without a fingerprint that no valid manifest lists, is set aside
(``*.foreign``) and recomputed. A corrupt shard is reported by name (on standard error) and set
aside (``*.corrupt``), never silently used.

Pairs and loading: ``expert/dataset_loader.py`` (re-exported here). With ``target_pairs`` the runs
are computed in index order until the finished ones give enough pairs.
"""
from __future__ import annotations

import os
import sys
from concurrent.futures import FIRST_COMPLETED, Executor, Future, wait
from contextlib import ExitStack
from pathlib import Path
from typing import Any, Callable

import numpy as np

from fwuav_drake.fileio import atomic_write_bytes, atomic_write_json
from fwuav_drake.orbit import HoverOrbit
from fwuav_drake.executors import open_executor, require_distributed
from fwuav_drake.tracking import perturb_states, sample_unit_blocks, weighted_error_norm
from fwuav_drake.validation import check_float, check_int

from .dataset_files import (
    DATASET_FORMAT, DATASET_FORMAT_VERSION, check_same_run, npz_bytes, read_manifest, read_shard, settings_array,
    sha256_hex, shard_mismatch, shard_name, shard_settings, writer_lock,
)  # fmt: skip
from .dataset_loader import N_ZERO_PAIRS, ExpertDataset, count_expert_pairs, dataset_info, load_dataset
from .mpc import MPCConfig, cached_problem, run_mpc

__all__ = [
    "DATASET_FORMAT",
    "ExpertDataset",
    "sample_initial_conditions",
    "generate_dataset",
    "load_dataset",
    "dataset_info",
    "run_initial_condition",
    "N_ZERO_PAIRS",
]


# ------------------------------------------------------------------------------ sampling ----
def sample_initial_conditions(orbit: HoverOrbit, n_ics: int, seed: int, *,
                              max_initial_error: float | None = None) -> np.ndarray:
    """The ``n_ics`` initial states (n_ics,18) of a data set: ``decisions.md`` sampling
    (radius-uniform unit blocks from ``numpy.random.default_rng(seed)``, scaled by ``PV``,
    ``R = R_d exp(hat(dtheta))``). IC ``i`` does not depend on ``n_ics``.

    ``max_initial_error``: keep only draws with ``||X0 - X_d||_W`` below it (rejection, in draw
    order, so IC ``i`` is the ``i``-th kept draw; the evaluation set's rule is ``< 1``). None: every
    draw (the paper's data), the stream being then exactly the unfiltered one.
    """
    n_ics = check_int(n_ics, "n_ics", minimum=1)
    rng = np.random.default_rng(check_int(seed, "seed", minimum=0))
    pv = np.asarray(orbit.scales)
    if max_initial_error is None:
        return perturb_states(orbit.X0, sample_unit_blocks(rng, n_ics) * pv)
    limit = check_float(max_initial_error, "max_initial_error", minimum=0.0, min_exclusive=True)
    kept: list[np.ndarray] = []
    n_kept = 0
    while n_kept < n_ics:
        if len(kept) * _REJECTION_CHUNK >= 10_000_000:
            raise ValueError(f"fewer than {n_ics} of 1e7 draws have a weighted initial error below {limit}")
        dX = sample_unit_blocks(rng, _REJECTION_CHUNK) * pv  # fixed chunks: IC i independent of n_ics
        ok = weighted_error_norm(perturb_states(orbit.X0, dX), orbit.X0, pv) < limit
        kept.append(dX[ok])
        n_kept += int(ok.sum())
    return perturb_states(orbit.X0, np.concatenate(kept)[:n_ics])


#: Draws per rejection round of :func:`sample_initial_conditions` (fixed, so IC ``i`` never depends on ``n_ics``).
_REJECTION_CHUNK = 256


# ----------------------------------------------------------------------------- the worker ----
def run_initial_condition(orbit: HoverOrbit, config: dict[str, Any], x0: np.ndarray, seed: int, ic_index: int,
                          periods: int, plant_disturbance: dict[str, Any] | None = None) -> dict[str, np.ndarray]:
    """Run ``periods`` MPC periods from ``x0`` and return the shard arrays (worker function); the
    nominal MPC flies the plant with ``plant_disturbance`` (a ``Disturbance.to_dict()``) when given."""
    p = cached_problem(orbit, config)
    rng = np.random.default_rng([int(seed), int(ic_index)])
    plant = None
    if plant_disturbance is not None:
        from fwuav_drake.disturbances import Disturbance

        plant = Disturbance.from_dict(plant_disturbance).plant_model(p.model)
    try:
        run = run_mpc(x0, periods, problem=p, rng=rng, plant=plant)
    except RuntimeError as err:  # the applied simulation diverged: the whole run is unusable
        P = int(periods)
        nan = np.full((P + 1, 18), np.nan)
        nan[0] = x0
        return {"ic_index": np.array(ic_index), "period_states": nan,
                "normalised_errors": np.full((P + 1, 12), np.nan), "weighted_errors": np.full(P + 1, np.nan),
                "slopes": np.zeros((P, 60)), "accepted": np.zeros(P, bool),
                "status": np.array([f"diverged: {err}"] * P), "solve_s": np.zeros(P), "cost": np.full(P, np.inf),
                "attempts": np.zeros(P, int), "diverged": np.array(True)}
    return {
        "ic_index": np.array(ic_index),
        "period_states": run.period_start_states,
        "normalised_errors": run.normalised_errors,
        "weighted_errors": run.period_errors,
        "slopes": run.slopes,
        "accepted": run.accepted,
        "status": np.array(run.statuses),
        "solve_s": run.solve_times,
        "cost": np.array([s.cost for s in run.solutions]),
        "attempts": np.array([s.attempts for s in run.solutions]),
        "diverged": np.array(False),
    }


# --------------------------------------------------------------------------- the manifest ----
def _manifest_header(orbit: HoverOrbit, config: MPCConfig, n_ics: int, seed: int, periods: int,
                     target_pairs: int | None, n_zero: int, plant_disturbance: Any = None,
                     max_initial_error: float | None = None) -> dict[str, Any]:
    more = {} if plant_disturbance is None else {"plant_disturbance": plant_disturbance.to_dict()}
    if max_initial_error is not None:
        more["max_initial_error"] = float(max_initial_error)
    return {
        "format": DATASET_FORMAT,
        "format_version": DATASET_FORMAT_VERSION,
        "variant": orbit.variant,
        "orbit": orbit.fingerprint(),
        "model": orbit.model().describe(),
        "mpc": config.to_dict(),
        "seed": int(seed),
        "n_ics": int(n_ics),
        "periods": int(periods),
        "target_pairs": None if target_pairs is None else int(target_pairs),
        "n_zero_pairs": int(n_zero),
        "sampling": "decisions.md: radius-uniform unit blocks (numpy default_rng(seed)), R = R_d exp(hat(dtheta))",
        **more,  # only a disturbed plant adds a key: nominal manifests are what they were
    }


# ----------------------------------------------------------------------------- generation ----
def generate_dataset(
    *,
    orbit: HoverOrbit,
    n_ics: int,
    seed: int,
    out: str | os.PathLike[str],
    config: MPCConfig | None = None,
    periods: int = 3,
    target_pairs: int | None = None,
    n_zero: int = N_ZERO_PAIRS,
    workers: int = 1,
    scheduler: str | None = None,
    executor: Executor | None = None,
    progress: bool = True,
    on_shard: Callable[[int], None] | None = None,
    plant_disturbance: Any = None,
    max_initial_error: float | None = None,
) -> Path:
    """Generate (or resume) a data set in ``out``; returns the directory.

    Args:
        orbit: hover orbit (reference motion, variant, ``PV``).
        n_ics: number of initial conditions (an upper bound when ``target_pairs`` is given).
        seed: seed of the initial conditions and of every run's retries.
        out: data-set directory (created; an existing one must have been made with the same arguments).
        config: MPC settings.
        periods: MPC periods per run (3).
        target_pairs: stop once the finished runs, in IC order, give this many expert pairs.
        n_zero: zero pairs appended (300).
        workers: processes of the local pool (ignored with ``scheduler``/``executor``).
        scheduler: Dask scheduler address; work goes through ``Client(address).get_executor()``.
        executor: an explicit ``concurrent.futures`` executor (the caller owns it).
        progress: show progress with rate and ETA (``fwuav_drake.progress.progress_bar``: a bar on a
            terminal, a line per 10 % in a log).
        on_shard: callback after each shard is written (used by tests).
        plant_disturbance: a :class:`fwuav_drake.disturbances.Disturbance` of the plant the
            (nominal) MPC flies; recorded in the manifest as ``plant_disturbance`` and part of
            the shards' settings. None (default): the nominal plant, the paper's data.
        max_initial_error: keep only initial conditions with ``||X0 - X_d||_W`` below it (the
            evaluation set's region is ``< 1``); recorded in the manifest as ``max_initial_error``.
            None (default): every draw, the paper's data.
    """
    config = config or MPCConfig()
    if config.mode != "full":
        raise ValueError(f"expert data sets need converged labels: MPC mode {config.mode!r} is not allowed, use 'full'")
    n_ics = check_int(n_ics, "n_ics", minimum=1)
    seed = check_int(seed, "seed", minimum=0)
    periods = check_int(periods, "periods", minimum=1)
    n_zero = check_int(n_zero, "n_zero", minimum=0)
    workers = check_int(workers, "workers", minimum=1)
    if target_pairs is not None:
        target_pairs = check_int(target_pairs, "target_pairs", minimum=1)
    if max_initial_error is not None:
        max_initial_error = check_float(max_initial_error, "max_initial_error", minimum=0.0, min_exclusive=True)
    if scheduler and executor is None:
        require_distributed()  # one line before any work
    if plant_disturbance is not None:
        from fwuav_drake.disturbances import Disturbance

        if not isinstance(plant_disturbance, Disturbance):
            raise TypeError(f"plant_disturbance must be a Disturbance, got {type(plant_disturbance).__name__}")
        if plant_disturbance.is_zero:
            plant_disturbance = None  # the nominal plant: the data set is the nominal one
        else:
            plant_disturbance.plant_model(orbit.model())  # refused in one line before any work
    out = Path(out)
    shard_dir = out / "shards"
    if shard_dir.is_symlink():
        raise RuntimeError(f"refusing to write data set {out}: its shards folder is a symbolic link")
    shard_dir.mkdir(parents=True, exist_ok=True)
    with writer_lock(out):
        return _generate_locked(out, shard_dir, orbit=orbit, n_ics=n_ics, seed=seed, config=config,
                                periods=periods, target_pairs=target_pairs, n_zero=n_zero, workers=workers,
                                scheduler=scheduler, executor=executor, progress=progress, on_shard=on_shard,
                                plant_disturbance=plant_disturbance, max_initial_error=max_initial_error)


def _warn(text: str) -> None:
    print(f"warning: {text}", file=sys.stderr)  # stdout carries the command's JSON only


def _set_aside(path: Path, suffix: str, why: str) -> None:
    _warn(f"shard {path} {why}; set aside as {path.name}{suffix} and recomputed")
    os.replace(path, path.with_name(path.name + suffix))


def _generate_locked(out: Path, shard_dir: Path, *, orbit, n_ics, seed, config, periods, target_pairs, n_zero,
                     workers, scheduler, executor, progress, on_shard, plant_disturbance,
                     max_initial_error) -> Path:
    header = _manifest_header(orbit, config, n_ics, seed, periods, target_pairs, n_zero, plant_disturbance,
                              max_initial_error)
    settings = shard_settings(header)
    man_path = out / "manifest.json"
    manifest = dict(header, shards={}, complete=False)
    if man_path.exists() or man_path.is_symlink():
        old = read_manifest(man_path)
        check_same_run(old, header, out)
        manifest["shards"] = dict(old["shards"])
    X0s = sample_initial_conditions(orbit, n_ics, seed, max_initial_error=max_initial_error)
    # Verify listed shards; adopt unlisted ones (killed between shard and manifest writes) only when
    # their settings fingerprint is this run's.
    done: dict[int, dict[str, np.ndarray]] = {}
    for path in sorted(shard_dir.glob("ic_*.npz")):
        try:
            i = int(path.stem.split("_")[1])
        except ValueError:
            _warn(f"{path} is not a shard name of this tool; left alone")
            continue
        rec = manifest["shards"].get(path.name)
        try:
            arrays = read_shard(path, periods, rec["sha256"] if rec else None)
            if int(arrays["ic_index"]) != i or not np.allclose(arrays["period_states"][0], X0s[i], atol=0, rtol=0):
                raise ValueError(f"shard {path} is corrupt: it does not belong to initial condition {i}")
        except (ValueError, IndexError) as err:
            _warn(f"{err}; set aside as {path.name}.corrupt and recomputed")
            os.replace(path, path.with_name(path.name + ".corrupt"))
            manifest["shards"].pop(path.name, None)
            continue
        foreign = shard_mismatch(arrays, settings, vouched=rec is not None)
        if foreign is not None:
            _set_aside(path, ".foreign", foreign)
            manifest["shards"].pop(path.name, None)
            continue
        if rec is None:
            manifest["shards"][path.name] = {"ic_index": i, "sha256": sha256_hex(path.read_bytes())}
        done[i] = arrays
    for name in list(manifest["shards"]):
        if not (shard_dir / name).exists():
            manifest["shards"].pop(name)
    atomic_write_json(man_path, manifest)

    def enough() -> bool:
        if target_pairs is None:
            return all(i in done for i in range(n_ics))
        total = 0
        for i in range(n_ics):
            if i not in done:
                return False
            total += count_expert_pairs(done[i])
            if total >= target_pairs:
                return True
        return True

    todo = [i for i in range(n_ics) if i not in done]
    with ExitStack() as stack:
        n_parallel = workers
        if executor is None:  # a pool even for one worker: the writer stays apart from the MPC runs
            executor = stack.enter_context(open_executor(workers=workers, scheduler=scheduler, pool_of_one=True))
            n_parallel = executor.n_parallel
        _run_shards(executor, n_parallel, todo, enough, orbit=orbit, config=config, X0s=X0s, seed=seed,
                    periods=periods, n_ics=n_ics, settings=settings, shard_dir=shard_dir, man_path=man_path,
                    manifest=manifest, done=done, out=out, progress=progress, on_shard=on_shard)
    if enough():
        total = sum(count_expert_pairs(done[i]) for i in range(n_ics) if i in done)
        if target_pairs is not None and total < target_pairs:
            manifest["complete"] = False
            manifest["note"] = f"all {n_ics} initial conditions done but only {total} < {target_pairs} pairs"
        else:
            manifest["complete"] = True
        atomic_write_json(man_path, manifest)
        if manifest["complete"]:
            ds = load_dataset(out)
            atomic_write_json(out / "summary.json", ds.summary())
    return out


def _run_shards(executor: Executor, n_parallel: int, todo: list[int], enough: Callable[[], bool], *, orbit, config,
                X0s, seed, periods, n_ics, settings, shard_dir, man_path, manifest, done, out, progress,
                on_shard) -> None:
    """Compute the shards of ``todo`` in index order, about two per parallel slot at a time, until
    ``enough()``; each is written (shard, then manifest and summary) as soon as it is back."""
    cfg = config.to_dict()
    bar = None
    if progress:
        from fwuav_drake.progress import progress_bar

        bar = progress_bar(total=n_ics, initial=len(done), unit="IC", desc=f"expert data set ({orbit.variant})",
                           dynamic_ncols=True)
    try:
        pending: dict[Future, int] = {}
        it = iter(todo)
        while not enough():
            while len(pending) < 2 * n_parallel:
                i = next(it, None)
                if i is None:
                    break
                pending[executor.submit(run_initial_condition, orbit, cfg, X0s[i], seed, i, periods,
                                        manifest.get("plant_disturbance"))] = i
            if not pending:
                break
            finished, _ = wait(list(pending), return_when=FIRST_COMPLETED)
            for f in sorted(finished, key=lambda f: pending[f]):
                i = pending.pop(f)
                arrays = dict(f.result(), settings=settings_array(settings))
                data = npz_bytes(arrays)
                name = shard_name(i)
                atomic_write_bytes(shard_dir / name, data)
                manifest["shards"][name] = {"ic_index": i, "sha256": sha256_hex(data)}
                atomic_write_json(man_path, manifest)
                done[i] = arrays
                atomic_write_json(out / "summary.json", load_dataset(out).summary())  # says complete: false
                if bar is not None:
                    n_acc = sum(int(np.sum(d["accepted"])) for d in done.values())
                    bar.set_postfix(pairs=sum(count_expert_pairs(d) for d in done.values()),
                                    accepted=f"{n_acc}/{periods * len(done)}")
                    bar.update(1)
                if on_shard is not None:
                    on_shard(i)
        for f in pending:
            f.cancel()
    finally:
        if bar is not None:
            bar.close()
