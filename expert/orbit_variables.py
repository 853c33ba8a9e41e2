"""The orbit finder's decision variables: names, columns, scales, central-difference steps, and the
conversions between variables, kinematics and states.

The reference's 20 orbit variables, in this order (angles in rad, ``f`` in Hz):
``beta, phi_m, phi_K, phi_0, theta_m, theta_C, theta_0, theta_a, psi_m, psi_a, psi_0,
xdot0_x, xdot0_y, xdot0_z (m/s), theta_A_m, theta_A_0, theta_A_a, f, theta_B0, W (rad/s)``.
The initial state is ``x0 = 0``, ``R0 = exp(theta_B0 hat(e2))``, ``xdot0``, ``Omega0 = [0, W, 0]``.
Multiple shooting adds 12 node variables ``(x_k, eta_k, xdot_k, Omega_k)`` per interior node, with
the node attitude ``R_k = R_ref,k exp(hat(eta_k))`` (:func:`node_states`). Residuals are the
12-dim error coordinates of ``decisions.md`` divided by :data:`RESIDUAL_SCALES`.
The bounds and linear inequalities on the variables are in :mod:`expert.orbit_bounds`.
"""
from __future__ import annotations

import numpy as np

from fwuav_drake.kinematics import WingKinematics
from fwuav_drake.so3 import expm_so3, rot_y
from fwuav_drake.state import pack_state, unpack_state
from fwuav_drake.tracking import tracking_error

__all__ = [
    "VARIABLE_NAMES",
    "VARIABLE_INDEX",
    "KINEMATIC_VARIABLES",
    "KINEMATIC_COLUMNS",
    "START_COLUMNS",
    "F_COLUMN",
    "NODE_VARIABLE_NAMES",
    "RESIDUAL_NAMES",
    "RESIDUAL_SCALES",
    "F0",
    "FD_STEPS",
    "NODE_FD_STEPS",
    "variable_scales",
    "variables_from_orbit",
    "kinematics_from_variables",
    "initial_state_from_variables",
    "node_states",
    "unscaled_residuals",
]

#: Reference nominal frequency of the bound set [Hz] (the bounds on ``f`` are 0.85 and 1.15 of it).
F0 = 10.2247

VARIABLE_NAMES = (
    "beta", "phi_m", "phi_K", "phi_0", "theta_m", "theta_C", "theta_0", "theta_a",
    "psi_m", "psi_a", "psi_0", "xdot0_x", "xdot0_y", "xdot0_z",
    "theta_A_m", "theta_A_0", "theta_A_a", "f", "theta_B0", "W",
)  # fmt: skip
#: Column of each orbit variable in the decision vector.
VARIABLE_INDEX = {n: i for i, n in enumerate(VARIABLE_NAMES)}

#: Variables that are wing/abdomen kinematics parameters (WingKinematics field names).
KINEMATIC_VARIABLES = (
    "beta", "phi_m", "phi_K", "phi_0", "theta_m", "theta_C", "theta_0", "theta_a",
    "psi_m", "psi_a", "psi_0", "theta_A_m", "theta_A_0", "theta_A_a", "f",
)  # fmt: skip
#: Columns of the kinematic variables and of the start-state variables (xdot0, theta_B0, W).
KINEMATIC_COLUMNS = np.array([VARIABLE_INDEX[n] for n in KINEMATIC_VARIABLES])
START_COLUMNS = np.array([VARIABLE_INDEX[n] for n in ("xdot0_x", "xdot0_y", "xdot0_z", "theta_B0", "W")])
F_COLUMN = VARIABLE_INDEX["f"]

NODE_VARIABLE_NAMES = ("x_1", "x_2", "x_3", "eta_1", "eta_2", "eta_3",
                       "xdot_1", "xdot_2", "xdot_3", "Omega_1", "Omega_2", "Omega_3")  # fmt: skip
#: Names of the 12 periodicity / defect rows (decisions.md error coordinates).
RESIDUAL_NAMES = ("x", "y", "z", "R_roll", "R_pitch", "R_yaw", "xdot_x", "xdot_y", "xdot_z",
                  "Omega_x", "Omega_y", "Omega_z")  # fmt: skip

#: Residual scaling [m, rad, m/s, rad/s]: the reference orbit's perturbation scales PV
#: (decisions.md). A scaled residual of 1 is one perturbation scale.
RESIDUAL_SCALES = np.repeat([8.0475e-4, 0.0499164, 0.0143063, 0.536427], 3)

#: Central-difference half-steps per orbit variable (units of the variable). ~1e-4 of each
#: variable's natural size: far above the jump scale of the map, far below its curvature scale.
FD_STEPS = np.array([
    1e-4, 1e-4, 2e-5, 1e-4, 1e-4, 2e-4, 1e-4, 1e-4,      # beta .. theta_a
    2e-5, 1e-3, 2e-5,                                    # psi_m, psi_a, psi_0
    3e-5, 3e-5, 3e-5,                                    # xdot0
    1e-4, 1e-4, 1e-3,                                    # abdomen
    1e-3, 1e-4, 1e-3,                                    # f [Hz], theta_B0, W
])  # fmt: skip
#: Central-difference half-steps of the 12 node variables (x, eta, xdot, Omega).
NODE_FD_STEPS = np.repeat([1e-6, 1e-4, 3e-5, 1e-3], 3)


