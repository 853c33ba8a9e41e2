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

Pairs (``decisions.md``): for each period of each run, (normalised 12-dim error at the period
start, the 60 slopes applied in it), kept only if the solve was accepted and the weighted error
fell over the period; then ``n_zero`` zero pairs. With ``target_pairs`` the expert pairs are the
first ``target_pairs`` in IC order (runs are computed in index order until enough exist).
"""
from __future__ import annotations

import json
import os
import sys
from concurrent.futures import Executor, Future, ProcessPoolExecutor, wait, FIRST_COMPLETED
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from fwuav_drake.fileio import atomic_write_bytes, atomic_write_json
from fwuav_drake.orbit import HoverOrbit
from fwuav_drake.processes import exit_with_parent
from fwuav_drake.tracking import perturb_states, sample_unit_blocks
from fwuav_drake.validation import check_int

from .dataset_files import (
    DATASET_FORMAT, DATASET_FORMAT_VERSION, check_same_run, npz_bytes, read_manifest, read_shard, settings_array,
    sha256_hex, shard_mismatch, shard_name, shard_settings, writer_lock,
)  # fmt: skip
from .mpc import MPCConfig, cached_problem, run_mpc

__all__ = [
    "DATASET_FORMAT",
    "ExpertDataset",
    "sample_initial_conditions",
    "generate_dataset",
    "load_dataset",
    "dataset_info",
    "run_initial_condition",
]

N_ZERO_PAIRS = 300


# ------------------------------------------------------------------------------ sampling ----
def sample_initial_conditions(orbit: HoverOrbit, n_ics: int, seed: int) -> np.ndarray:
    """The ``n_ics`` initial states (n_ics,18) of a data set: ``decisions.md`` sampling
    (radius-uniform unit blocks from ``numpy.random.default_rng(seed)``, scaled by ``PV``,
    ``R = R_d exp(hat(dtheta))``). IC ``i`` does not depend on ``n_ics``."""
    n_ics = check_int(n_ics, "n_ics", minimum=1)
    rng = np.random.default_rng(check_int(seed, "seed", minimum=0))
    dX = sample_unit_blocks(rng, n_ics) * np.asarray(orbit.scales)
    return perturb_states(orbit.X0, dX)


# ----------------------------------------------------------------------------- the worker ----
def run_initial_condition(orbit: HoverOrbit, config: dict[str, Any], x0: np.ndarray, seed: int, ic_index: int,
                          periods: int) -> dict[str, np.ndarray]:
    """Run ``periods`` MPC periods from ``x0`` and return the shard arrays (worker function)."""
    p = cached_problem(orbit, config)
    rng = np.random.default_rng([int(seed), int(ic_index)])
    try:
        run = run_mpc(x0, periods, problem=p, rng=rng)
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
                     target_pairs: int | None, n_zero: int) -> dict[str, Any]:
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
    }


# -------------------------------------------------------------------------------- pairs ------
def _pairs_from_shards(shards: list[dict[str, np.ndarray]], target: int | None) -> dict[str, np.ndarray]:
    rows: dict[str, list] = {k: [] for k in ("inputs", "targets", "states", "status", "solve_s", "ic_index",
                                              "period", "cost", "error_start", "error_end")}
    for sh in shards:
        acc, we = sh["accepted"], sh["weighted_errors"]
        for P in range(len(acc)):
            if not (acc[P] and np.isfinite(we[P + 1]) and we[P + 1] < we[P]):
                continue
            rows["inputs"].append(sh["normalised_errors"][P])
            rows["targets"].append(sh["slopes"][P])
            rows["states"].append(sh["period_states"][P])
            rows["status"].append(str(sh["status"][P]))
            rows["solve_s"].append(float(sh["solve_s"][P]))
            rows["ic_index"].append(int(sh["ic_index"]))
            rows["period"].append(P)
            rows["cost"].append(float(sh["cost"][P]))
            rows["error_start"].append(float(we[P]))
            rows["error_end"].append(float(we[P + 1]))
    n = len(rows["inputs"]) if target is None else min(target, len(rows["inputs"]))
    out = {
        "inputs": np.array(rows["inputs"][:n], float).reshape(n, 12),
        "targets": np.array(rows["targets"][:n], float).reshape(n, 60),
        "states": np.array(rows["states"][:n], float).reshape(n, 18),
        "status": np.array(rows["status"][:n], dtype="U64").reshape(n),
        "solve_s": np.array(rows["solve_s"][:n], float).reshape(n),
        "ic_index": np.array(rows["ic_index"][:n], int).reshape(n),
        "period": np.array(rows["period"][:n], int).reshape(n),
        "cost": np.array(rows["cost"][:n], float).reshape(n),
        "error_start": np.array(rows["error_start"][:n], float).reshape(n),
        "error_end": np.array(rows["error_end"][:n], float).reshape(n),
    }
    return out


def _n_expert_pairs(sh: dict[str, np.ndarray]) -> int:
    we = sh["weighted_errors"]
    return int(sum(1 for P in range(len(sh["accepted"])) if sh["accepted"][P] and np.isfinite(we[P + 1])
                   and we[P + 1] < we[P]))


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
    """
    config = config or MPCConfig()
    n_ics = check_int(n_ics, "n_ics", minimum=1)
    seed = check_int(seed, "seed", minimum=0)
    periods = check_int(periods, "periods", minimum=1)
    n_zero = check_int(n_zero, "n_zero", minimum=0)
    workers = check_int(workers, "workers", minimum=1)
    if target_pairs is not None:
        target_pairs = check_int(target_pairs, "target_pairs", minimum=1)
    if scheduler and executor is None:
        _require_distributed()
    out = Path(out)
    shard_dir = out / "shards"
    if shard_dir.is_symlink():
        raise RuntimeError(f"refusing to write data set {out}: its shards folder is a symbolic link")
    shard_dir.mkdir(parents=True, exist_ok=True)
    with writer_lock(out):
        return _generate_locked(out, shard_dir, orbit=orbit, n_ics=n_ics, seed=seed, config=config,
                                periods=periods, target_pairs=target_pairs, n_zero=n_zero, workers=workers,
                                scheduler=scheduler, executor=executor, progress=progress, on_shard=on_shard)


