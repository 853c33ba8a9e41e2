"""A dedicated network for the leading consequence direction (a departure from the paper, which fits
every slope alike; ``docs/learning.md``, "A dedicated network for the leading consequence direction").

A slope error ``du`` (60,) [rad/s] at the start of a period moves the normalised error at the period's
end by about ``J du`` (:func:`one_period_sensitivity`, ``J = B P``). On the
reference variant's orbit ``J`` has one dominant direction: its leading right singular vector ``v``
(singular values about 29, 3.3, 1.9, ...), so an error along ``v`` costs about nine times one along any
other direction, and a fit of all 60 slopes does not give that one direction the accuracy it needs
(measured: the run that set COIL's bound rose through its error along ``v``).

This learner keeps the method's own fit ``f_main`` for every direction but ``v`` and fits a second
network ``g`` (the same learner and settings) to the targets' component along ``v``, ``y v v^T``;
the policy flies

    f(e) = (I - v v^T) f_main(e) + v v^T g(e).

:func:`merge_lead_direction_head` writes that sum exactly (to rounding) as one cascade network of
``H_main + H_head`` hidden units (member by member for ensembles), with ``f_main``'s input and output
scalings, so the policy is an ordinary checkpoint that every consumer flies unchanged. COIL's
constraint carries over: ``f_main(0) = g(0) = 0`` gives ``f(0) = 0``.
"""
from __future__ import annotations

import copy
import hashlib
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from fwuav_drake.orbit import HoverOrbit
from fwuav_drake.slope_policies import N_SLOPES, project_zero_sum

from .algorithm_base import History, check_demonstrations_orbit, check_recorded_orbit, check_rng, check_wrapped_learner
from .demonstrations import Demonstrations
from .ensemble_net import EnsembleNet
from .experts import period_map_jacobians
from .learned_policy import LearnedPolicy
from .network import Architecture, CascadeForwardNet
from .trainers import normalised_mse

__all__ = ["one_period_sensitivity", "LeadDirection", "leading_consequence_direction", "lead_direction_targets", "merge_lead_direction_head",
           "LeadDirectionHeadLearner", "LEAD_HEAD_ALGORITHMS"]

#: The learners whose fit a lead-direction head completes (the offline fits, also as ensembles).
LEAD_HEAD_ALGORITHMS = ("bc", "coil")


def one_period_sensitivity(orbit: HoverOrbit, *, steps_per_period: int | None = None) -> np.ndarray:
    """``J = B P`` (12, 60): the normalised error one period later per rad/s of the slopes at the orbit,
    on the zero-sum subspace (``P``: :func:`~fwuav_drake.slope_policies.project_zero_sum`); refused in
    one line when the period map's slope Jacobian is not finite."""
    _, B = period_map_jacobians(orbit, steps_per_period=steps_per_period)
    if not np.all(np.isfinite(B)):
        raise ValueError("the one-period sensitivity at the orbit is not finite")
    return B @ project_zero_sum(np.eye(N_SLOPES))


