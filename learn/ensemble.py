"""Ensembles of learned policies: the mean of several independently trained networks (a departure
from the paper, which flies one network; ``docs/learning.md``, "Ensembles").

Why: on the reference variant the closed-loop period map of a single fit near the orbit contracts
or not depending on the trainer's seed (the expert's labels near the orbit are a non-smooth
function of the error, so each fit's local gain is its own guess); the mean of several fits
averages those guesses out (measured in ``docs/learning.md``). The mean of networks with
``f(0) = 0`` (COIL) keeps ``f(0) = 0``.

* :class:`~learn.ensemble_net.EnsembleNet`: a ``torch`` module holding the member :class:`~learn.network.CascadeForwardNet`
  networks (same architecture) whose output is the mean of theirs; a
  :class:`~learn.learned_policy.LearnedPolicy` takes it in place of a single network, so every
  consumer (the evaluators, the Drake ``PeriodicPolicyController``, checkpoints) flies it unchanged.
* :class:`EnsembleLearner`: trains ``members`` copies of a learner (BC or COIL) on the same
  demonstrations, member ``i`` with its own generator spawned from the caller's ``rng``.
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from .algorithm_base import History, check_rng
from .demonstrations import Demonstrations
from .ensemble_net import EnsembleNet, check_members
from .learned_policy import LearnedPolicy

__all__ = ["EnsembleNet", "EnsembleLearner", "ENSEMBLE_ALGORITHMS", "check_members"]

#: The learners an ensemble is made of: those that train on a fixed data set. DAgger and DART
#: aggregate labels with one network in the loop (the paper's), so they are not ensembled here.
ENSEMBLE_ALGORITHMS = ("bc", "coil")


class EnsembleLearner:
    """Train ``members`` independent copies of ``learner`` (``learn.algorithms.BC`` or ``COIL``)
    and fly their mean.

    Member ``i`` trains with the ``i``-th generator of ``rng.spawn(members)``, so one seed gives one
    ensemble, and its members differ only by their generators (weights, data split).

    Args:
        learner: the member learner (its settings are every member's).
        members: how many (>= 2).
    """

    def __init__(self, *, learner: Any, members: int) -> None:
        if getattr(learner, "name", None) not in ENSEMBLE_ALGORITHMS:
            raise ValueError(f"an ensemble is made of {' or '.join(ENSEMBLE_ALGORITHMS)} learners, "
                             f"got {getattr(learner, 'name', type(learner).__name__)!r}")
        self.learner = learner
        self.members = check_members(members)
        self.name = learner.name

    def hyperparameters(self) -> dict[str, Any]:
        return {**self.learner.hyperparameters(), "ensemble_members": self.members}

    def train(self, demonstrations: Demonstrations, *, rng: np.random.Generator,
              progress: bool = True) -> tuple[LearnedPolicy, History]:
        """``(policy, history)``: the ensemble policy and one history whose records are the
        members' final records (``member`` numbered from 0) and whose totals sum theirs."""
        rng = check_rng(rng)
        t0 = time.perf_counter()
        policies, records, member_totals = [], [], []
        for i, member_rng in enumerate(rng.spawn(self.members)):
            policy, history = self.learner.train(demonstrations, rng=member_rng, progress=progress)
            policies.append(policy)
            records.append({**history.final, "member": i})
            member_totals.append(history.totals)
        nets = [p.network for p in policies]
        ensemble = EnsembleNet(nets)
        with torch.no_grad():
            f0 = float(torch.linalg.norm(ensemble(torch.zeros(1, ensemble.architecture.n_inputs, dtype=torch.float64))))
        summary = {"n_pairs": len(demonstrations), "f0_norm": f0, "member": "mean",
                   "train_mse": _ensemble_mse(ensemble, demonstrations)}
        keys = sorted({k for t in member_totals for k in t if k.startswith("wall_") and k != "wall_s"})
        totals = {k: float(sum(t.get(k, 0.0) for t in member_totals)) for k in keys}
        totals["wall_s"] = time.perf_counter() - t0
        history = History(self.name, (*records, summary), totals)
        first = policies[0]
        return LearnedPolicy(ensemble, scales=first.scales, variant=first.variant, orbit=first.orbit,
                             algorithm=self.name, hyperparameters=self.hyperparameters(),
                             dataset_fingerprint=first.dataset_fingerprint, history=history.to_dict(),
                             error_integral=first.error_integral), history


def _ensemble_mse(ensemble: EnsembleNet, demos: Demonstrations) -> float:
    """:func:`learn.trainers.normalised_mse` of the ensemble's mean output (the members share the
    data set, hence the output scaling)."""
    with torch.no_grad():
        x = torch.as_tensor(np.array(demos.inputs, dtype=float))
        y = torch.as_tensor(np.array(demos.targets, dtype=float))
        err = (ensemble(x) - y) * ensemble.members[0].output_gain
    return float((err ** 2).mean())
