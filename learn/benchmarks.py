"""Benchmarks of the learning stack (``fwuav bench coil``): one JSON object each.

``bench_coil``: BC and COIL (paper settings: H = 36, ``trainbr`` 25 epochs, 5 iterations) on the
committed expert data set ``data/expert/<variant>/`` when it is complete, else on a synthetic set of
the paper's size (1287 expert + 300 zero pairs, :func:`learn.demonstrations.synthetic_demonstrations`).
Reports wall times (COIL total and per stage; BC in the same run as the baseline), ``||f(0)||``
and the training MSE of both, and the Levenberg-Marquardt cost per epoch.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from .algorithms import BC, COIL
from .demonstrations import Demonstrations, synthetic_demonstrations
from .trainers import BayesianLMTrainer

REPO = Path(__file__).resolve().parents[1]


def _data(variant: str) -> tuple[Demonstrations, str]:
    from .demonstrations import load_training_set

    d = REPO / "data" / "expert" / variant
    if (d / "manifest.json").exists():
        demos = load_training_set(d)
        if demos.metadata.get("expert_dataset", {}).get("complete"):
            return demos, str(d.relative_to(REPO))
    return synthetic_demonstrations(np.random.default_rng(0)), "synthetic (1287 + 300 pairs; no complete committed expert set)"


def bench_coil(args: argparse.Namespace) -> dict[str, Any]:
    quick = bool(getattr(args, "quick", False))
    demos, source = _data(getattr(args, "variant", None) or "consistent")
    epochs, iterations = (10, 2) if quick else (25, 5)
    trainer = BayesianLMTrainer(epochs=epochs)
    t = time.perf_counter()
    _, bc = BC(trainer=trainer).train(demos, rng=np.random.default_rng(0), progress=False)
    bc_wall = time.perf_counter() - t
    t = time.perf_counter()
    _, coil = COIL(trainer=trainer, iterations=iterations).train(demos, rng=np.random.default_rng(0), progress=False)
    coil_wall = time.perf_counter() - t
    return {
        "benchmark": "coil", "data": source, "n_pairs": len(demos), "epochs": epochs, "iterations": iterations,
        "bc": {"wall_s": bc_wall, "train_mse": bc.final["train_mse"], "f0_norm": bc.final["f0_norm"]},
        "coil": {"wall_s": coil_wall, "train_mse": coil.final["train_mse"], "f0_norm": coil.final["f0_norm"],
                 "wall_train_s": coil.totals.get("wall_train_s"), "wall_fisher_s": coil.totals.get("wall_fisher_s"),
                 "wall_projection_s": coil.totals.get("wall_projection_s"),
                 "projected_f0_norm_max": max(r["f0_norm_projected"] for r in coil.records[1:])},
        "coil_over_bc_wall": coil_wall / bc_wall,
        "lm_epoch_s": bc_wall / epochs,
        "budget_s": 120.0,
    }
