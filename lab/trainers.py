"""The first-order trainer (Adam or L-BFGS), measured against the ``trainbr``-equivalent
:class:`learn.trainers.BayesianLMTrainer` and not adopted (``lab/NOTES.md``, "Trainers").

:class:`FirstOrderTrainer`: Adam (mini-batch, decoupled weight decay) or L-BFGS on the same
'standard'-normalised MSE plus ``weight_decay ||theta||^2``; like every trainer it re-initialises
the weights from its ``rng``, draws a fresh 80/10/10 random split and is deterministic given ``rng``.
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from learn.trainers import DEFAULT_THREADS, TrainingReport, _subset_mse, _Trainer

__all__ = ["FirstOrderTrainer"]


class FirstOrderTrainer(_Trainer):
    """Adam (mini-batches, decoupled weight decay) or L-BFGS (full batch, L2 penalty) on the
    'standard'-normalised MSE of the training subset.

    Args:
        optimizer: ``"adam"`` or ``"lbfgs"``.
        epochs: passes over the training subset (L-BFGS: one ``step`` of ``lbfgs_iterations``).
        lr: learning rate. weight_decay: decay coefficient. batch_size: Adam mini-batch size.
    """

    def __init__(self, *, optimizer: str = "adam", epochs: int = 200, lr: float = 1e-2, weight_decay: float = 1e-5,
                 batch_size: int = 64, lbfgs_iterations: int = 20, split: tuple[float, float, float] = (0.8, 0.1, 0.1),
                 threads: int | None = DEFAULT_THREADS) -> None:
        if optimizer not in ("adam", "lbfgs"):
            raise ValueError(f"optimizer must be 'adam' or 'lbfgs', got {optimizer!r}")
        if epochs < 0 or lr <= 0 or weight_decay < 0 or batch_size < 1:
            raise ValueError("need epochs >= 0, lr > 0, weight_decay >= 0, batch_size >= 1")
        self.optimizer, self.epochs, self.lr, self.weight_decay = optimizer, int(epochs), float(lr), float(weight_decay)
        self.batch_size, self.lbfgs_iterations, self.split = int(batch_size), int(lbfgs_iterations), tuple(split)
        self.name = optimizer
        self.threads = threads

    def hyperparameters(self) -> dict[str, Any]:
        return {"trainer": self.name, "epochs": self.epochs, "lr": self.lr, "weight_decay": self.weight_decay,
                "batch_size": self.batch_size, "lbfgs_iterations": self.lbfgs_iterations, "split": list(self.split)}

    def _fit(self, network, inputs, targets, *, rng, initialise, callback) -> TrainingReport:
        t_start = time.perf_counter()
        x, t, gen, (tr, va, te), xt_all, tt_all = self._start(network, inputs, targets, rng=rng, initialise=initialise)
        xt, tt = xt_all[tr], tt_all[tr]
        params = list(network.parameters())
        records = []
        if self.optimizer == "adam":
            opt = torch.optim.AdamW(params, lr=self.lr, weight_decay=self.weight_decay)
            for epoch in range(1, self.epochs + 1):
                perm = torch.randperm(xt.shape[0], generator=gen)
                for i in range(0, xt.shape[0], self.batch_size):
                    b = perm[i:i + self.batch_size]
                    opt.zero_grad()
                    loss = torch.mean((network.forward_internal(xt[b]) - tt[b]) ** 2)
                    loss.backward()
                    opt.step()
                rec = {"epoch": epoch, "mse": _subset_mse(network, xt, tt, np.arange(xt.shape[0]))}
                records.append(rec)
                if callback is not None:
                    callback(epoch, rec)
        else:
            opt = torch.optim.LBFGS(params, lr=self.lr, max_iter=self.lbfgs_iterations, line_search_fn="strong_wolfe")

            def closure():
                opt.zero_grad()
                loss = torch.mean((network.forward_internal(xt) - tt) ** 2)
                loss = loss + self.weight_decay * sum(torch.sum(p * p) for p in params)
                loss.backward()
                return loss

            for epoch in range(1, self.epochs + 1):
                opt.step(closure)
                rec = {"epoch": epoch, "mse": _subset_mse(network, xt, tt, np.arange(xt.shape[0]))}
                records.append(rec)
                if callback is not None:
                    callback(epoch, rec)
        for p in params:
            p.grad = None
        return TrainingReport(
            trainer=self.name, epochs=self.epochs, stop_reason="epochs",
            train_mse=_subset_mse(network, xt_all, tt_all, tr), val_mse=_subset_mse(network, xt_all, tt_all, va),
            test_mse=_subset_mse(network, xt_all, tt_all, te), wall_s=time.perf_counter() - t_start,
            per_epoch=tuple(records),
        )  # fmt: skip
