"""Test oracle: the flapping-wing MAV as a Drake ``MultibodyPlant`` (not library code).

A floating thorax and ball-jointed appendages (right wing, left wing, optionally the abdomen),
built from a :class:`fwuav_drake.morphology.Morphology`. Given the thorax state, the prescribed
appendage motion ``(Q_i, W_i, W_dot_i)`` and the wing aerodynamic loads, :meth:`thorax_acceleration`
returns the thorax ``(xddot, Omegadot)`` computed by Drake's own multibody algorithms (mass
matrix, bias term, gravity, generalized forces of spatial forces, Jacobians). Nothing here calls
the reduced Euler-Lagrange equations of :mod:`fwuav_drake.dynamics`.

Frames (``model.md`` section 1):

* Drake world ``W`` is the model's inertial frame, whose ``e3`` points **down**, so the plant's
  gravity vector is ``[0, 0, +g]``.
* Thorax body ``B``: origin at the thorax centre of mass; ``X_WB = (R, x)``.
* Appendage ``i``: a frame ``F_i`` fixed in ``B`` at the joint ``mu_i`` with the thorax's
  orientation; the appendage body frame ``A_i`` has its origin at the joint and ``R_{F_i A_i} =
  Q_i``. Its spatial inertia about its own origin is ``(m_i, nu_i, J_i)`` with ``J_i`` the inertia
  about the joint (the model's convention), expressed in ``A_i``.

The prescribed appendage motion enters as a kinematic constraint on Drake's generalized
accelerations: ``alpha_WA_i = alpha_WB + R (Omega x Q_i W_i) + R Q_i W_dot_i`` (the derivative of
``w_WA_i = R (Omega + Q_i W_i)``), enforced by an unknown joint torque ``tau_i`` on each
appendage with its reaction on the thorax. ``M vdot + C(q, v) v = tau_g + tau_aero + tau_joint``
and the constraints are solved together for ``vdot`` and ``tau_i``; the thorax accelerations then
follow from its Jacobian and bias acceleration. The appendage accelerations enter only through
Jacobians, so no convention of the ball joints' generalized velocities (roll-pitch-yaw rates) is
assumed; the state is set through the joints' ``set_angular_velocity`` (``w_FM`` in ``F``) and
checked against the model's body velocities.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.math import SpatialForce
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import (
    BallRpyJoint,
    FixedOffsetFrame,
    JacobianWrtVariable,
    MultibodyForces,
    QuaternionFloatingJoint,
    SpatialInertia,
    UnitInertia,
)

__all__ = ["AppendageMotion", "MultibodyOracle", "OracleSolution", "APPLIED_LOADS"]

#: How the wing aerodynamic loads ``(F_i, M_i)`` (wing frame, ``M_i`` about the wing root) are applied.
#: ``"spatial"``: a spatial force on the wing body about its joint origin (force ``R Q F``, torque
#: ``R Q M`` in world) -- the physical loading of a wing by its air loads.
#: ``"joint_moment"``: force ``R Q F`` at the wing's joint origin on the wing, plus ``M_i`` as an
#: internal joint moment (``+Q M`` on the wing, ``-Q M`` on the thorax): the loading whose generalized
#: force is exactly ``model.md``'s ``f_a``.
APPLIED_LOADS = ("spatial", "joint_moment")


@dataclass(frozen=True)
class AppendageMotion:
    """Prescribed motion of one appendage relative to the thorax: attitude ``Q`` (3,3),
    angular velocity ``W`` and acceleration ``W_dot`` (3,) [rad/s, rad/s^2] in the appendage frame."""

    Q: np.ndarray
    W: np.ndarray
    W_dot: np.ndarray


class OracleSolution(NamedTuple):
    """Result of :meth:`MultibodyOracle.solve`."""

    acceleration: np.ndarray  # (6,) thorax (xddot [m/s^2] world, Omegadot [rad/s^2] body)
    joint_torque: np.ndarray  # (n, 3) torque on each appendage [N m], appendage frame
    vdot: np.ndarray  # (nv,) Drake's generalized accelerations


def _unit_inertia(J: np.ndarray, m: float) -> UnitInertia:
    G = np.asarray(J, dtype=float) / m
    return UnitInertia(G[0, 0], G[1, 1], G[2, 2], G[0, 1], G[0, 2], G[1, 2])


class MultibodyOracle:
    """Drake model of the thorax with ball-jointed appendages.

    Args:
        morphology: masses [kg], offsets [m] and inertias [kg m^2] (``Morphology``).
        with_abdomen: include the abdomen body (``abdomen="absent"`` drops it).
    """

    def __init__(self, *, morphology, with_abdomen: bool) -> None:
        morph = morphology
        plant = MultibodyPlant(0.0)
        plant.mutable_gravity_field().set_gravity_vector([0.0, 0.0, float(morph.g)])  # e3 down
        thorax = plant.AddRigidBody(
            "thorax", SpatialInertia(float(morph.m_B), np.zeros(3), _unit_inertia(morph.J_B, float(morph.m_B)))
        )
        self.floating = plant.AddJoint(
            QuaternionFloatingJoint("floating", plant.world_frame(), thorax.body_frame())
        )
        names = ["R", "L"] + (["A"] if with_abdomen else [])
        self.bodies, self.joints = [], []
        for k in names:
            m = float(getattr(morph, f"m_{k}"))
            nu = np.asarray(getattr(morph, f"nu_{k}"), dtype=float)
            J = np.asarray(getattr(morph, f"J_{k}"), dtype=float)
            body = plant.AddRigidBody(f"appendage_{k}", SpatialInertia(m, nu, _unit_inertia(J, m)))
            joint_frame = plant.AddFrame(
                FixedOffsetFrame(
                    f"joint_{k}", thorax.body_frame(),
                    RigidTransform(np.asarray(getattr(morph, f"mu_{k}"), dtype=float)),
                )
            )  # fmt: skip
            self.joints.append(plant.AddJoint(BallRpyJoint(f"ball_{k}", joint_frame, body.body_frame())))
            self.bodies.append(body)
        plant.Finalize()
        self.plant, self.thorax = plant, thorax
        self.context = plant.CreateDefaultContext()
        self.nv = plant.num_velocities()

    # ------------------------------------------------------------------ state
    def set_state(self, R: np.ndarray, x: np.ndarray, xdot: np.ndarray, Omega: np.ndarray,
                  motions: list[AppendageMotion]) -> None:
        """Thorax pose ``(R, x)``, ``xdot`` (world) and ``Omega`` (body frame); appendage ``Q, W``."""
        ctx = self.context
        R = np.asarray(R, dtype=float)
        self.floating.SetPose(ctx, RigidTransform(RotationMatrix(R), np.asarray(x, dtype=float)))
        # Floating joint velocities: w_WB and v_WBo, both expressed in world.
        self.floating.set_angular_velocity(ctx, R @ np.asarray(Omega, dtype=float))
        self.floating.set_translational_velocity(ctx, np.asarray(xdot, dtype=float))
        for joint, mo in zip(self.joints, motions):
            rpy = RollPitchYaw(RotationMatrix(np.asarray(mo.Q, dtype=float)))
            if abs(np.cos(rpy.pitch_angle())) < 1e-3:
                raise ValueError("appendage attitude too close to the roll-pitch-yaw singularity")
            joint.set_angles(ctx, rpy.vector())
            # BallRpyJoint's angular velocity is w_FM expressed in F (thorax-fixed): Q W.
            joint.set_angular_velocity(ctx, mo.Q @ mo.W)
        self._check_velocities(R, xdot, Omega, motions)

    def _check_velocities(self, R, xdot, Omega, motions) -> None:
        """The plant's body velocities must be those of the model (guards the joint conventions)."""
        plant, ctx = self.plant, self.context
        X_WB = plant.EvalBodyPoseInWorld(ctx, self.thorax)
        V_WB = plant.EvalBodySpatialVelocityInWorld(ctx, self.thorax)
        errs = [np.abs(X_WB.rotation().matrix() - R).max(),
                np.abs(V_WB.rotational() - R @ Omega).max(), np.abs(V_WB.translational() - xdot).max()]
        for body, mo in zip(self.bodies, motions):
            X_WA = plant.EvalBodyPoseInWorld(ctx, body)
            w_WA = plant.EvalBodySpatialVelocityInWorld(ctx, body).rotational()
            errs += [np.abs(X_WA.rotation().matrix() - R @ mo.Q).max(),
                     np.abs(w_WA - R @ (Omega + mo.Q @ mo.W)).max()]
        scale = 1.0 + np.abs(Omega).max() + np.abs(xdot).max() + max(np.abs(mo.W).max() for mo in motions)
        if max(errs) > 1e-12 * scale:
            raise AssertionError(f"Drake state does not reproduce the model state (error {max(errs):.3e})")

    # ------------------------------------------------------------------ dynamics
    def wing_loads(self, F: list[np.ndarray], M: list[np.ndarray], *, applied: str = "spatial") -> np.ndarray:
        """Generalized forces (nv,) of the wing loads ``F_i, M_i`` (wing frames; ``M_i`` about the root)."""
        if applied not in APPLIED_LOADS:
            raise ValueError(f"applied must be one of {APPLIED_LOADS}, got {applied!r}")
        plant, ctx, Wf = self.plant, self.context, self.plant.world_frame()
        forces = MultibodyForces(plant)
        for body, F_i, M_i in zip(self.bodies[:2], F, M):
            R_WA = plant.EvalBodyPoseInWorld(ctx, body).rotation().matrix()
            body.AddInForce(ctx, np.zeros(3), SpatialForce(R_WA @ M_i, R_WA @ F_i), Wf, forces)
            if applied == "joint_moment":  # the moment reacts on the thorax through the joint
                self.thorax.AddInForce(ctx, np.zeros(3), SpatialForce(-R_WA @ M_i, np.zeros(3)), Wf, forces)
        return plant.CalcGeneralizedForces(ctx, forces)

    def solve(self, motions: list[AppendageMotion], tau_applied: np.ndarray, *,
              reaction_factor: float = 1.0) -> OracleSolution:
        """Thorax acceleration and the joint torques that enforce the prescribed appendage motion.

        Unknowns: Drake's generalized accelerations ``vdot`` and one torque ``tau_i`` (appendage
        frame) per joint. Equations: ``M vdot + C v = tau_g + tau_applied + sum_i G_i tau_i`` and
        the prescribed relative angular accelerations. ``tau_i`` acts on appendage ``i`` and its
        reaction ``-reaction_factor Q_i tau_i`` on the thorax: 1 is Newton's third law; 2 is the
        loading implied by ``model.md`` section 6 (its ``C`` matrix), kept to characterise the core.

        The prescribed ``W, W_dot`` enter the constraint; the plant's current state gives the rest.
        """
        plant, ctx = self.plant, self.context
        Wf, kV, o = plant.world_frame(), JacobianWrtVariable.kV, np.zeros(3)
        nv, n = self.nv, len(motions)
        R = plant.EvalBodyPoseInWorld(ctx, self.thorax).rotation().matrix()
        Omega = R.T @ plant.EvalBodySpatialVelocityInWorld(ctx, self.thorax).rotational()
        Jb = plant.CalcJacobianSpatialVelocity(ctx, kV, self.thorax.body_frame(), o, Wf, Wf)
        Ab = plant.CalcBiasSpatialAcceleration(ctx, kV, self.thorax.body_frame(), o, Wf, Wf)
        bb = np.concatenate([Ab.rotational(), Ab.translational()])

        A = np.zeros((nv + 3 * n, nv + 3 * n))
        b = np.zeros(nv + 3 * n)
        A[:nv, :nv] = plant.CalcMassMatrix(ctx)
        b[:nv] = plant.CalcGravityGeneralizedForces(ctx) + tau_applied - plant.CalcBiasTerm(ctx)
        for i, (body, mo) in enumerate(zip(self.bodies, motions)):
            Ja = plant.CalcJacobianSpatialVelocity(ctx, kV, body.body_frame(), o, Wf, Wf)
            ba = plant.CalcBiasSpatialAcceleration(ctx, kV, body.body_frame(), o, Wf, Wf).rotational()
            RQ = R @ mo.Q
            cols = slice(nv + 3 * i, nv + 3 * i + 3)
            # generalized force of torque R Q tau on the appendage and -k R Q tau on the thorax
            A[:nv, cols] = -(Ja[:3].T @ RQ - reaction_factor * Jb[:3].T @ RQ)
            # alpha_WA - alpha_WB = d/dt[R Q W] = R (Omega x Q W) + R Q W_dot
            A[cols, :nv] = Ja[:3] - Jb[:3]
            b[cols] = R @ (np.cross(Omega, mo.Q @ mo.W) + mo.Q @ mo.W_dot) - ba + bb[:3]
        z = np.linalg.solve(A, b)
        acc = Jb @ z[:nv] + bb  # thorax spatial acceleration in world at its origin (the CoM)
        return OracleSolution(np.concatenate([acc[3:], R.T @ acc[:3]]), z[nv:].reshape(n, 3), z[:nv])