def _require_distributed() -> None:
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise RuntimeError("a Dask scheduler needs the 'distributed' package, which is missing: "
                           "pip install 'dask[distributed]' (a dependency of fwuav-drake)") from None


def _warn(text: str) -> None:
    print(f"warning: {text}", file=sys.stderr)  # stdout carries the command's JSON only


def _set_aside(path: Path, suffix: str, why: str) -> None:
    _warn(f"shard {path} {why}; set aside as {path.name}{suffix} and recomputed")
    os.replace(path, path.with_name(path.name + suffix))


def _generate_locked(out: Path, shard_dir: Path, *, orbit, n_ics, seed, config, periods, target_pairs, n_zero,
                     workers, scheduler, executor, progress, on_shard) -> Path:
    header = _manifest_header(orbit, config, n_ics, seed, periods, target_pairs, n_zero)
    settings = shard_settings(header)
    man_path = out / "manifest.json"
    manifest = dict(header, shards={}, complete=False)
    if man_path.exists() or man_path.is_symlink():
        old = read_manifest(man_path)
        check_same_run(old, header, out)
        manifest["shards"] = dict(old["shards"])
    X0s = sample_initial_conditions(orbit, n_ics, seed)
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
            total += _n_expert_pairs(done[i])
            if total >= target_pairs:
                return True
        return True

    todo = [i for i in range(n_ics) if i not in done]
    own_executor = None
    client = None
    if executor is None:
        if scheduler:
            try:
                from distributed import Client
            except ImportError:
                raise RuntimeError("--scheduler needs Dask's distributed scheduler: pip install 'fwuav-drake[dask]' "
                                   "(or dask[distributed])") from None
            client = Client(scheduler)
            executor = client.get_executor()
        else:
            own_executor = executor = ProcessPoolExecutor(max_workers=workers, initializer=exit_with_parent)
    n_parallel = max(1, int(workers)) if scheduler is None else max(1, len(client.scheduler_info()["workers"]))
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
                pending[executor.submit(run_initial_condition, orbit, cfg, X0s[i], seed, i, periods)] = i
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
                    bar.set_postfix(pairs=sum(_n_expert_pairs(d) for d in done.values()),
                                    accepted=f"{n_acc}/{periods * len(done)}")
                    bar.update(1)
                if on_shard is not None:
                    on_shard(i)
        for f in pending:
            f.cancel()
    finally:
        if bar is not None:
            bar.close()
        if own_executor is not None:
            own_executor.shutdown(wait=False, cancel_futures=True)
        if client is not None:
            client.close()
    if enough():
        total = sum(_n_expert_pairs(done[i]) for i in range(n_ics) if i in done)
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


