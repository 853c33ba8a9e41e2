"""Reading an expert data set (``expert/mpc_dataset.py`` writes it): the pair rule, the loaded
:class:`ExpertDataset` and its summary.

Pairs (``decisions.md``): for each period of each run, (normalised 12-dim error at the period
start, the 60 slopes applied in it), kept only if the solve was accepted and the weighted error
fell over the period; then ``n_zero`` zero pairs (once the set is complete). With
``target_pairs`` the expert pairs are the first ``target_pairs`` in IC order.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fwuav_drake.orbit import HoverOrbit, describe_orbit_mismatch

from .dataset_files import read_manifest, read_shard, shard_mismatch, shard_settings

__all__ = ["ExpertDataset", "load_dataset", "dataset_info", "pairs_from_shards", "count_expert_pairs",
           "N_ZERO_PAIRS"]

#: Zero pairs of a complete data set unless its manifest says otherwise (the paper's 300).
N_ZERO_PAIRS = 300


# -------------------------------------------------------------------------------- pairs ------
def pairs_from_shards(shards: list[dict[str, np.ndarray]], target: int | None) -> dict[str, np.ndarray]:
    """The expert pairs of ``shards`` (in the given order; the first ``target`` when given) as
    arrays of per-pair fields (``inputs`` (n,12), ``targets`` (n,60), ``states`` (n,18), ...)."""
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


def count_expert_pairs(sh: dict[str, np.ndarray]) -> int:
    """Expert pairs of one shard: its periods with an accepted solve whose weighted error fell."""
    we = sh["weighted_errors"]
    return int(sum(1 for P in range(len(sh["accepted"])) if sh["accepted"][P] and np.isfinite(we[P + 1])
                   and we[P + 1] < we[P]))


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
        run_ic_index, run_normalised_errors: per finished run, its initial condition (n_runs,)
            and its normalised errors at the period boundaries (n_runs, P+1, 12): what a
            quantity accumulated along the run (an error integral) is computed from.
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
    run_ic_index: np.ndarray
    run_normalised_errors: np.ndarray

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
        mismatch = describe_orbit_mismatch(mine, fp)
        if mismatch is not None:
            raise ValueError(f"data set {out} was made on a different orbit: {mismatch}")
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
    pairs = pairs_from_shards(use, m.get("target_pairs"))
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
        run_ic_index=np.array(idx, int),
        run_normalised_errors=np.array([s["normalised_errors"] for s in shards], float).reshape(len(shards), periods + 1, 12),
    )


def dataset_info(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The JSON summary of a data set (finished part if it is incomplete)."""
    return load_dataset(path).summary()
