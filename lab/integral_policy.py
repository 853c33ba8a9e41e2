"""Policies with an error-integral input: the network and its first data.

A learned policy whose input is ``[e, z]`` (the 12 normalised errors and ``n`` error integrals,
:mod:`lab.error_integral`) is a :class:`~learn.learned_policy.LearnedPolicy` whose
``controller_state`` is an :class:`~lab.error_integral.ErrorIntegral`; the closed loops (the core's
period, the Drake controller) carry ``z``, and its checkpoint is of kind ``integral`` (registered for
``learn.checkpoint_kinds`` through the ``fwuav.policy_kinds`` entry point).

Why the training needs more than the paper's data: an expert demonstration gives ``(e, u)`` and
no ``z``, and a label that depends on the state alone teaches the network to ignore ``z``. The
integral pays off only where the right slopes depend on a disturbance the state does not show,
so the data come from DAgger on disturbed plants (:class:`learn.interactive_learners.DAgger` with
``disturbances=`` a :class:`learn.training_disturbances.SteadyDisturbanceBox`): the learner flies plants with a randomised
steady wind and thorax mass, its ``z`` accumulates the errors the disturbance causes, and the
expert labels the visited states. The teacher is the MPC *knowing the disturbance* (its
prediction model is the disturbed plant, ``ExpertPolicy(model_disturbance=)``), so the label at
a state differs between disturbances and ``z`` is what tells them apart; the nominal MPC is the
other choice (its label ignores the disturbance, so it can only teach the state-feedback answer
on the disturbed states). The first fit uses the expert data set with ``z`` accumulated along
each expert run (:func:`integral_demonstrations`).
"""
from __future__ import annotations

import os
from dataclasses import replace

import numpy as np
import torch

from learn.checkpoint_kinds import state_record
from learn.demonstrations import Demonstrations, expert_dataset_metadata
from learn.learned_policy import LearnedPolicy
from learn.network import CascadeForwardNet

from .error_integral import ErrorIntegral

__all__ = ["extend_network_inputs", "with_error_integral", "integral_demonstrations"]


def extend_network_inputs(network: CascadeForwardNet, n_extra: int) -> CascadeForwardNet:
    """A copy of the configured ``network`` with ``n_extra`` more inputs that it ignores: their
    input scaling is the identity map (min 0, gain 1, a block-diagonal PCA rotation) and their
    weights (columns of ``W1`` and ``Wd``) are zero, so for finite extra inputs the output is the
    original network's (to round-off of the longer sums)."""
    n = int(n_extra)
    if n < 1:
        raise ValueError(f"n_extra must be >= 1, got {n_extra!r}")
    if not bool(network.configured):
        raise ValueError("the network's scalings are not configured")
    a = network.architecture
    wide = CascadeForwardNet(replace(a, n_inputs=a.n_inputs + n))
    sd = {k: v.detach().clone() for k, v in network.state_dict().items()}
    z = lambda *s: torch.zeros(*s, dtype=sd["W1"].dtype)  # noqa: E731
    rot = z(a.n_inputs + n, a.n_inputs + n)
    rot[: a.n_inputs, : a.n_inputs] = sd["input_rotation"]
    rot[a.n_inputs:, a.n_inputs:] = torch.eye(n, dtype=rot.dtype)
    sd.update(W1=torch.cat([sd["W1"], z(a.hidden, n)], 1), Wd=torch.cat([sd["Wd"], z(a.n_outputs, n)], 1),
              input_min=torch.cat([sd["input_min"], z(n)]), input_gain=torch.cat([sd["input_gain"], z(n) + 1.0]),
              input_rotation=rot)
    wide.load_state_dict(sd, strict=True)
    return wide.eval()


def with_error_integral(policy: LearnedPolicy, error_integral: ErrorIntegral) -> LearnedPolicy:
    """``policy`` (state feedback) as a policy with ``error_integral`` whose integral weights are
    zero: the same slopes for any ``z`` (a start for training, and the check that the machinery
    leaves a state-feedback policy alone)."""
    if policy.controller_state is not None:
        raise ValueError("the policy already has a controller state")
    return LearnedPolicy(extend_network_inputs(policy.network, error_integral.size), scales=policy.scales,
                         variant=policy.variant, orbit=policy.orbit, algorithm=policy.algorithm,
                         hyperparameters=dict(policy.hyperparameters, error_integral_weights="zero"),
                         dataset_fingerprint=policy.dataset_fingerprint, history=policy.history,
                         controller_state=error_integral)


def integral_demonstrations(path: str | os.PathLike[str], error_integral: ErrorIntegral) -> Demonstrations:
    """The expert data set at ``path`` (``expert.mpc_dataset``) as pairs ``([e_k, z_k], u_k)``:
    ``z_k`` accumulated along the pair's own expert run by the closed loop's update
    (:meth:`ErrorIntegral.along` over the run's period-start errors ``e_0 .. e_k``); the zero pairs
    are ``([0, 0], 0)``. The pairs, their order and targets are the data set's."""
    from expert.mpc_dataset import load_dataset

    ds = load_dataset(path)
    run_of = {int(i): r for r, i in enumerate(ds.run_ic_index)}
    along = {}
    z = np.zeros((ds.n_pairs, error_integral.size))
    for j in np.flatnonzero(~ds.is_zero):
        r, k = run_of[int(ds.ic_index[j])], int(ds.period[j])
        if r not in along:
            along[r] = error_integral.along(ds.run_normalised_errors[r, :-1])
        if not np.array_equal(ds.run_normalised_errors[r, k], ds.inputs[j]):
            raise AssertionError(f"pair {j} is not period {k} of its run")
        z[j] = along[r][k]
    meta = dict(expert_dataset_metadata(ds.manifest, path), controller_state=state_record(error_integral))
    return Demonstrations(inputs=error_integral.policy_input(ds.inputs, z), targets=ds.targets,
                          is_zero_pair=ds.is_zero, metadata=meta)
