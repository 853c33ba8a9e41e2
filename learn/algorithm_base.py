"""What every imitation-learning algorithm of :mod:`learn.algorithms` shares: the per-iteration
:class:`History`, the network set-up, records and resulting policy (:class:`LearnerBase`), the
check of the explicit ``rng``, and the checks the learner wrappers (consequence metric,
lead-direction head) share."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from .coil import constraint_value
from .demonstrations import Demonstrations
from .learned_policy import LearnedPolicy
from .network import Architecture, CascadeForwardNet
from .trainers import BayesianLMTrainer, normalised_mse

__all__ = ["History", "LearnerBase", "check_rng", "check_wrapped_learner", "check_recorded_orbit",
           "check_demonstrations_orbit"]


@dataclass(frozen=True)
class History:
    """Per-iteration records of one algorithm run (JSON-ready)."""

    algorithm: str
    records: tuple[dict[str, Any], ...]
    totals: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"algorithm": self.algorithm, "records": list(self.records), "totals": dict(self.totals)}

    @property
    def final(self) -> dict[str, Any]:
        return self.records[-1]


def check_rng(rng: Any) -> np.random.Generator:
    """``rng`` itself, or a ``TypeError`` naming what was given instead of a ``numpy.random.Generator``."""
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator (e.g. numpy.random.default_rng(seed)), got {type(rng).__name__}")
    return rng


def check_wrapped_learner(learner: Any, allowed: tuple[str, ...], wrapper: str) -> None:
    """Refuse (one line) a learner a wrapper cannot take: ``wrapper`` says what it does with one of
    ``allowed`` (``"a consequence-weighted fit wraps"``)."""
    if getattr(learner, "name", None) not in allowed or not callable(getattr(learner, "train", None)):
        raise ValueError(f"{wrapper} {' or '.join(allowed)}, got {getattr(learner, 'name', type(learner).__name__)!r}")


def check_recorded_orbit(stored: dict[str, Any] | None, orbit: dict[str, Any], *, what: str, than: str) -> None:
    """Refuse (one line) an artefact whose ``stored`` orbit fingerprint is not ``orbit``, the one
    ``what`` belongs to: "``what`` belongs to another orbit than ``than``"; one that records none passes."""
    from fwuav_drake.orbit import describe_orbit_mismatch

    mismatch = None if stored is None else describe_orbit_mismatch(stored, orbit)
    if mismatch is not None:
        raise ValueError(f"{what} belongs to another orbit than {than}: {mismatch}")


def check_demonstrations_orbit(demonstrations: Any, orbit: dict[str, Any], what: str) -> None:
    """Refuse (one line) demonstrations that record another orbit than ``orbit`` (a fingerprint) of
    ``what`` (``"the consequence metric"``); demonstrations that record none pass."""
    check_recorded_orbit(demonstrations.metadata.get("orbit"), orbit, what=what, than="the demonstrations")


class LearnerBase:
    name = "base"

    def __init__(self, *, hidden: int, trainer: Any, input_pca: bool) -> None:
        if int(hidden) < 1:
            raise ValueError(f"hidden size must be >= 1, got {hidden}")
        self.hidden = int(hidden)
        self.trainer = BayesianLMTrainer() if trainer is None else trainer
        self.input_pca = bool(input_pca)

    def _network(self, demos: Demonstrations) -> CascadeForwardNet:
        net = CascadeForwardNet(Architecture(hidden=self.hidden, input_pca=self.input_pca, n_inputs=demos.n_inputs))
        return net.configure(demos.inputs, demos.targets)  # frozen from the initial data set

    def hyperparameters(self) -> dict[str, Any]:
        return {"algorithm": self.name, "hidden": self.hidden, "input_pca": self.input_pca,
                "trainer": self.trainer.hyperparameters()}

    def _record(self, net: CascadeForwardNet, demos: Demonstrations, **kw: Any) -> dict[str, Any]:
        rec = {"n_pairs": len(demos), "train_mse": normalised_mse(net, demos.inputs, demos.targets),
               "f0_norm": float(torch.linalg.norm(constraint_value(net)))}
        rec.update(kw)
        return rec

    def _policy(self, net: CascadeForwardNet, demos: Demonstrations, history: History) -> LearnedPolicy:
        meta = demos.metadata
        if meta.get("envelope") is not None:  # a conditioned set: the policy takes the flight condition too
            from .conditioned_policy import ConditionedPolicy
            from .flight_condition import FlightEnvelope

            return ConditionedPolicy(net, envelope=FlightEnvelope.from_dict(meta["envelope"]), algorithm=self.name,
                                     hyperparameters=self.hyperparameters(), dataset_fingerprint=demos.fingerprint,
                                     history=history.to_dict())
        return LearnedPolicy(net, scales=meta.get("scales"), variant=meta.get("variant"), orbit=meta.get("orbit"),
                      algorithm=self.name, hyperparameters=self.hyperparameters(),
                      dataset_fingerprint=demos.fingerprint, history=history.to_dict(),
                      controller_state=demos.controller_state)

    @staticmethod
    def _totals(records: list[dict[str, Any]], t0: float, earlier_s: float = 0.0) -> dict[str, float]:
        """Phase times summed over the records, and ``wall_s``: this process's wall time since ``t0``
        plus ``earlier_s``, the finished iterations of earlier processes (a resumed run)."""
        keys = sorted({k for r in records for k in r if k.startswith("wall_")})
        out = {k: float(sum(r.get(k, 0.0) for r in records)) for k in keys}
        out["wall_s"] = earlier_s + time.perf_counter() - t0
        return out