@dataclass(frozen=True)
class LeadDirection:
    """The leading consequence direction of an orbit.

    Attributes:
        direction: ``v`` (60,), unit, the leading right singular vector of ``J`` [dimensionless; a
            direction of the 60 slopes], signed so that its largest-magnitude entry is positive.
        singular_values: ``J``'s singular values, decreasing [normalised error per rad/s].
        orbit: the fingerprint of the orbit it belongs to (``HoverOrbit.fingerprint()``).
    """

    direction: np.ndarray
    singular_values: np.ndarray
    orbit: dict[str, Any]

    @property
    def projector(self) -> np.ndarray:
        """``v v^T`` (60, 60)."""
        return np.outer(self.direction, self.direction)

    @property
    def sha256(self) -> str:
        """Digest of ``v`` (its float64 bytes): names the direction in a checkpoint's hyperparameters."""
        return hashlib.sha256(np.ascontiguousarray(self.direction, dtype=np.float64).tobytes()).hexdigest()

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (kept in the policy's hyperparameters)."""
        return {"direction_sha256": self.sha256, "singular_values": [float(s) for s in self.singular_values[:3]]}


def leading_consequence_direction(orbit: HoverOrbit, *, steps_per_period: int | None = None) -> LeadDirection:
    """The :class:`LeadDirection` of ``orbit`` (its one-period sensitivity ``J`` at the orbit)."""
    _, s, vh = np.linalg.svd(one_period_sensitivity(orbit, steps_per_period=steps_per_period))
    if not s[0] > 0:
        raise ValueError("the one-period sensitivity at the orbit is zero: it has no leading direction")
    v = vh[0] * np.sign(vh[0][np.argmax(np.abs(vh[0]))])
    v.setflags(write=False)
    s.setflags(write=False)
    return LeadDirection(direction=v, singular_values=s, orbit=orbit.fingerprint())


def lead_direction_targets(demonstrations: Demonstrations, lead: LeadDirection) -> Demonstrations:
    """The demonstrations with their targets' component along ``v``, ``y v v^T`` [rad/s] (what the head fits)."""
    return replace(demonstrations, targets=np.asarray(demonstrations.targets, dtype=float) @ lead.projector,
                   metadata={**demonstrations.metadata, "targets": "component along the leading consequence direction"})


@torch.no_grad()
def _merge_networks(main: CascadeForwardNet, head: CascadeForwardNet, projector: torch.Tensor) -> CascadeForwardNet:
    """One cascade network for ``(I - P) main + P head`` (``P = v v^T``), with ``main``'s scalings.

    Both outputs are ``m + (Wd x + W2 h + b2 + 1) / gain`` elementwise on one ``x`` (the same input
    scaling), so with ``A = diag(g_a) (I - P) diag(1 / g_a)`` and ``B = diag(g_a) P diag(1 / g_b)``
    the merged net stacks the hidden layers and has ``Wd = A Wd_a + B Wd_b``, ``W2 = [A W2_a, B W2_b]``
    and ``b2 = g_a ((I - P)(m_a + (b2_a + 1) / g_a) + P (m_b + (b2_b + 1) / g_b) - m_a) - 1``."""
    for buf in ("input_min", "input_gain", "input_rotation"):
        if not torch.equal(getattr(main, buf), getattr(head, buf)):
            raise ValueError(f"the head's input scaling ({buf}) differs from the main network's: fit both on the same inputs")
    if main.architecture.leaky_slope != head.architecture.leaky_slope or main.architecture.n_inputs != head.architecture.n_inputs:
        raise ValueError("the head and the main network differ in their activation or inputs")
    arch = Architecture(hidden=main.hidden + head.hidden, n_inputs=main.architecture.n_inputs, n_outputs=N_SLOPES,
                        leaky_slope=main.architecture.leaky_slope, input_pca=main.architecture.input_pca)
    out = CascadeForwardNet(arch)
    for buf in ("input_min", "input_gain", "input_rotation", "output_min", "output_gain", "configured"):
        getattr(out, buf).copy_(getattr(main, buf))
    I = torch.eye(N_SLOPES, dtype=torch.float64)
    ga, gb, ma, mb = main.output_gain, head.output_gain, main.output_min, head.output_min
    A = ga[:, None] * (I - projector) / ga[None, :]
    B = ga[:, None] * projector / gb[None, :]
    out.W1.copy_(torch.cat([main.W1, head.W1]))
    out.b1.copy_(torch.cat([main.b1, head.b1]))
    out.Wd.copy_(A @ main.Wd + B @ head.Wd)
    out.W2.copy_(torch.cat([A @ main.W2, B @ head.W2], 1))
    out.b2.copy_(ga * ((I - projector) @ (ma + (main.b2 + 1.0) / ga) + projector @ (mb + (head.b2 + 1.0) / gb) - ma) - 1.0)
    return out


def merge_lead_direction_head(main: LearnedPolicy, head: LearnedPolicy, lead: LeadDirection) -> LearnedPolicy:
    """The policy ``(I - v v^T) main + v v^T head`` as one network (see the module docstring): the
    main policy's metadata, its hyperparameters plus ``lead_direction_head`` (the direction's
    digest and the head's settings). Ensembles merge member by member (equal member counts)."""
    for p, what in ((main, "main"), (head, "head")):
        if not isinstance(p, LearnedPolicy):
            raise TypeError(f"the {what} policy must be a LearnedPolicy, got {type(p).__name__}")
        if p.controller_state is not None:
            raise ValueError(f"the {what} policy has a controller state; a lead-direction head takes state feedback only")
    if main.variant != head.variant:
        raise ValueError(f"the head was trained for the {head.variant!r} variant, the main policy for {main.variant!r}")
    for p, what in ((main, "main policy"), (head, "head")):
        check_recorded_orbit(p.orbit, lead.orbit, what="the leading direction", than=f"the {what}")
    if (main.scales is None) != (head.scales is None) or (main.scales is not None and not np.array_equal(main.scales, head.scales)):
        raise ValueError("the head and the main policy have different perturbation scales")
    if main.ensemble_members != head.ensemble_members:
        raise ValueError(f"the main policy has {main.ensemble_members} networks, the head {head.ensemble_members}: "
                         f"they merge member by member")
    P = torch.as_tensor(lead.projector, dtype=torch.float64)
    if main.ensemble_members == 1:
        network: CascadeForwardNet | EnsembleNet = _merge_networks(main.network, head.network, P)
    else:
        network = EnsembleNet([_merge_networks(a, b, P) for a, b in zip(main.network.members, head.network.members)])
    hyper = {**main.hyperparameters, "lead_direction_head": {**lead.to_dict(), "head": dict(head.hyperparameters)}}
    return LearnedPolicy(network, scales=main.scales, variant=main.variant, orbit=main.orbit, algorithm=main.algorithm,
                         hyperparameters=hyper, dataset_fingerprint=main.dataset_fingerprint,
                         history=main.history)


class LeadDirectionHeadLearner:
    """``learner``'s fit completed by a head for the leading consequence direction (module docstring).

    The main fit and the head are each ``learner`` (its settings, its ensemble if it is one) and draw
    from the caller's generator as it was at the call: member ``i`` of the head starts from the same
    generator as member ``i`` of the main fit (they fit different targets). So one seed gives one
    policy, and :meth:`attach` completes an already trained main policy (for example the COIL of
    another recipe made with the same seed) into the policy :meth:`train` would make.

    Args:
        learner: ``learn.algorithms.BC`` or ``COIL``, or an ``EnsembleLearner`` of one.
        lead: the :class:`LeadDirection` of the demonstrations' orbit.
    """

    def __init__(self, *, learner: Any, lead: LeadDirection) -> None:
        check_wrapped_learner(learner, LEAD_HEAD_ALGORITHMS, "a lead-direction head completes the fits of")
        if not isinstance(lead, LeadDirection):
            raise TypeError(f"lead must be a LeadDirection, got {type(lead).__name__}")
        self.learner, self.lead = learner, lead
        self.name = learner.name

    def hyperparameters(self) -> dict[str, Any]:
        return {**self.learner.hyperparameters(), "lead_direction_head": {**self.lead.to_dict(),
                                                                         "head": self.learner.hyperparameters()}}

    def _check(self, demonstrations: Demonstrations) -> None:
        check_demonstrations_orbit(demonstrations, self.lead.orbit, "the leading direction")
        if demonstrations.n_inputs != 12:
            raise ValueError(f"a lead-direction head takes the 12 errors as inputs, the demonstrations have {demonstrations.n_inputs}")

    def train(self, demonstrations: Demonstrations, *, rng: np.random.Generator,
              progress: bool = True) -> tuple[LearnedPolicy, History]:
        """``(policy, history)``: the main fit, then the head (:meth:`attach`)."""
        rng = check_rng(rng)
        self._check(demonstrations)
        main, _ = self.learner.train(demonstrations, rng=copy.deepcopy(rng), progress=progress)
        return self.attach(main, demonstrations, rng=rng, progress=progress)

    def attach(self, main: LearnedPolicy, demonstrations: Demonstrations, *, rng: np.random.Generator,
               progress: bool = True) -> tuple[LearnedPolicy, History]:
        """``(policy, history)``: fit the head on ``demonstrations`` (the main fit's training set) with
        ``rng`` and merge it with ``main``. The history holds the main fit's records and totals (from
        its checkpoint), the head's records (``part: "head"``), and a final record of the merged
        policy on the original targets (with the head's wall time ``head_wall_s``); its totals add
        the head's phases to the main fit's, and ``wall_s`` the head's wall time to the main fit's."""
        rng = check_rng(rng)
        self._check(demonstrations)
        if main.dataset_fingerprint is not None and main.dataset_fingerprint != demonstrations.fingerprint:
            raise ValueError("the main policy was trained on other demonstrations than the ones given for its head")
        t0 = time.perf_counter()
        head, head_history = self.learner.train(lead_direction_targets(demonstrations, self.lead), rng=rng, progress=progress)
        before = main.history or {"records": [], "totals": {}}
        records = [*({**r, "part": "main"} for r in before.get("records", [])),
                   *({**r, "part": "head"} for r in head_history.records)]
        policy = merge_lead_direction_head(main, head, self.lead)
        head_wall = time.perf_counter() - t0
        records.append({"stage": "lead-direction merge", "n_pairs": len(demonstrations), "f0_norm": policy.f0_norm(),
                        "train_mse": normalised_mse(policy.network, demonstrations.inputs, demonstrations.targets),
                        "head_wall_s": head_wall})
        main_totals = dict(before.get("totals", {}))
        # each phase (wall_train_s, ...) summed over both fits; no extra wall_* key: the report sums the phases
        keys = sorted(set(main_totals) | set(head_history.totals))
        totals = {k: float(main_totals.get(k, 0.0)) + float(head_history.totals.get(k, 0.0)) for k in keys if k != "wall_s"}
        totals["wall_s"] = float(main_totals.get("wall_s", 0.0)) + head_wall
        history = History(main.algorithm, tuple(records), totals)
        policy.history = history.to_dict()
        return policy, history
