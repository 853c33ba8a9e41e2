"""``FlappingWingPlant``: the flapping-wing model as a discrete-time Drake ``LeafSystem``.

One periodic discrete update per integration step performs one Crouch-Grossman step of
:func:`fwuav_drake.integrators.crouch_grossman_step`; no equation lives here.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import BasicVector, Context, DiscreteValues, LeafSystem, ValueProducer

from ..integrators import crouch_grossman_step, validate_steps_per_period
from ..kinematics import abdomen_motion, wing_motion
from ..model import FlappingWingModel
from ..state import STATE_SIZE, unpack_state, validate_state

__all__ = ["FlappingWingPlant", "AppendagePoses", "appendage_poses", "part_attitudes", "WING_DEVIATION_SIZE"]

#: Size of the ``wing_deviation`` input: six deviations [rad] then their six slopes [rad/s].
WING_DEVIATION_SIZE = 12


class AppendagePoses(NamedTuple):
    """World poses in the model's inertial frame (``e3`` down), each batched over (N,).

    ``*_R`` are rotations (N,3,3) from the part's frame to the inertial frame, ``*_p`` the
    positions (N,3) [m] of the part frame's origin: the thorax centre of mass for the body, the
    wing roots ``x + R mu_R``/``x + R mu_L`` and the abdomen joint ``x + R mu_A``.
    """

    body_R: np.ndarray
    body_p: np.ndarray
    right_R: np.ndarray
    right_p: np.ndarray
    left_R: np.ndarray
    left_p: np.ndarray
    abdomen_R: np.ndarray
    abdomen_p: np.ndarray


def part_attitudes(model: FlappingWingModel, part: str, t: np.ndarray, delta: np.ndarray | None = None) -> np.ndarray:
    """Attitude ``Q`` (N,3,3) of ``part`` (``"right"``, ``"left"`` wing or ``"abdomen"``) relative
    to the body at times ``t`` (N,) [s], from the core kinematics (deviated wings)."""
    t = np.atleast_1d(np.asarray(t, dtype=float))
    if part in ("right", "left"):
        kin_R, kin_L = model.kinematics.deviated(None if delta is None else np.atleast_2d(delta))
        return wing_motion(kin_R if part == "right" else kin_L, t, part).Q
    if part != "abdomen":
        raise ValueError(f"part must be 'right', 'left' or 'abdomen', got {part!r}")
    if model.abdomen == "absent":
        return np.broadcast_to(np.eye(3), t.shape + (3, 3))
    return abdomen_motion(model.kinematics, t, fixed=model.abdomen == "fixed").Q


_JOINTS = {"right": "mu_R", "left": "mu_L", "abdomen": "mu_A"}


def appendage_poses(model: FlappingWingModel, t: np.ndarray, X: np.ndarray,
                    delta: np.ndarray | None = None) -> AppendagePoses:
    """Poses of thorax, wings and abdomen at times ``t`` (N,) [s], states ``X`` (N,18) and wing
    deviations ``delta`` (N,6) [rad] (None: nominal), from the core kinematics."""
    X = np.atleast_2d(np.asarray(X, dtype=float))
    N = X.shape[0]
    t = np.broadcast_to(np.atleast_1d(np.asarray(t, dtype=float)), (N,))
    x, R, _, _ = unpack_state(X)
    out = [R, x.copy()]
    for part in ("right", "left", "abdomen"):
        Q = np.broadcast_to(part_attitudes(model, part, t, None if part == "abdomen" else delta), (N, 3, 3))
        out += [R @ Q, x + R @ np.asarray(getattr(model.morphology, _JOINTS[part]))]
    return AppendagePoses(*out)


def _rigid_transform(R: np.ndarray, p: np.ndarray) -> RigidTransform:
    # The core keeps R orthogonal to round-off; skip Drake's (debug-build) validity check.
    return RigidTransform(RotationMatrix.MakeUnchecked(np.asarray(R)), np.asarray(p))


class FlappingWingPlant(LeafSystem):
    """The flapping-wing MAV as a discrete-time system stepped by the Crouch-Grossman method.

    Args:
        model: the physics (variant, abdomen mode, wind, morphology, nominal kinematics).
        steps_per_period: integration steps per flapping period, a multiple of 10
            (``dt = T / steps_per_period``).
        initial_state: default discrete state (18,); the identity attitude at rest by default.

    Discrete state: the 18-vector ``[x, vec(R), xdot, Omega]`` of :mod:`fwuav_drake.state`.
    Updates occur at ``t_k = k dt`` (Drake's periodic event times); the step from ``t_k`` reads
    the ``wing_deviation`` input at ``t_k`` as ``(Delta(t_k), slope)`` and every stage ``i`` sees
    ``Delta + slope c_i dt``.

    Ports (handles kept as attributes):

    * input ``wing_deviation`` (12): six deviations [rad] at the step start, then six slopes
      [rad/s]. Unconnected means zero deviation (the nominal kinematics).
    * output ``state`` (18): the discrete state (no feedthrough).
    * output ``body_pose``: ``RigidTransform`` of the thorax in the inertial frame (``e3`` down).
    * outputs ``right_wing_pose``, ``left_wing_pose``: ``RigidTransform`` of each wing frame (origin
      at the wing root) in the inertial frame, with the deviated kinematics at the current time.
    * output ``abdomen_pose``: ``RigidTransform`` of the abdomen frame (origin at its joint); the
      body's joint frame when the model has no abdomen.
    * output ``aerodynamic_forces`` (12): ``[F_R, F_L, M_R, M_L]`` [N, N m], each wing's
      aerodynamic force and moment about its root in its own wing frame.
    * output ``generalised_aerodynamic_forces`` (15): ``f_a`` of the model over
      ``(xdot, Omega, Omega_R, Omega_L, Omega_A)``.

    Cache entry ``dynamics_terms_cache``: the model's terms at the current context, computed once
    and shared by both force outputs.
    """

    def __init__(self, model: FlappingWingModel, *, steps_per_period: int = 100,
                 initial_state: np.ndarray | None = None) -> None:
        super().__init__()
        if not isinstance(model, FlappingWingModel):
            raise TypeError(f"model must be a FlappingWingModel, got {type(model).__name__}")
        self.model = model
        self.steps_per_period = validate_steps_per_period(steps_per_period)
        self.period = model.period
        self.time_step = model.period / self.steps_per_period
        if initial_state is None:
            X0 = np.zeros(STATE_SIZE)
            X0[3:12] = np.eye(3).reshape(9)
        else:
            X0 = validate_state(initial_state, name="initial state")[0]
        self.state_index = self.DeclareDiscreteState(BasicVector(np.array(X0, dtype=float)))
        self.wing_deviation_input = self.DeclareVectorInputPort("wing_deviation", WING_DEVIATION_SIZE)
        xd = {self.xd_ticket()}
        # A state output port is computed in C++ (no Python callback per evaluation).
        self.state_output = self.DeclareStateOutputPort("state", self.state_index)
        self.body_pose_output = self.DeclareAbstractOutputPort(
            "body_pose", lambda: AbstractValue.Make(RigidTransform()), self.CalcBodyPose,
            prerequisites_of_calc=xd)
        everything = {self.all_sources_ticket()}
        # One right-hand-side evaluation per context feeds every force output.
        self.dynamics_terms_cache = self.DeclareCacheEntry(
            "dynamics_terms", ValueProducer(allocate=lambda: AbstractValue.Make(None), calc=self.CalcDynamicsTerms),
            prerequisites_of_calc=everything)
        terms = {self.dynamics_terms_cache.ticket()}
        self.right_wing_pose_output = self.DeclareAbstractOutputPort(
            "right_wing_pose", lambda: AbstractValue.Make(RigidTransform()),
            self.CalcRightWingPose, prerequisites_of_calc=everything)
        self.left_wing_pose_output = self.DeclareAbstractOutputPort(
            "left_wing_pose", lambda: AbstractValue.Make(RigidTransform()),
            self.CalcLeftWingPose, prerequisites_of_calc=everything)
        self.abdomen_pose_output = self.DeclareAbstractOutputPort(
            "abdomen_pose", lambda: AbstractValue.Make(RigidTransform()),
            self.CalcAbdomenPose, prerequisites_of_calc={self.xd_ticket(), self.time_ticket()})
        self.aerodynamic_forces_output = self.DeclareVectorOutputPort(
            "aerodynamic_forces", 12, self.CalcAerodynamicForces, prerequisites_of_calc=terms)
        self.generalised_aerodynamic_forces_output = self.DeclareVectorOutputPort(
            "generalised_aerodynamic_forces", 15, self.CalcGeneralisedAerodynamicForces,
            prerequisites_of_calc=terms)
        self.DeclarePeriodicDiscreteUpdateEvent(self.time_step, 0.0, self.DoCalcCrouchGrossmanStep)

    # ------------------------------------------------------------------ construction helpers
    @classmethod
    def from_orbit(cls, orbit: Any, *, steps_per_period: int | None = None, variant: str | None = None,
                   abdomen: str | None = None, wind: Any = None) -> "FlappingWingPlant":
        """The plant of a :class:`~fwuav_drake.orbit.HoverOrbit`, starting at its ``X0``.

        ``variant`` other than the orbit's uses that variant's default morphology; ``abdomen``
        and ``wind`` override the orbit's model; ``steps_per_period`` defaults to the orbit's.
        """
        return cls(orbit.model(variant=variant, abdomen=abdomen, wind=wind), steps_per_period=steps_per_period or orbit.steps_per_period,
                   initial_state=orbit.X0)

    @classmethod
    def from_configuration(cls, *, variant: str = "consistent", abdomen: str | None = None, wind: Any = None,
                           steps_per_period: int = 100) -> "FlappingWingPlant":
        """The plant of the shipped hover orbit of ``variant`` (see ``default_orbit``), with
        optional abdomen mode and wind [m/s] overrides, starting at the orbit's ``X0``."""
        from ..orbit import default_orbit

        return cls.from_orbit(default_orbit(variant), steps_per_period=steps_per_period, abdomen=abdomen, wind=wind)

    def SetState(self, context: Context, X: np.ndarray) -> None:
        """Set the plant's 18-vector state in its ``context`` (validated: finite, R a rotation)."""
        Xv = validate_state(X, name="plant state")[0]
        context.SetDiscreteState(self.state_index, Xv)

    def GetState(self, context: Context) -> np.ndarray:
        """The plant's 18-vector state (a copy)."""
        return np.array(context.get_discrete_state(self.state_index).get_value())

    # ------------------------------------------------------------------ helpers
    def _deviation(self, context: Context) -> tuple[np.ndarray | None, np.ndarray | None]:
        if not self.wing_deviation_input.HasValue(context):
            return None, None
        u = self.wing_deviation_input.Eval(context)
        return u[None, 0:6], u[None, 6:12]

    def _state(self, context: Context) -> np.ndarray:
        return context.get_discrete_state(self.state_index).get_value()

    # ------------------------------------------------------------------ callbacks
    def DoCalcCrouchGrossmanStep(self, context: Context, discrete_state: DiscreteValues) -> None:
        """One CG4 step from ``t_k = context time`` with the deviation read at ``t_k``."""
        X = self._state(context)[None, :]
        delta, rate = self._deviation(context)
        with np.errstate(all="ignore"):  # divergence shows as NaN, as in the plain integrator
            X1 = crouch_grossman_step(self.model, context.get_time(), X, self.time_step, delta, rate)
        discrete_state.get_mutable_vector(self.state_index).SetFromVector(X1[0])

    def CalcBodyPose(self, context: Context, value: AbstractValue) -> None:
        body = unpack_state(self._state(context))
        value.set_value(_rigid_transform(body.R, body.x))

    def _calc_pose(self, context: Context, value: AbstractValue, part: str) -> None:
        delta = None if part == "abdomen" else self._deviation(context)[0]
        x, R, _, _ = unpack_state(self._state(context))
        Q = part_attitudes(self.model, part, context.get_time(), delta)[0]
        mu = np.asarray(getattr(self.model.morphology, _JOINTS[part]))
        value.set_value(_rigid_transform(R @ Q, x + R @ mu))

    def CalcRightWingPose(self, context: Context, value: AbstractValue) -> None:
        self._calc_pose(context, value, "right")

    def CalcLeftWingPose(self, context: Context, value: AbstractValue) -> None:
        self._calc_pose(context, value, "left")

    def CalcAbdomenPose(self, context: Context, value: AbstractValue) -> None:
        self._calc_pose(context, value, "abdomen")

    def CalcDynamicsTerms(self, context: Context, value: AbstractValue) -> None:
        """The model's :class:`~fwuav_drake.dynamics.DynamicsTerms` at the context's time, state
        and deviation (the ``dynamics_terms`` cache entry)."""
        delta, _ = self._deviation(context)
        value.set_value(self.model.terms(context.get_time(), self._state(context)[None], delta, validate=False))

    def CalcAerodynamicForces(self, context: Context, output: BasicVector) -> None:
        tr = self.dynamics_terms_cache.Eval(context)
        output.SetFromVector(np.concatenate([tr.F_R[0], tr.F_L[0], tr.M_R[0], tr.M_L[0]]))

    def CalcGeneralisedAerodynamicForces(self, context: Context, output: BasicVector) -> None:
        output.SetFromVector(self.dynamics_terms_cache.Eval(context).f_a[0])
