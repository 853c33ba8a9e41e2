"""The shooting problem's linearisation in the initial state: what the real-time iteration needs.

A full solve (:mod:`expert.mpc_shooting`) treats the window-start state ``X0`` as data: segment 0
starts there and its Jacobian has slope columns only. The real-time iteration
(:mod:`expert.mpc_rti`) linearises before the measured state is known, at a predicted ``X0``, so it
also needs the defects' sensitivity to ``X0``. ``X0`` enters in the chart of the other nodes
(:func:`initial_chart`: around the reference at the window start), and segment 0 is differenced
like every other segment, in its start node, start deviation and slopes (24 inputs), all in one
batched simulation. The functions take the problem (an :class:`expert.mpc_shooting.ShootingProblem`)
as their first argument and use only its charts, difference plan and segment integration.
"""
from __future__ import annotations

import numpy as np

from fwuav_drake.slope_policies import N_CHANNELS

__all__ = ["initial_chart", "initial_state_segment_maps", "defects_with_initial_sensitivity",
           "defect_jacobians_from_segments", "shifted_segment_jacobians"]

_NODE_DIM = 12
_INPUTS = 24  # node (12), start deviation (6), slopes (6)


def initial_chart(problem, X0: np.ndarray) -> np.ndarray:
    """Chart coordinates (12,) of a window-start state ``X0`` (18,) around the reference at the
    window start (row 0; the orbit is periodic, so also the end of the previous window)."""
    return problem.state_to_chart(np.asarray(X0, float)[None], np.zeros(1, int))[0]


def initial_state_segment_maps(problem, X0: np.ndarray, t0: float, slopes: np.ndarray, nodes: np.ndarray,
                               counter=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``problem.segment_maps(..., initial_state_jacobian=True)`` by differences: ``(Y, J0, J)``
    with ``J0`` (15, 24), segment 0 differenced as a segment from the node ``initial_chart(X0)`` at
    reference row 0; ``Y`` (20, 15) and ``J`` (19, 15, 24) as in ``segment_maps``."""
    n_nodes = len(problem.node_rows)
    prev = np.concatenate([initial_chart(problem, X0)[None], nodes[:-1]], 0)
    rows = np.concatenate([[0], problem.node_rows[:-1]])
    a = slopes.reshape(n_nodes, N_CHANNELS)
    delta0 = problem.h * np.concatenate([np.zeros((1, N_CHANNELS)), np.cumsum(a, 0)[:-1]], 0)
    steps = problem._fd_steps(True)
    signs, weights = problem._fd_plan(len(steps))
    n_rows = len(signs)
    u = (np.concatenate([prev, delta0, a], 1)[:, None, :] + (signs * steps)[None]).reshape(-1, _INPUTS)
    starts = problem.chart_to_state(u[:, :_NODE_DIM], np.repeat(rows, n_rows))
    Yall = problem._integrate_segments(starts, u[:, _NODE_DIM:_NODE_DIM + N_CHANNELS], u[:, _NODE_DIM + N_CHANNELS:],
                                       np.repeat(np.arange(n_nodes), n_rows), t0, counter).reshape(n_nodes, n_rows, -1)
    J = np.swapaxes(np.einsum("cr,krm->kcm", weights / steps[:, None], Yall), 1, 2)
    return Yall[:, 0], J[0], J[1:]


def defects_with_initial_sensitivity(problem, v: np.ndarray, X0: np.ndarray, t0: float, *, counter=None,
                                     segments: bool = False) -> tuple:
    """Defects (300,), their Jacobian (300, n_vars) and their Jacobian (300, 12) w.r.t. the chart
    coordinates of ``X0`` (:func:`initial_chart`), at the decision vector ``v`` from ``X0`` (18,) at
    ``t0`` [s]: the real-time iteration's linearisation. ``X0`` enters segment 0 only, so only node
    0's defect rows depend on it (``-dY_0 / d chart``). With ``segments`` the segment Jacobians
    ``(J0 (15, 24), J (19, 15, 24))`` they are made of are returned too, as a fourth item."""
    v = np.asarray(v, float)
    s, n, _ = problem.split(v)
    Y, J0, J = problem.segment_maps(X0, t0, s, n, True, counter=counter, initial_state_jacobian=True)
    c = problem._defects_from_maps(v, Y)
    D, Dx = defect_jacobians_from_segments(problem, J0, J)
    return (c, D, Dx, (J0, J)) if segments else (c, D, Dx)


def defect_jacobians_from_segments(problem, J0: np.ndarray, J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The defect Jacobian (300, n_vars) and its initial-chart part (300, 12) from the segment
    Jacobians of ``problem.segment_maps(..., initial_state_jacobian=True)``: ``J0`` (15, 24) of
    segment 0 (in the chart of the initial state) and ``J`` (19, 15, 24) of the others."""
    Dx = np.zeros((problem.n_defects, _NODE_DIM))
    Dx[:J0.shape[0]] = -J0[:, :_NODE_DIM]
    return problem._defect_jacobian(J0[:, _NODE_DIM + N_CHANNELS:], J), Dx


def shifted_segment_jacobians(J0: np.ndarray, J: np.ndarray, n_per_period: int) -> tuple[np.ndarray, np.ndarray]:
    """Segment Jacobians ``(J0, J)`` (as :func:`defect_jacobians_from_segments` takes them) moved on
    by one period of ``n_per_period`` segments, as the solution is shifted: the second period's
    segments become the first period's, and they stand in for the new second period too (the same
    phase of a periodic orbit). Segment ``n_per_period``'s node columns, in the chart of its start
    node around the period-end reference, become segment 0's initial-chart columns (around the
    window-start reference, the same state of the periodic orbit)."""
    old = [J0] + list(J)
    second = old[n_per_period:]
    new = second + second
    return new[0].copy(), np.stack(new[1:])
