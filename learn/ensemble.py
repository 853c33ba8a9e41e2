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
* :class:`EnsembleLearner`: BC or COIL: trains ``members`` copies of the learner on the same
  demonstrations, member ``i`` with its own generator spawned from the caller's ``rng``. DAgger or
  DART: runs the algorithm as the paper does (one network in the loop, the same labels as without
  an ensemble, so its progress directory is shared with a plain run), then fits ``members`` BC
  networks of its size and trainer on the aggregated data, each with a spawned generator.
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from .algorithm_base import History, check_rng
from .coil import constraint_value
from .demonstrations import Demonstrations
from .ensemble_net import EnsembleNet, check_members
from .learned_policy import LearnedPolicy
from .trainers import normalised_mse

__all__ = ["EnsembleNet", "EnsembleLearner", "ENSEMBLE_ALGORITHMS", "check_members"]

#: The learners an ensemble is made of (DAgger and DART: their aggregated data's fits).
ENSEMBLE_ALGORITHMS = ("bc", "coil", "dagger", "dart")
INTERACTIVE = ("dagger", "dart")


class EnsembleLearner:
    """Train ``members`` independent copies of ``learner`` (``learn.algorithms.BC`` or ``COIL``)
    and fly their mean.

    Member ``i`` trains with the ``i``-th generator of ``rng.spawn(members)``, so one seed gives one
    ensemble, and its members differ only by their generators (weights, data split). DAgger and
    DART first run with ``rng`` itself, exactly as without an ensemble (see the module docstring).

    Args:
        learner: the member learner (its settings are every member's), or the DAgger/DART run.
        members: how many (>= 2).
        member_hidden: DAgger/DART: the members' hidden units (None: the run's own).
    """

    def __init__(self, *, learner: Any, members: int, member_hidden: int | None = None) -> None:
        if getattr(learner, "name", None) not in ENSEMBLE_ALGORITHMS:
            raise ValueError(f"an ensemble is made of {' or '.join(ENSEMBLE_ALGORITHMS)} learners, "
                             f"got {getattr(learner, 'name', type(learner).__name__)!r}")
        self.learner = learner
        self.members = check_members(members)
        self.name = learner.name
        if member_hidden is not None and (self.name not in INTERACTIVE or isinstance(member_hidden, bool)
                                          or not isinstance(member_hidden, int) or member_hidden < 1):
            raise ValueError(f"member_hidden is a positive size for DAgger/DART members (BC/COIL members take the "
                             f"learner's), got {member_hidden!r} for {self.name}")
        self.member_hidden = member_hidden

    def hyperparameters(self) -> dict[str, Any]:
        out = {**self.learner.hyperparameters(), "ensemble_members": self.members}
        if self.member_hidden is not None:
            out["member_hidden"] = self.member_hidden
        return out

    def progress_identity(self, demonstrations: Demonstrations) -> dict[str, Any]:
        """DAgger/DART: the identity of the run's progress folder (its learner's, which writes it)."""
        return self.learner.progress_identity(demonstrations)

    def train(self, demonstrations: Demonstrations, *, rng: np.random.Generator, progress: bool = True,
              checkpoint_dir: Any = None) -> tuple[LearnedPolicy, History]:
        """``(policy, history)``: the ensemble policy and one history whose records are the
        members' final records (``member`` numbered from 0) and whose totals sum theirs (DAgger/DART:
        the run's records first, then the members'). ``checkpoint_dir`` is DAgger's/DART's progress
        directory (required for them: the members are fitted on the aggregated data it holds)."""
        rng = check_rng(rng)
        t0 = time.perf_counter()
        policies, records, member_totals = [], [], []
        member_learner, data = self.learner, demonstrations
        if self.name in INTERACTIVE:
            if checkpoint_dir is None:
                raise ValueError(f"an ensemble {self.name} needs the run's checkpoint_dir (its aggregated data)")
            from .algorithms import BC
            from .learning_progress import aggregated_demonstrations

            _, run_history = self.learner.train(demonstrations, rng=rng, progress=progress, checkpoint_dir=checkpoint_dir)
            records.extend({**r, "member": "run"} for r in run_history.records)
            member_totals.append(run_history.totals)
            data = aggregated_demonstrations(checkpoint_dir)
            member_learner = BC(hidden=self.member_hidden or self.learner.hidden, trainer=self.learner.trainer,
                                input_pca=self.learner.input_pca)
        elif checkpoint_dir is not None:
            raise ValueError(f"{self.name} has no progress directory (checkpoint_dir is for dagger/dart)")
        for i, member_rng in enumerate(rng.spawn(self.members)):
            policy, history = member_learner.train(data, rng=member_rng, progress=progress)
            policies.append(policy)
            records.append({**history.final, "member": i})
            member_totals.append(history.totals)
        ensemble = EnsembleNet([p.network for p in policies])
        summary = {"n_pairs": len(data), "f0_norm": float(torch.linalg.norm(constraint_value(ensemble))),
                   "member": "mean", "train_mse": normalised_mse(ensemble, data.inputs, data.targets)}
        keys = sorted({k for t in member_totals for k in t if k.startswith("wall_") and k != "wall_s"})
        totals = {k: float(sum(t.get(k, 0.0) for t in member_totals)) for k in keys}
        totals["wall_s"] = time.perf_counter() - t0
        history = History(self.name, (*records, summary), totals)
        first = policies[0]
        return LearnedPolicy(ensemble, scales=first.scales, variant=first.variant, orbit=first.orbit,
                             algorithm=self.name, hyperparameters=self.hyperparameters(),
                             dataset_fingerprint=data.fingerprint, history=history.to_dict(),
                             controller_state=first.controller_state), history

