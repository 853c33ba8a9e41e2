"""The acceleration Jacobian of the tangent propagation (:mod:`expert.segment_tangents`), exact.

:func:`expert.segment_tangents.propagate_segment_tangents` differentiates every CG4 stage by hand
(stage sums, products of exponentials with the right Jacobian of SO(3)); its one numerical part is
the thorax acceleration's 6 x 15 Jacobian with respect to ``(dtheta, xdot, Omega, delta)``, taken
by forward differences (``ACCELERATION_STEP``, ~5e-7 of the step's derivative). This module gives
the same Jacobian by ``AutoDiffXd`` through the component core's acceleration
(:func:`fwuav_drake.dynamics.acceleration_components` on Drake scalars, the equations' one
source), so that the propagated tangents are exact to round-off and can be compared with the
``AutoDiffXd`` plant to 1e-8 (``tests/test_exact_tangents.py``).

It costs one scalar evaluation with 15 derivatives per state and stage (~ms each): a check and a
reference, not the MPC's path (its defaults are unchanged). The attitude input is ``R exp(hat(
dtheta))`` differentiated at ``dtheta = 0``, i.e. ``R (I + hat(dtheta))`` to first order (the
same derivative, exactly). The derivative is that of the smooth piece the state lies on (``sgn``
of each station's ``U_1 U_3`` held), as the differences' jump guard intends.
"""
from __future__ import annotations

import numpy as np

from fwuav_drake.component_constants import core_constants
from fwuav_drake.dynamics import acceleration_components

__all__ = ["exact_acceleration_jacobian"]

_N_INPUTS = 15  # dtheta (3), xdot (3), Omega (3), delta (6)


def exact_acceleration_jacobian(model, t: np.ndarray, R: np.ndarray, v: np.ndarray, w: np.ndarray, d: np.ndarray,
                                steps: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Acceleration ``(xddot [m/s^2], Omegadot [rad/s^2])`` (S,6) and its exact Jacobian (S,6,15)
    w.r.t. ``(dtheta [rad], xdot [m/s], Omega [rad/s], delta [rad])`` at ``S`` states: attitude
    ``R`` (S,3,3) (body to inertial), velocity ``v`` and body rate ``w`` (S,3), deviation ``d``
    (S,6), times ``t`` (S,) [s]. The contract of the tangent propagation's difference Jacobian;
    ``steps`` (its difference steps) is accepted and unused."""
    from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff

    consts = core_constants(model).scalar
    if consts is None:
        raise ValueError("a model with per-state kinematics has no one-state path")
    S = len(t)
    acc = np.empty((S, 6))
    jac = np.empty((S, 6, _N_INPUTS))
    for s in range(S):
        z = InitializeAutoDiff(np.zeros(_N_INPUTS))[:, 0]
        th = z[0:3]
        hat = np.array([[0.0, -th[2], th[1]], [th[2], 0.0, -th[0]], [-th[1], th[0], 0.0]], dtype=object)
        Rs = np.asarray(R[s], dtype=float) + np.asarray(R[s], dtype=float) @ hat  # R exp(hat(dtheta)), first order
        with np.errstate(divide="ignore", invalid="ignore"):  # sqrt(0)'s derivative in an unused branch
            a = acceleration_components(consts, float(t[s]), tuple(Rs.reshape(9)), tuple(v[s] + z[3:6]),
                                        tuple(w[s] + z[6:9]), tuple(d[s] + z[9:15]))
        a = np.array(a, dtype=object)
        acc[s] = ExtractValue(a)[:, 0]
        jac[s] = ExtractGradient(a)
    return acc, jac