# -------------------------------------------------------------------------------- loading ----
@dataclass(frozen=True, eq=False)
class ExpertDataset:
    """A loaded data set.

    Attributes:
        inputs: (N,12) normalised errors at period starts (zero pairs last).
        targets: (N,60) applied slopes [rad/s].
        states: (N,18) full period-start states (``X0`` of the orbit for zero pairs).
        status, solve_s, ic_index, period, cost, error_start, error_end: per pair (zero pairs:
            ``"zero"``, 0, -1, -1, 0, 0, 0).
        is_zero: (N,) marks the zero pairs.
        manifest: the manifest content.
        runs: per finished run, the accepted flags (n_runs, P) and solve times (n_runs, P).
    """

    inputs: np.ndarray
    targets: np.ndarray
    states: np.ndarray
    status: np.ndarray
    solve_s: np.ndarray
    ic_index: np.ndarray
    period: np.ndarray
    cost: np.ndarray
    error_start: np.ndarray
    error_end: np.ndarray
    is_zero: np.ndarray
    manifest: dict[str, Any]
    run_accepted: np.ndarray
    run_solve_s: np.ndarray
    run_errors: np.ndarray

    @property
    def n_pairs(self) -> int:
        return int(len(self.inputs))

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary (``fwuav expert info``)."""
        m = self.manifest
        acc = self.run_accepted
        errs = self.run_errors  # (n_runs, P+1)
        finite = np.all(np.isfinite(errs), axis=1)
        ratio = errs[finite, 1:] / errs[finite, :-1] if np.any(finite) else np.zeros((0, errs.shape[1] - 1))
        return {
            "format": m["format"],
            "variant": m["variant"],
            "complete": bool(m.get("complete", False)),
            "n_pairs": self.n_pairs,
            "n_zero_pairs": int(np.sum(self.is_zero)),
            "n_expert_pairs": int(np.sum(~self.is_zero)),
            "n_runs": int(len(acc)),
            "n_ics_requested": int(m["n_ics"]),
            "target_pairs": m.get("target_pairs"),
            "seed": int(m["seed"]),
            "periods": int(m["periods"]),
            "n_solves": int(acc.size),
            "acceptance_rate": float(np.mean(acc)) if acc.size else float("nan"),
            "median_solve_s": float(np.median(self.run_solve_s)) if acc.size else float("nan"),
            "p90_solve_s": float(np.percentile(self.run_solve_s, 90)) if acc.size else float("nan"),
            "median_error_reduction_per_period": [float(np.median(ratio[:, P])) if len(ratio) else float("nan")
                                                  for P in range(ratio.shape[1])],
            "median_weighted_error_at_period_boundaries": [float(np.median(errs[finite, P])) if np.any(finite)
                                                           else float("nan") for P in range(errs.shape[1])],
            "solver": m["mpc"]["solver"],
            "orbit_scales": m["orbit"]["scales"],
        }


def load_dataset(path: str | os.PathLike[str], *, orbit: HoverOrbit | None = None, variant: str | None = None,
                 allow_incomplete: bool = True) -> ExpertDataset:
    """Load and validate a data set directory.

    Checks the manifest format, the variant (``variant``) and the orbit (``orbit``: variant,
    frequency, ``X0`` and ``PV`` must match; a mismatch is refused by name), every shard's SHA-256,
    shapes and finiteness. Raises ``ValueError`` naming the problem; nothing on disk is changed.
    """
    out = Path(path)
    man_path = out / "manifest.json"
    if not man_path.exists():
        raise FileNotFoundError(f"no data set in {out} (manifest.json is missing)")
    m = read_manifest(man_path)
    if variant is not None and m["variant"] != variant:
        raise ValueError(f"data set {out} was made with the {m['variant']!r} model variant, not {variant!r}")
    if orbit is not None:
        fp = json.loads(json.dumps(orbit.fingerprint()))
        mine = m["orbit"]
        if fp["variant"] != mine["variant"]:
            raise ValueError(f"data set {out} was made on a {mine['variant']!r}-variant orbit, "
                             f"the given orbit is {fp['variant']!r}")
        if fp["abdomen"] != mine["abdomen"]:
            raise ValueError(f"data set {out} was made on an orbit with abdomen {mine['abdomen']!r}, not {fp['abdomen']!r}")
        for k, label in (("frequency", "flapping frequency"), ("X0", "initial state X0"),
                         ("scales", "perturbation scales (PV)")):
            if not np.allclose(np.asarray(fp[k], float), np.asarray(mine[k], float), rtol=1e-12, atol=0):
                raise ValueError(f"data set {out} was made on a different orbit: its {label} differ from the given orbit's")
    if not allow_incomplete and not m.get("complete", False):
        raise ValueError(f"data set {out} is not complete (resume it with the same arguments)")
    periods = int(m["periods"])
    shards, settings = [], shard_settings(m)
    for name, rec in sorted(m["shards"].items(), key=lambda kv: kv[1]["ic_index"]):
        shards.append(read_shard(out / "shards" / name, periods, rec["sha256"]))
        foreign = shard_mismatch(shards[-1], settings, vouched=True)
        if foreign is not None:
            raise ValueError(f"shard {out / 'shards' / name} does not belong to its manifest: {foreign}")
    # IC order, contiguous prefix only when a target applies (the data set is the first pairs in IC order)
    idx = [int(s["ic_index"]) for s in shards]
    if m.get("target_pairs") is not None:
        prefix = []
        for k, i in enumerate(idx):
            if i != k:
                break
            prefix.append(shards[k])
        use = prefix
    else:
        use = shards
    pairs = _pairs_from_shards(use, m.get("target_pairs"))
    nz = int(m.get("n_zero_pairs", N_ZERO_PAIRS)) if m.get("complete", False) else 0
    n = len(pairs["inputs"])
    X_d0 = np.asarray(m["orbit"]["X0"], float)
    cat = lambda a, z: np.concatenate([a, z])  # noqa: E731
    return ExpertDataset(
        inputs=cat(pairs["inputs"], np.zeros((nz, 12))), targets=cat(pairs["targets"], np.zeros((nz, 60))),
        states=cat(pairs["states"], np.repeat(X_d0[None], nz, 0)),
        status=cat(pairs["status"], np.array(["zero"] * nz, dtype="U64")),
        solve_s=cat(pairs["solve_s"], np.zeros(nz)), ic_index=cat(pairs["ic_index"], -np.ones(nz, int)),
        period=cat(pairs["period"], -np.ones(nz, int)), cost=cat(pairs["cost"], np.zeros(nz)),
        error_start=cat(pairs["error_start"], np.zeros(nz)), error_end=cat(pairs["error_end"], np.zeros(nz)),
        is_zero=np.concatenate([np.zeros(n, bool), np.ones(nz, bool)]), manifest=m,
        run_accepted=np.array([s["accepted"] for s in shards], bool).reshape(len(shards), periods),
        run_solve_s=np.array([s["solve_s"] for s in shards], float).reshape(len(shards), periods),
        run_errors=np.array([s["weighted_errors"] for s in shards], float).reshape(len(shards), periods + 1),
    )


def dataset_info(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The JSON summary of a data set (finished part if it is incomplete)."""
    return load_dataset(path).summary()
