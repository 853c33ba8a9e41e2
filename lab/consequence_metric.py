"""Consequence-weighted fits: the slopes fitted in the metric of what a slope error does one period later
(a departure from the paper, which fits every slope alike; ``docs/learning.md``, "Consequence-weighted fits").

A policy's slope error ``du`` (60,) [rad/s] at the start of a period changes the normalised error at the
period's end by about ``J du``, with ``J = B P`` (12, 60): ``B`` the period map's slope Jacobian at the
orbit (:func:`learn.lead_direction.one_period_sensitivity`, normalised error per rad/s) and ``P`` the zero-sum
projection the evaluator applies to every policy output. On the reference variant's orbit ``J`` has one
dominant direction (singular values 28.6, 3.3, 1.9, 1.0, ...; the same leading direction at the edge of
the evaluation set), so a fit whose error has 0.2-0.7 % of its square along that direction gets ~99 % of
its one-period consequence from it (measured at the run that sets COIL's bound).

The metric ``M = I + beta J^T J``, ``beta = (kappa - 1) / s_1^2`` (``s_1`` the largest singular value of
``J``), weights the leading direction ``kappa`` times a direction without consequence. Fitting the
targets ``T y`` with ``T = M^(1/2)`` minimises ``sum ||T (f - y)||^2 = sum ||f - y||^2 + beta ||J (f - y)||^2``;
the fitted network ``g`` is then folded back, ``f = T^-1 g``, into its own (linear) output layer with the
output scaling of the unweighted targets, so the policy is an ordinary network of the same architecture
and checkpoint format, and its normalised MSE is comparable with a plain fit's. COIL's constraint carries
over: ``g(0) = 0`` if and only if ``f(0) = 0``.
"""
from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from fwuav_drake.orbit import HoverOrbit
from fwuav_drake.slope_policies import N_SLOPES
from fwuav_drake.validation import check_float

from learn.algorithm_base import History, check_demonstrations_orbit, check_rng, check_wrapped_learner
from learn.demonstrations import Demonstrations
from learn.ensemble_net import EnsembleNet
from learn.lead_direction import one_period_sensitivity
from learn.learned_policy import LearnedPolicy
from learn.network import CascadeForwardNet, mapminmax_settings
from learn.trainers import normalised_mse

__all__ = ["ConsequenceMetric", "one_period_sensitivity", "consequence_metric", "fold_output_transform",
           "ConsequenceWeightedLearner", "CONSEQUENCE_ALGORITHMS"]

#: The learners a consequence-weighted fit wraps (the offline fits; DAgger/DART query their policy mid-run).
CONSEQUENCE_ALGORITHMS = ("bc", "coil")


@dataclass(frozen=True)
class ConsequenceMetric:
    """The target transform of a consequence-weighted fit.

    Attributes:
        kappa: weight of the leading consequence direction relative to a direction without one (> 1).
        sensitivity: ``J`` (12, 60) it was made from [1 / (rad/s)].
        transform: ``T = (I + beta J^T J)^(1/2)`` (60, 60), symmetric positive definite.
        orbit: the fingerprint of the orbit ``J`` belongs to (``HoverOrbit.fingerprint()``).
    """

    kappa: float
    sensitivity: np.ndarray
    transform: np.ndarray
    orbit: dict[str, Any]

    @property
    def inverse(self) -> np.ndarray:
        """``T^-1`` (60, 60)."""
        return np.linalg.inv(self.transform)

    @property
    def sha256(self) -> str:
        """Digest of ``T`` (its float64 bytes): names the transform in a checkpoint's hyperparameters."""
        return hashlib.sha256(np.ascontiguousarray(self.transform, dtype=np.float64).tobytes()).hexdigest()

    def weighted_targets(self, targets: np.ndarray) -> np.ndarray:
        """``T y`` for rows ``y`` of ``targets`` (N, 60) [rad/s]."""
        return np.asarray(targets, dtype=float) @ self.transform.T


def consequence_metric(orbit: HoverOrbit, *, kappa: float, steps_per_period: int | None = None) -> ConsequenceMetric:
    """The :class:`ConsequenceMetric` of ``orbit`` with weight ``kappa`` (> 1) on the leading direction."""
    k = check_float(kappa, "kappa (consequence weight)", minimum=1.0, min_exclusive=True)
    J = one_period_sensitivity(orbit, steps_per_period=steps_per_period)
    s1 = float(np.linalg.svd(J, compute_uv=False)[0])
    if not s1 > 0:
        raise ValueError("the one-period sensitivity at the orbit is zero: nothing to weight")
    w, V = np.linalg.eigh(np.eye(N_SLOPES) + (k - 1.0) / s1**2 * (J.T @ J))
    T = (V * np.sqrt(w)) @ V.T
    T = 0.5 * (T + T.T)
    T.setflags(write=False)
    J.setflags(write=False)
    return ConsequenceMetric(kappa=k, sensitivity=J, transform=T, orbit=orbit.fingerprint())


