"""``FlappingWingPlant``: the flapping-wing model as a discrete-time Drake ``LeafSystem``.

One periodic discrete update per integration step performs one Crouch-Grossman step of
:func:`fwuav_drake.integrators.crouch_grossman_step`; no equation lives here. The plant is a
``TemplateSystem`` (``FlappingWingPlant_[T]``, ``FlappingWingPlant = FlappingWingPlant_[float]``)
for ``T`` in float and ``AutoDiffXd`` (:data:`SCALAR_TYPES`): ``ToAutoDiffXd``, ``Clone``, ``Linearize`` and ``DirectTranscription`` work. The double plant steps with the
selected backend (the compiled kernel by default); the others with
:func:`~fwuav_drake.integrators.crouch_grossman_step_scalar`, the same component core on one
state of Drake scalars.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from pydrake.common.containers import namedview
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RigidTransform_, RotationMatrix, RotationMatrix_
from pydrake.systems.framework import BasicVector_, Context, DiscreteValues, EventStatus, LeafSystem_, ValueProducer
from pydrake.systems.scalar_conversion import TemplateSystem

from ..component_constants import core_constants
from ..dynamics import acceleration_components, evaluate_dynamics
from ..integrators import crouch_grossman_step, crouch_grossman_step_scalar, validate_steps_per_period
from ..kinematics import abdomen_motion, wing_motion
from ..model import FlappingWingModel
from ..state import STATE_NAMES, STATE_SIZE, attitude_components, unpack_state, validate_state
from .event_grid import (SCALAR_TYPES, SYMBOLIC_REFUSAL, WING_DEVIATION_SIZE, crouch_grossman_steps, event_interval,
                         refuse_symbolic, validate_steps_per_event, wing_deviation_size)

__all__ = ["FlappingWingPlant", "FlappingWingPlant_", "SCALAR_TYPES", "FlappingWingState", "AppendagePoses", "appendage_poses", "part_attitudes", "WING_DEVIATION_SIZE",
           "validate_steps_per_event", "event_interval", "crouch_grossman_steps", "wing_deviation_size",
           "SYMBOLIC_REFUSAL"]

#: A named view of the plant's 18-vector state (``FlappingWingState(x).Omega_1``, ...;
#: :data:`fwuav_drake.state.STATE_NAMES`).
FlappingWingState = namedview("FlappingWingState", STATE_NAMES)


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


def _rigid_transform(R: np.ndarray, p: np.ndarray, T: type = float) -> RigidTransform:
    # The core keeps R orthogonal to round-off; skip Drake's (debug-build) validity check.
    if T is float:
        return RigidTransform(RotationMatrix.MakeUnchecked(np.asarray(R)), np.asarray(p))
    return RigidTransform_[T](RotationMatrix_[T].MakeUnchecked(np.asarray(R, dtype=object)), np.asarray(p, dtype=object))


def _scalar(v: Any) -> Any:
    """A Drake scalar or float as the component core takes it (NumPy float scalars as floats)."""
    return float(v) if isinstance(v, (float, np.floating)) else v


@TemplateSystem.define("FlappingWingPlant_", T_list=SCALAR_TYPES)
def FlappingWingPlant_(T):  # noqa: N802 (Drake's template naming)
    class Impl(LeafSystem_[T]):
        """The flapping-wing MAV as a discrete-time system stepped by the Crouch-Grossman method.

        Args:
            model: the physics (variant, abdomen mode, wind, morphology, nominal kinematics).
            steps_per_period: integration steps per flapping period, a multiple of 10
                (``dt = T / steps_per_period``).
            initial_state: default discrete state (18,); the identity attitude at rest by default.
            plan: a :class:`~fwuav_drake.systems.flight_plan.FlightPlan` instead of ``model``: each
                period flies its orbit's model at its own step ``T_p / K`` (one periodic event per
                block of the plan; the wing kinematics from phase 0 at every period start); the
                pose and force outputs use the period's model. One step per event; start at ``t = 0``.
            steps_per_event: CG4 steps per Drake event (:func:`validate_steps_per_event`): 1 (the
                default), one control segment ``K / 10`` or one period ``K``. With a period per
                event the ``wing_deviation`` input holds the ``K`` steps' rows ``[Delta_j,
                slope_j]`` (:func:`wing_deviation_size`; the schedule's output in the same mode),
                the ``wind`` input is held over the period, and ``step_states`` holds the period's
                states. With a segment per event the update
                reads ``wing_deviation`` at the segment start as ``(Delta, slope)`` and steps
                ``Delta + slope j dt`` for ``j = 0..M-1`` (what the schedule outputs step by step),
                all ``M`` steps in one call of the compiled kernel; the ``wind`` input is then
                sampled at the segment start and held over the segment; the states after every step
                of the last segment are the discrete state ``step_states`` (``M x 18``, output port
                ``step_states_output``) and their deviations ``step_deviations`` (``M x 6``).
                Results equal the per-step plant's bit for bit (step ``j`` of an event at ``t_k``
                is stepped at Drake's per-step time ``(k + j) dt``).

        Discrete state: the 18-vector ``[x, vec(R), xdot, Omega]`` of :mod:`fwuav_drake.state`
        (names: :data:`FlappingWingState`). Updates occur at ``t_k = k dt`` (Drake's periodic event
        times; ``t_k = k M dt`` with ``steps_per_event`` M); the step from ``t_k`` reads the ``wing_deviation`` input at ``t_k`` as
        ``(Delta(t_k), slope)`` and every stage ``i`` sees ``Delta + slope c_i dt``. A simulation must
        start on the step grid (``t0 = k dt``): an initialization event refuses any other start.

        Ports (handles kept as attributes):

        * input ``wing_deviation`` (12): six deviations [rad] at the step start, then six slopes
          [rad/s]. Unconnected means zero deviation (the nominal kinematics).
        * input ``wind`` (3) [m/s, inertial frame, ``e3`` down], optional: the air velocity, sampled
          at each step start and held over the step (as the deviation). Unconnected means the
          model's own wind (steady, gusts and turbulence evaluated at every stage time, as today).
        * output ``state`` (18): the discrete state (no feedthrough).
        * output ``body_pose``: ``RigidTransform`` of the thorax in the inertial frame (``e3`` down).
        * outputs ``right_wing_pose``, ``left_wing_pose``: ``RigidTransform`` of each wing frame
          (origin at the wing root) in the inertial frame, with the deviated kinematics at the
          current time.
        * output ``abdomen_pose``: ``RigidTransform`` of the abdomen frame (origin at its joint);
          the body's joint frame when the model has no abdomen.
        * output ``aerodynamic_forces`` (12): ``[F_R, F_L, M_R, M_L]`` [N, N m], each wing's
          aerodynamic force and moment about its root in its own wing frame.
        * output ``generalised_aerodynamic_forces`` (15): ``f_a`` of the model over
          ``(xdot, Omega, Omega_R, Omega_L, Omega_A)``.

        Cache entry ``dynamics_terms_cache``: the model's terms at the current context, computed
        once and shared by both force outputs.
        """

        def _construct(self, model: FlappingWingModel | None = None, *, steps_per_period: int = 100,
                       initial_state: np.ndarray | None = None, steps_per_event: int = 1,
                       plan: Any = None, converter: Any = None) -> None:
            LeafSystem_[T].__init__(self, converter)
            self.plan = plan
            if plan is not None:  # the first block's physics; each block's events step with its own
                if model is not None or int(steps_per_period) != plan.steps_per_period or steps_per_event != 1:
                    raise ValueError("a flight-plan plant takes its models and steps per period from the plan "
                                     "(give no model, its steps_per_period, one step per event)")
                model = plan.blocks[0].model
            if not isinstance(model, FlappingWingModel):
                raise TypeError(f"model must be a FlappingWingModel, got {type(model).__name__}")
            self.model = model
            self.steps_per_period = validate_steps_per_period(steps_per_period)
            self.period = model.period
            self.time_step = model.period / self.steps_per_period
            self.steps_per_event = validate_steps_per_event(steps_per_event, self.steps_per_period)
            self.event_interval = event_interval(model.period, self.steps_per_period, self.steps_per_event)
            if initial_state is None:
                X0 = np.zeros(STATE_SIZE)
                X0[3:12] = np.eye(3).reshape(9)
            else:
                X0 = validate_state(initial_state, name="initial state")[0]
            self.default_state = np.array(X0, dtype=float)
            self.state_index = self.DeclareDiscreteState(BasicVector_[T](self.default_state.tolist()))
            self.wing_deviation_input = self.DeclareVectorInputPort(
                "wing_deviation", wing_deviation_size(self.steps_per_period, self.steps_per_event))
            self.wind_input = self.DeclareVectorInputPort("wind", 3)
            self.step_states_index = self.step_states_output = None
            self.step_deviations_index = self.step_deviations_output = None
            if self.steps_per_event > 1:
                self.step_states_index = self.DeclareDiscreteState(
                    BasicVector_[T](np.tile(self.default_state, self.steps_per_event).tolist()))
                self.step_deviations_index = self.DeclareDiscreteState(6 * self.steps_per_event)
            xd = {self.xd_ticket()}
            # A state output port is computed in C++ (no Python callback per evaluation).
            self.state_output = self.DeclareStateOutputPort("state", self.state_index)
            if self.step_states_index is not None:
                self.step_states_output = self.DeclareStateOutputPort("step_states", self.step_states_index)
                self.step_deviations_output = self.DeclareStateOutputPort("step_deviations", self.step_deviations_index)
            pose = lambda: AbstractValue.Make(RigidTransform_[T]())  # noqa: E731
            self.body_pose_output = self.DeclareAbstractOutputPort(
                "body_pose", pose, self.CalcBodyPose, prerequisites_of_calc=xd)
            everything = {self.all_sources_ticket()}
            # One right-hand-side evaluation per context feeds every force output.
            self.dynamics_terms_cache = self.DeclareCacheEntry(
                "dynamics_terms", ValueProducer(allocate=lambda: AbstractValue.Make(None), calc=self.CalcDynamicsTerms),
                prerequisites_of_calc=everything)
            terms = {self.dynamics_terms_cache.ticket()}
            self.right_wing_pose_output = self.DeclareAbstractOutputPort(
                "right_wing_pose", pose, self.CalcRightWingPose, prerequisites_of_calc=everything)
            self.left_wing_pose_output = self.DeclareAbstractOutputPort(
                "left_wing_pose", pose, self.CalcLeftWingPose, prerequisites_of_calc=everything)
            self.abdomen_pose_output = self.DeclareAbstractOutputPort(
                "abdomen_pose", pose, self.CalcAbdomenPose,
                prerequisites_of_calc={self.xd_ticket(), self.time_ticket()})
            self.aerodynamic_forces_output = self.DeclareVectorOutputPort(
                "aerodynamic_forces", 12, self.CalcAerodynamicForces, prerequisites_of_calc=terms)
            self.generalised_aerodynamic_forces_output = self.DeclareVectorOutputPort(
                "generalised_aerodynamic_forces", 15, self.CalcGeneralisedAerodynamicForces,
                prerequisites_of_calc=terms)
            if plan is not None:
                for b, blk in enumerate(plan.blocks):
                    self.DeclarePeriodicDiscreteUpdateEvent(
                        blk.time_step, blk.start_time,
                        lambda context, discrete_state, b=b: self.DoCalcPlannedStep(context, discrete_state, b))
            elif self.steps_per_event == 1:
                self.DeclarePeriodicDiscreteUpdateEvent(self.time_step, 0.0, self.DoCalcCrouchGrossmanStep)
            else:
                self.DeclarePeriodicDiscreteUpdateEvent(self.event_interval, 0.0, self.DoCalcCrouchGrossmanSegment)
            self.DeclareInitializationPublishEvent(self.CheckStartTime)

        def _construct_copy(self, other: Any, converter: Any = None) -> None:
            Impl._construct(self, None if other.plan is not None else other.model,
                            steps_per_period=other.steps_per_period, initial_state=other.default_state,
                            steps_per_event=other.steps_per_event, plan=other.plan, converter=converter)

        # -------------------------------------------------------------- construction helpers
        @classmethod
        def from_orbit(cls, orbit: Any, *, steps_per_period: int | None = None, variant: str | None = None,
                       abdomen: str | None = None, wind: Any = None, steps_per_event: int = 1) -> Any:
            """The plant of a :class:`~fwuav_drake.orbit.HoverOrbit`, starting at its ``X0``.

            ``variant`` other than the orbit's uses that variant's default morphology; ``abdomen``
            and ``wind`` override the orbit's model; ``steps_per_period`` defaults to the orbit's.
            """
            return cls(orbit.model(variant=variant, abdomen=abdomen, wind=wind),
                       steps_per_period=steps_per_period or orbit.steps_per_period, initial_state=orbit.X0,
                       steps_per_event=steps_per_event)

        @classmethod
        def from_configuration(cls, *, variant: str = "consistent", abdomen: str | None = None, wind: Any = None,
                               steps_per_period: int = 100) -> Any:
            """The plant of the shipped hover orbit of ``variant`` (see ``default_orbit``), with
            optional abdomen mode and wind [m/s] overrides, starting at the orbit's ``X0``."""
            from ..orbit import default_orbit

            return cls.from_orbit(default_orbit(variant), steps_per_period=steps_per_period, abdomen=abdomen,
                                  wind=wind)

        def SetState(self, context: Context, X: np.ndarray) -> None:
            """Set the plant's 18-vector state in its ``context`` (validated: finite, R a rotation)."""
            if T is float:
                X = validate_state(X, name="plant state")[0]
            context.SetDiscreteState(self.state_index, X)

        def GetState(self, context: Context) -> np.ndarray:
            """The plant's 18-vector state (a copy)."""
            return np.array(self._state(context))

        def GetStateView(self, context: Context) -> Any:
            """The state as a :data:`FlappingWingState` (a copy, entries by name)."""
            return FlappingWingState(self.GetState(context))

        # -------------------------------------------------------------- helpers
        def _deviation(self, context: Context) -> tuple[np.ndarray | None, np.ndarray | None]:
            if not self.wing_deviation_input.HasValue(context):
                return None, None
            u = self.wing_deviation_input.Eval(context)
            return u[None, 0:6], u[None, 6:12]

        def _wind(self, context: Context) -> np.ndarray | None:
            return self.wind_input.Eval(context) if self.wind_input.HasValue(context) else None

        def _state(self, context: Context) -> np.ndarray:
            v = context.get_discrete_state(self.state_index)
            return v.get_value() if T is float else v.CopyToVector()  # object arrays cannot be referenced

        def _time(self, context: Context) -> float:
            t = context.get_time()
            return float(t) if T is float else float(t.value() if hasattr(t, "value") else t.Evaluate())

        # -------------------------------------------------------------- callbacks
        def _physics(self, context: Context) -> tuple[FlappingWingModel, float]:
            """(model, kinematics time [s]) at the context's time: the plan's block model and the
            time from the period start, or the plant's model and the context time."""
            if self.plan is None:
                return self.model, self._time(context)
            where = self.plan.locate(self._time(context))
            return self.plan.blocks[where.block].model, where.phase_time

        def CheckStartTime(self, context: Context) -> None:
            """Refuse a simulation that starts off the event grid (its first step would be shifted)."""
            t = self._time(context)
            if self.plan is not None:
                self.plan.check_start("FlappingWingPlant", t)
                return
            k = round(t / self.event_interval)
            if abs(t - k * self.event_interval) > 1e-9 * self.event_interval:
                if self.steps_per_event == self.steps_per_period:  # one event per period
                    raise ValueError(f"FlappingWingPlant: start time {t:.9g} s is not a period boundary p T (T = "
                                     f"{self.period:.9g} s; one event per period, steps_per_event = {self.steps_per_event})")
                grid = "step grid k dt" if self.steps_per_event == 1 else f"event grid k {self.steps_per_event} dt"
                raise ValueError(f"FlappingWingPlant: start time {t:.9g} s is not on the {grid} "
                                 f"(dt = {self.time_step:.9g} s)")

        def DoCalcCrouchGrossmanStep(self, context: Context, discrete_state: DiscreteValues) -> None:
            """One CG4 step from ``t_k = context time`` with the deviation (and wind) read at ``t_k``."""
            delta, rate = self._deviation(context)
            wind = self._wind(context)
            if T is float:
                X = self._state(context)[None, :]
                with np.errstate(all="ignore"):  # divergence shows as NaN, as in the plain integrator
                    X1 = crouch_grossman_step(self.model, context.get_time(), X, self.time_step, delta, rate,
                                              wind=wind)[0]
            else:
                X1 = crouch_grossman_step_scalar(self.model, self._time(context), self._state(context), self.time_step,
                                                 None if delta is None else delta[0], None if rate is None else rate[0],
                                                 wind)
            discrete_state.get_mutable_vector(self.state_index).SetFromVector(X1)

        def DoCalcPlannedStep(self, context: Context, discrete_state: DiscreteValues, block: int) -> EventStatus:
            """One CG4 step of a flight plan's ``block`` (nothing at an event time outside it): the
            block's model and step, from the period's phase time ``j h`` (module ``flight_plan``)."""
            where = self.plan.locate(self._time(context), block)
            if where is None:
                return EventStatus.DidNothing()
            blk = self.plan.blocks[block]
            delta, rate = self._deviation(context)
            wind = self._wind(context)
            if T is float:
                with np.errstate(all="ignore"):  # divergence shows as NaN, as in the plain integrator
                    X1 = crouch_grossman_step(blk.model, where.phase_time, self._state(context)[None, :], blk.time_step,
                                              delta, rate, wind=wind)[0]
            else:
                X1 = crouch_grossman_step_scalar(blk.model, where.phase_time, self._state(context), blk.time_step,
                                                 None if delta is None else delta[0], None if rate is None else rate[0],
                                                 wind)
            discrete_state.get_mutable_vector(self.state_index).SetFromVector(X1)
            return EventStatus.Succeeded()

        def _event_deviations(self, context: Context) -> tuple[np.ndarray | None, np.ndarray | None]:
            """``(Delta_j, slope_j)`` (M, 6) each of the event's ``M`` steps, or (None, None): the
            input's rows with one event per period, else ``Delta + slope j dt`` from the input at
            the event start (the schedule's arithmetic, linear within a segment)."""
            if not self.wing_deviation_input.HasValue(context):
                return None, None
            u = self.wing_deviation_input.Eval(context)
            M, h = self.steps_per_event, self.time_step
            if M == self.steps_per_period:
                rows = np.reshape(u, (M, WING_DEVIATION_SIZE))
                return rows[:, 0:6], rows[:, 6:12]
            delta, rate = u[None, 0:6], u[None, 6:12]
            return delta + rate * (np.arange(M) * h)[:, None], np.repeat(rate, M, axis=0)

        def DoCalcCrouchGrossmanSegment(self, context: Context, discrete_state: DiscreteValues) -> None:
            """``steps_per_event`` CG4 steps from ``t_k``, step ``j`` at Drake's per-step time
            ``(k + j) dt`` with the event's deviations (:meth:`_event_deviations`) and the wind read
            at ``t_k``."""
            D, R = self._event_deviations(context)
            wind = self._wind(context)
            M, h = self.steps_per_event, self.time_step
            k = round(self._time(context) / h)
            if T is float:
                with np.errstate(all="ignore"):  # divergence shows as NaN, as in the plain integrator
                    Xs = crouch_grossman_steps(self.model, 0.0, self._state(context)[None, :], h, M, D, R,
                                               wind=None if wind is None else np.asarray(wind), first_step=k)[0]
                # write through the vectors' NumPy views (cheaper than SetFromVector, once per event)
                discrete_state.get_mutable_vector(self.state_index).get_mutable_value()[:] = Xs[-1]
                discrete_state.get_mutable_vector(self.step_states_index).get_mutable_value()[:] = Xs.reshape(-1)
                discrete_state.get_mutable_vector(self.step_deviations_index).get_mutable_value()[:] = (
                    0.0 if D is None else D.reshape(-1))
                return
            X, Xs = self._state(context), []
            for j in range(M):
                X = crouch_grossman_step_scalar(self.model, (k + j) * h, X, h, None if D is None else D[j],
                                                None if R is None else R[j], wind)
                Xs.append(X)
            Xs = np.array(Xs, dtype=object)
            discrete_state.get_mutable_vector(self.state_index).SetFromVector(Xs[-1])
            discrete_state.get_mutable_vector(self.step_states_index).SetFromVector(np.reshape(Xs, -1))
            discrete_state.get_mutable_vector(self.step_deviations_index).SetFromVector(
                np.zeros(6 * M) if D is None else np.reshape(D, -1))

        def CalcBodyPose(self, context: Context, value: AbstractValue) -> None:
            X = self._state(context)
            value.set_value(_rigid_transform(np.reshape(X[3:12], (3, 3)).T, X[0:3], T))

        def _calc_pose(self, context: Context, value: AbstractValue, part: str) -> None:
            delta = None if part == "abdomen" else self._deviation(context)[0]
            X = self._state(context)
            x, R = X[0:3], np.reshape(X[3:12], (3, 3)).T
            model, t = self._physics(context)
            mu = np.asarray(getattr(model.morphology, _JOINTS[part]))
            if T is float:
                Q = part_attitudes(model, part, t, delta)[0]
            else:
                Q = _attitude_of(model, part, t, X, None if delta is None else delta[0])
            value.set_value(_rigid_transform(R @ Q, x + R @ mu, T))

        def CalcRightWingPose(self, context: Context, value: AbstractValue) -> None:
            self._calc_pose(context, value, "right")

        def CalcLeftWingPose(self, context: Context, value: AbstractValue) -> None:
            self._calc_pose(context, value, "left")

        def CalcAbdomenPose(self, context: Context, value: AbstractValue) -> None:
            self._calc_pose(context, value, "abdomen")

        def CalcDynamicsTerms(self, context: Context, value: AbstractValue) -> None:
            """The model's :class:`~fwuav_drake.dynamics.DynamicsTerms` at the context's time, state,
            deviation and wind (the ``dynamics_terms`` cache entry)."""
            delta, _ = self._deviation(context)
            wind = self._wind(context)
            X = self._state(context)[None]
            model, t = self._physics(context)
            if T is float:
                value.set_value(model.terms(t, X, delta, validate=False, wind=wind))
                return
            X = np.array([[_scalar(v) for v in X[0]]], dtype=object)
            wind = None if wind is None else [_scalar(v) for v in wind]
            value.set_value(evaluate_dynamics(model, t, X, delta, wind=wind))

        def CalcAerodynamicForces(self, context: Context, output: Any) -> None:
            tr = self.dynamics_terms_cache.Eval(context)
            output.SetFromVector(np.concatenate([tr.F_R[0], tr.F_L[0], tr.M_R[0], tr.M_L[0]]))

        def CalcGeneralisedAerodynamicForces(self, context: Context, output: Any) -> None:
            output.SetFromVector(self.dynamics_terms_cache.Eval(context).f_a[0])

    return Impl


def _attitude_of(model: FlappingWingModel, part: str, t: float, X: np.ndarray, delta: np.ndarray | None) -> np.ndarray:
    """``Q`` (3,3) of ``part`` on Drake scalars (the deviations may carry derivatives): the
    component core's own kinematics, as the dynamics evaluates them."""
    consts = core_constants(model).scalar
    c = [_scalar(v) for v in X]
    d = None if delta is None else tuple(_scalar(v) for v in delta)
    _, parts = acceleration_components(consts, t, attitude_components(c), tuple(c[12:15]), tuple(c[15:18]), d, want=True)
    if part == "abdomen" and not consts.has_abdomen:
        return np.eye(3)
    Q = parts.groups[{"right": 0, "left": 1, "abdomen": 2}[part]][0]
    return np.array(Q, dtype=object).reshape(3, 3)


refuse_symbolic(FlappingWingPlant_, "FlappingWingPlant")

#: The double plant (``FlappingWingPlant_[float]``).
FlappingWingPlant = FlappingWingPlant_[None]