def variable_scales(nodes: int) -> np.ndarray:
    """Natural sizes of the decision variables (the Newton method's, ``1e4 x`` the central-difference
    half-steps): 1 rad for most angles, 0.2 for ``phi_K``/``psi``, 0.3 m/s, 10 Hz, 10 rad/s; nodes
    1 cm, 1 rad, 0.3 m/s, 10 rad/s, for ``nodes`` shooting nodes."""
    return np.concatenate([FD_STEPS * 1e4, np.tile(NODE_FD_STEPS * 1e4, nodes - 1)])


def variables_from_orbit(kinematics: WingKinematics, X0: np.ndarray, *, tol: float = 1e-9) -> np.ndarray:
    """The 20 variables of an orbit's kinematics and phase-0 state.

    Raises ``ValueError`` if ``X0`` is not of the orbit-finder form (``x0 = 0``, pure pitch
    attitude, ``Omega0 = [0, W, 0]``) to ``tol``.
    """
    s = unpack_state(np.asarray(X0, float))
    if np.max(np.abs(s.x)) > tol:
        raise ValueError(f"orbit X0 position must be 0 for the orbit finder, got {s.x.tolist()}")
    R = s.R
    theta = float(np.arctan2(R[0, 2], R[0, 0]))
    if np.max(np.abs(R - rot_y(theta))) > 1e-6:
        raise ValueError("orbit X0 attitude is not a pure pitch rotation exp(theta hat e2)")
    if abs(s.Omega[0]) > tol or abs(s.Omega[2]) > tol:
        raise ValueError(f"orbit X0 angular velocity must be [0, W, 0], got {s.Omega.tolist()}")
    k = kinematics.to_dict()
    z = np.empty(20)
    for n in KINEMATIC_VARIABLES:
        z[VARIABLE_INDEX[n]] = k[n]
    z[VARIABLE_INDEX["xdot0_x"] : VARIABLE_INDEX["xdot0_z"] + 1] = s.xdot
    z[VARIABLE_INDEX["theta_B0"]] = theta
    z[VARIABLE_INDEX["W"]] = s.Omega[1]
    return z


def kinematics_from_variables(z: np.ndarray, psi_N: float = 2.0) -> WingKinematics:
    """``WingKinematics`` of variables ``z`` (20,) or a batch (B,20) (array-valued fields)."""
    z = np.asarray(z, dtype=float)
    kw = {n: (float(z[VARIABLE_INDEX[n]]) if z.ndim == 1 else z[:, VARIABLE_INDEX[n]])
          for n in KINEMATIC_VARIABLES}  # fmt: skip
    return WingKinematics(psi_N=psi_N, **kw)


def initial_state_from_variables(z: np.ndarray) -> np.ndarray:
    """Phase-0 state (18,) or (B,18): ``x0 = 0``, ``R0 = exp(theta_B0 hat e2)``, ``xdot0``, ``[0, W, 0]``."""
    z = np.asarray(z, dtype=float)
    zb = np.atleast_2d(z)
    B = zb.shape[0]
    Om = np.zeros((B, 3))
    Om[:, 1] = zb[:, VARIABLE_INDEX["W"]]
    xdot0 = zb[:, VARIABLE_INDEX["xdot0_x"] : VARIABLE_INDEX["xdot0_z"] + 1]
    X = pack_state(np.zeros((B, 3)), rot_y(zb[:, VARIABLE_INDEX["theta_B0"]]), xdot0, Om)
    return X[0] if z.ndim == 1 else X


def node_states(node_vars: np.ndarray, R_ref: np.ndarray) -> np.ndarray:
    """States (B,18) of node variables (B,12) with reference attitudes (B,3,3)."""
    v = np.atleast_2d(node_vars)
    return pack_state(v[:, 0:3], R_ref @ expm_so3(v[:, 3:6]), v[:, 6:9], v[:, 9:12])


def unscaled_residuals(X_end: np.ndarray, X_target: np.ndarray) -> dict[str, float]:
    """Per-block maxima of the one-period closure ``X(T)`` vs ``X0`` (JSON-ready, SI units).

    Both the 12-dim error coordinates (``position_m``, ``attitude_rad``, ``velocity_m_s``,
    ``angular_velocity_rad_s``) and the raw 18-vector difference (``state_max_abs``, ``R_max_abs``).
    """
    e = tracking_error(X_end, X_target)
    d = np.asarray(X_end, float) - np.asarray(X_target, float)
    return {
        "position_m": float(np.max(np.abs(e[0:3]))),
        "attitude_rad": float(np.max(np.abs(e[3:6]))),
        "velocity_m_s": float(np.max(np.abs(e[6:9]))),
        "angular_velocity_rad_s": float(np.max(np.abs(e[9:12]))),
        "R_max_abs": float(np.max(np.abs(d[3:12]))),
        "state_max_abs": float(np.max(np.abs(d))),
        "error_coordinates": e.tolist(),
    }