@torch.no_grad()
def fold_output_transform(network: CascadeForwardNet | EnsembleNet, transform_inverse: np.ndarray, *,
                          output_min: torch.Tensor, output_gain: torch.Tensor) -> None:
    """Replace ``network``'s output ``g(e)`` by ``T^-1 g(e)``, in place and exactly (up to rounding),
    with the output scaling ``(output_min, output_gain)`` (60,) (that of the unweighted targets, so
    that the normalised MSE keeps its meaning). The output layer is linear,
    ``g = m + (Wd x + W2 h + b2 + 1) / gain`` elementwise, so with ``A = diag(gain') T^-1 diag(1 / gain)``
    the fold is ``Wd, W2 <- A Wd, A W2`` and ``b2 <- gain' (T^-1 (m + (b2 + 1) / gain) - m') - 1``."""
    Ti = np.asarray(transform_inverse, dtype=float)
    if Ti.shape != (N_SLOPES, N_SLOPES) or not np.all(np.isfinite(Ti)):
        raise ValueError(f"the inverse transform must be a finite ({N_SLOPES}, {N_SLOPES}) matrix, got shape {Ti.shape}")
    m2, g2 = torch.as_tensor(output_min, dtype=torch.float64), torch.as_tensor(output_gain, dtype=torch.float64)
    if m2.shape != (N_SLOPES,) or g2.shape != (N_SLOPES,) or not bool(torch.all(torch.isfinite(m2))) or not bool(torch.all(g2 > 0)):
        raise ValueError(f"the output scaling must be {N_SLOPES} finite minima and {N_SLOPES} positive gains")
    nets = list(network.members) if isinstance(network, EnsembleNet) else [network]
    for net in nets:
        t = torch.as_tensor(Ti, dtype=net.W2.dtype)
        A = g2[:, None] * t / net.output_gain[None, :]
        net.b2.copy_(g2 * (t @ (net.output_min + (net.b2 + 1.0) / net.output_gain) - m2) - 1.0)
        net.Wd.copy_(A @ net.Wd)
        net.W2.copy_(A @ net.W2)
        net.output_gain.copy_(g2)
        net.output_min.copy_(m2)


class ConsequenceWeightedLearner:
    """BC or COIL fitted in the consequence metric: trains ``learner`` on ``T y``, then folds ``T^-1``
    into the policy's network. Wrap it in :class:`learn.ensemble.EnsembleLearner` for an ensemble
    (each member is fitted and folded alone).

    Args:
        learner: a ``learn.algorithms.BC`` or ``COIL`` learner (its settings are the fit's).
        metric: the :class:`ConsequenceMetric` (:func:`consequence_metric` of the data's orbit).
    """

    def __init__(self, *, learner: Any, metric: ConsequenceMetric) -> None:
        check_wrapped_learner(learner, CONSEQUENCE_ALGORITHMS, "a consequence-weighted fit wraps")
        if not isinstance(metric, ConsequenceMetric):
            raise TypeError(f"metric must be a ConsequenceMetric, got {type(metric).__name__}")
        self.learner, self.metric = learner, metric
        self.name = learner.name

    def hyperparameters(self) -> dict[str, Any]:
        return {**self.learner.hyperparameters(),
                "consequence_metric": {"kappa": self.metric.kappa, "transform_sha256": self.metric.sha256}}

    def train(self, demonstrations: Demonstrations, *, rng: np.random.Generator,
              progress: bool = True) -> tuple[LearnedPolicy, History]:
        """``(policy, history)``: the folded policy, and the learner's history (its records in the
        weighted units) followed by one record of the folded policy on the original targets."""
        rng = check_rng(rng)
        check_demonstrations_orbit(demonstrations, self.metric.orbit, "the consequence metric")
        t0 = time.perf_counter()
        weighted = replace(demonstrations, targets=self.metric.weighted_targets(demonstrations.targets))
        policy, history = self.learner.train(weighted, rng=rng, progress=progress)
        lo, gain = mapminmax_settings(torch.as_tensor(np.array(demonstrations.targets, dtype=float)))  # unweighted
        fold_output_transform(policy.network, self.metric.inverse, output_min=lo, output_gain=gain)
        policy.hyperparameters = self.hyperparameters()
        policy.dataset_fingerprint = demonstrations.fingerprint
        record = {"stage": "consequence fold", "n_pairs": len(demonstrations),
                  "train_mse": normalised_mse(policy.network, demonstrations.inputs, demonstrations.targets),
                  "f0_norm": policy.f0_norm()}
        totals = {**history.totals, "wall_s": time.perf_counter() - t0}
        history = History(history.algorithm, (*history.records, record), totals)
        policy.history = history.to_dict()
        return policy, history
