"""``PeriodicPolicyController``: decides the 60 slopes once per flapping period from the measured
state, with any policy callable (zero, constant schedule, MPC expert, learned network)."""
from __future__ import annotations

from typing import Any

import numpy as np
from pydrake.systems.framework import Context, EventStatus, LeafSystem_, State
from pydrake.systems.scalar_conversion import TemplateSystem

from ..closed_loop_period import state_in_orbit_frame
from ..integrators import N_SEGMENTS, validate_steps_per_period
from ..measurement_noise import NOISE_KINDS, MeasurementNoise, measured_states, period_noise
from ..slope_policies import N_SLOPES, SlopePolicy, policy_name, policy_state, postprocess_slopes, slope_bound as default_slope_bound
from ..state import STATE_SIZE
from ..tracking import normalised_error
from .plant import SCALAR_TYPES, event_interval, validate_steps_per_event
from .schedule import check_period_start, step_index, time_value

__all__ = ["PeriodicPolicyController", "PeriodicPolicyController_", "NOISE_KINDS", "check_policy_belongs"]


def check_policy_belongs(policy: Any, *, variant: str, orbit: Any = None) -> None:
    """Refuse, in one line, a policy recorded for another model variant or orbit than the one it
    would fly (a learned policy records its ``variant`` and its orbit's fingerprint ``orbit``, or
    declares the orbits it flies by ``orbit_refusal(orbit)``: None, or why not, e.g. an orbit outside
    a conditioned policy's envelope): the one check of :func:`~fwuav_drake.systems.build_closed_loop`
    and of the controller."""
    trained_for = getattr(policy, "variant", None)
    if isinstance(trained_for, str) and trained_for != variant:
        raise ValueError(f"policy {policy_name(policy)} was trained for the {trained_for!r} model variant, "
                         f"the plant is {variant!r}")
    refusal = getattr(policy, "orbit_refusal", None)
    if orbit is not None and callable(refusal):
        why = refusal(orbit)
        if why is not None:
            raise ValueError(f"policy {policy_name(policy)} does not fly the orbit given: {why}")
    stored = getattr(policy, "orbit", None)
    if orbit is not None and isinstance(stored, dict) and stored:
        from ..orbit import describe_orbit_mismatch

        mismatch = describe_orbit_mismatch(stored, orbit.fingerprint())
        if mismatch is not None:
            raise ValueError(f"policy {policy_name(policy)} was trained on another orbit than the one given: {mismatch}")


def _seed_from(rng: np.random.Generator | int | None) -> int | None:
    if rng is None:
        return None
    if isinstance(rng, np.random.Generator):
        return int(rng.integers(2**63 - 1))
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        return int(rng)
    raise TypeError(f"rng must be a numpy Generator, an int seed or None, got {type(rng).__name__}")


class _PeriodicPolicyControllerBody:
    """Once per period, at its first step, measures the state and calls a policy for 60 slopes.

    Args:
        policy: callable mapping normalised errors (B,12) to slopes (B,60) [rad/s]; a policy
            with ``wants_state = True`` receives measured states (B,18) instead, one with a
            controller state (:func:`~fwuav_drake.slope_policies.policy_state`) its
            ``policy_input(e, z)``, ``z`` held as discrete state and updated at each decision.
        reference_state: the orbit's phase-0 state ``X_d`` (18,) (default: ``orbit.X0``).
        scales: perturbation scales ``PV`` (12,) [m, rad, m/s, rad/s] (default: ``orbit.scales``).
        orbit: the orbit tracked, or None (a fixed ``reference_state``). On a moving orbit the
            decision of period ``p`` compares against ``orbit.desired_state(p T_orbit)``, the
            position advancing at the orbit's velocity (:meth:`reference_at`), and a policy with
            ``wants_state = True`` sees the state in the orbit's phase-0 frame
            (:func:`~fwuav_drake.closed_loop_period.state_in_orbit_frame`); a hover is unchanged.
        period: the plant's flapping period ``T`` [s], the decision clock (once per stroke);
            steps_per_period: the plant's steps per period.
        steps_per_event: the plant's steps per event (1, ``K / 10`` or ``K``: the decision is then
            checked once per control segment, or made at every event, once per period, instead of
            once per step).
        zero_sum_projection: project the slopes onto per-channel zero sum before applying.
        clip_slopes: clip the applied slopes to ``|slope| <= slope_bound``.
        slope_bound: [rad/s]; ``0.5 f`` by default.
        noise: None, ``"radial"`` (bounded radial-uniform per 3-block, the reference's noise test)
            or ``"gaussian"`` (independent normal per component): the core's
            :class:`~fwuav_drake.measurement_noise.MeasurementNoise`, drawn in normalised units,
            scaled by ``noise_scale * PV`` and applied to the *measured* state only
            (``x, xdot, Omega`` additively, ``R exp(hat(dtheta))``).
        noise_scale: noise size in normalised units (positive; 1e-3 by default).
        rng: numpy ``Generator`` or int seed for the noise. The noise of period ``p`` is drawn from
            ``default_rng((seed, p))`` (:func:`~fwuav_drake.measurement_noise.period_noise`), so a run is
            reproducible, independent of restarts, and sees the noise of the batched period
            :func:`fwuav_drake.closed_loop_period.advance_period` with ``noise_seeds=[seed]``.

    Ports: input ``state`` (18); outputs ``slopes`` (60, applied, segment-major) [rad/s],
    ``raw_slopes`` (60, the policy's output), ``policy_error`` (12, the normalised error the
    decision was made from, noise included) and, for a policy with a controller state only,
    ``policy_state`` (n, the ``z`` the decision saw). All outputs come from discrete state.

    The decision is an *unrestricted* periodic update at the plant's step times (gated to the
    first step of each period). Drake's simulator runs unrestricted updates before the discrete
    updates of the same instant, so the slopes decided from ``X(t_pK)`` drive the step from
    ``t_pK`` itself: no one-period delay.

    A ``TemplateSystem`` (``PeriodicPolicyController_[T]``, float and ``AutoDiffXd``;
    :meth:`_decide_on_scalars`); a simulation must start at a period boundary (an initialization
    event refuses any other start in one line).
    """

    def __init__(
        self,
        *,
        policy: SlopePolicy,
        reference_state: np.ndarray | None = None,
        scales: np.ndarray | None = None,
        period: float,
        orbit: Any = None,
        steps_per_period: int = 100,
        zero_sum_projection: bool = True,
        clip_slopes: bool = True,
        slope_bound: float | None = None,
        noise: str | None = None,
        noise_scale: float = 1e-3,
        rng: np.random.Generator | int | None = None,
        steps_per_event: int = 1,
        converter: Any = None,
    ) -> None:
        super().__init__(converter)  # LeafSystem_[T] (the template's Impl below)
        if not callable(policy):
            raise TypeError(f"policy must be callable, got {type(policy).__name__}")
        self.policy = policy
        self.policy_label = policy_name(policy)
        self.wants_state = bool(getattr(policy, "wants_state", False))
        self.policy_state = policy_state(policy)
        if orbit is None and (reference_state is None or scales is None):
            raise ValueError("give the orbit tracked (orbit=) or its reference_state and scales")
        X_d = np.asarray(orbit.X0 if reference_state is None else reference_state, dtype=float)
        if X_d.shape != (STATE_SIZE,) or not np.all(np.isfinite(X_d)):
            raise ValueError(f"reference_state must be a finite 18-vector, got shape {X_d.shape}")
        if orbit is not None and not np.array_equal(X_d, orbit.X0):
            raise ValueError("reference_state differs from the orbit's X0: give one of them")
        self.reference_state = X_d
        self.orbit = orbit
        scales = orbit.scales if scales is None else scales
        normalised_error(X_d, X_d, scales)  # validates the scales
        self.scales = np.asarray(scales, dtype=float)
        T = float(period)
        if not (np.isfinite(T) and T > 0):
            raise ValueError(f"period must be positive and finite, got {period!r}")
        self.period, self.steps_per_period = T, validate_steps_per_period(steps_per_period)
        self.time_step = T / self.steps_per_period
        self.steps_per_event = validate_steps_per_event(steps_per_event, self.steps_per_period)
        self.zero_sum_projection = bool(zero_sum_projection)
        self.clip_slopes = bool(clip_slopes)
        self.slope_bound = default_slope_bound(1.0 / T) if slope_bound is None else float(slope_bound)
        if not (np.isfinite(self.slope_bound) and self.slope_bound > 0):
            raise ValueError(f"slope_bound must be positive, got {slope_bound!r}")
        if noise is not None and noise not in NOISE_KINDS:
            raise ValueError(f"unknown noise model {noise!r}; expected None or one of {NOISE_KINDS}")
        self.noise_model = None if noise is None else MeasurementNoise(kind=noise, scale=float(noise_scale))
        self.noise, self.noise_scale = noise, float(noise_scale)
        self.noise_seed = _seed_from(rng)
        if noise is not None and self.noise_seed is None:
            raise ValueError("measurement noise needs an explicit rng (numpy Generator or int seed)")

        self.slopes_index = self.DeclareDiscreteState(N_SLOPES)
        self.raw_slopes_index = self.DeclareDiscreteState(N_SLOPES)
        self.policy_error_index = self.DeclareDiscreteState(12)
        self.policy_state_index = self.policy_state_output = None
        if self.policy_state is not None:
            self.policy_state_index = self.DeclareDiscreteState(self.policy_state.initial(1)[0])
        self.state_input = self.DeclareVectorInputPort("state", STATE_SIZE)
        # State output ports are computed in C++ (no Python callback per evaluation).
        self.slopes_output = self.DeclareStateOutputPort("slopes", self.slopes_index)
        self.raw_slopes_output = self.DeclareStateOutputPort("raw_slopes", self.raw_slopes_index)
        self.policy_error_output = self.DeclareStateOutputPort("policy_error", self.policy_error_index)
        if self.policy_state is not None:
            self.policy_state_output = self.DeclareStateOutputPort("policy_state", self.policy_state_index)
        self.DeclarePeriodicUnrestrictedUpdateEvent(event_interval(T, self.steps_per_period, self.steps_per_event), 0.0,
                                                    self.DoCalcPolicyDecision)
        self.DeclareInitializationPublishEvent(
            lambda context: check_period_start("PeriodicPolicyController", context, self.period))

    @classmethod
    def from_orbit(cls, orbit: Any, *, policy: SlopePolicy, steps_per_period: int | None = None,
                   period: float | None = None, **options: Any) -> "PeriodicPolicyController":
        """A controller tracking ``orbit`` (its ``X0`` and ``scales``); ``options`` as in the constructor.

        ``period``: the plant's actual stroke [s] (default the orbit's), for a plant whose wings beat
        at another frequency (``fwuav_drake.disturbances``): the controller then decides once per
        actual stroke, while its slope bound stays ``0.5 f`` of the orbit unless ``slope_bound`` is given."""
        check_policy_belongs(policy, variant=orbit.variant, orbit=orbit)
        T = orbit.period if period is None else float(period)
        if T != orbit.period and options.get("slope_bound") is None:
            options = {**options, "slope_bound": default_slope_bound(orbit.frequency)}
        return cls(policy=policy, orbit=orbit, period=T, steps_per_period=steps_per_period or orbit.steps_per_period,
                   **options)

    def reference_at(self, period_index: int) -> np.ndarray:
        """The desired state ``X_d`` (18,) the decision of period ``period_index`` compares against:
        ``orbit.desired_state(p T_orbit)`` on a moving orbit (the orbit's own method; at the orbit's
        phase of the plant's stroke, as :meth:`ClosedLoop.weighted_errors`), ``reference_state`` else."""
        if self.orbit is None or not self.orbit.is_moving:
            return self.reference_state
        return self.orbit.desired_state(int(period_index) * self.orbit.period)

    def policy_state_input(self, X: np.ndarray, period_index: int) -> np.ndarray:
        """What a policy with ``wants_state = True`` sees of the measured state ``X`` (18,) at the start
        of period ``period_index``: the state in the orbit's phase-0 frame (``X`` itself on a hover)."""
        if self.orbit is None:
            return X
        return state_in_orbit_frame(X, self.orbit, int(period_index) * self.orbit.period)

    # ------------------------------------------------------------------ the decision
    def measurement_noise(self, period_index: int) -> np.ndarray:
        """The normalised noise (12,) added to the measurement of period ``period_index``."""
        if self.noise_model is None:
            return np.zeros(12)
        return period_noise(self.noise_model, self.noise_seed, period_index)

    def measured_state(self, X: np.ndarray, period_index: int) -> np.ndarray:
        """The measured state (18,) of the true state ``X`` (18,): with the noise of period
        ``period_index`` when the controller has noise."""
        X = np.asarray(X, dtype=float)
        if self.noise_model is None:
            return X
        return measured_states(X[None], self.noise_model, [self.noise_seed], period_index, self.scales)[0]

    def decide(self, X: np.ndarray, period_index: int, time: float = float("nan"),
               policy_state: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(normalised error (12,), raw slopes (60,), applied slopes (60,))`` for the measured
        state ``X`` (18,) at the start of period ``period_index``; raises ``ValueError`` naming the
        period and the policy if the policy's output is malformed. A policy with a
        controller state needs ``policy_state``, already updated with this period's error (the
        periodic update does that first)."""
        X = np.asarray(X, dtype=float)
        if not np.all(np.isfinite(X)):  # diverged: no decision; NaN propagates as in the integrator
            nan = np.full(N_SLOPES, np.nan)
            return np.full(12, np.nan), nan, nan
        X = self.measured_state(X, period_index)
        err = normalised_error(X, self.reference_at(period_index), self.scales)
        if self.policy_state is not None:
            if policy_state is None:
                raise ValueError(f"policy {self.policy_label!r} has a controller state: decide needs it")
            inp = self.policy_state.policy_input(err[None, :], np.asarray(policy_state, dtype=float).reshape(1, -1))
        else:
            inp = self.policy_state_input(X, period_index)[None, :] if self.wants_state else err[None, :]
        where = f"at period {period_index} (t = {time:.6g} s)"
        try:
            out = self.policy(inp)
        except Exception as exc:
            raise RuntimeError(f"policy {self.policy_label!r} failed {where}: {exc}") from exc
        if hasattr(out, "detach"):  # a torch tensor
            out = out.detach().cpu().numpy()
        try:
            raw = np.asarray(out, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"policy {self.policy_label!r} returned a non-numeric {type(out).__name__} {where}") from None
        if raw.shape not in ((1, N_SLOPES), (N_SLOPES,)):
            raise ValueError(f"policy {self.policy_label!r} returned shape {raw.shape} {where}; "
                             f"expected (1, {N_SLOPES}) for an input of shape {inp.shape}")
        raw = raw.reshape(N_SLOPES)
        if not np.all(np.isfinite(raw)):
            bad = np.flatnonzero(~np.isfinite(raw))
            raise ValueError(f"policy {self.policy_label!r} returned non-finite slopes {where} "
                             f"(entries {bad.tolist()[:10]})")
        applied = postprocess_slopes(raw, bound=self.slope_bound, zero_sum_projection=self.zero_sum_projection,
                                     clip=self.clip_slopes)
        return err, raw, applied

    def DoCalcPolicyDecision(self, context: Context, state: State) -> EventStatus:
        """At the first step of each period: measure, call the policy, store the slopes."""
        k = step_index(time_value(context), self.time_step)
        if k % self.steps_per_period:
            return EventStatus.DidNothing()
        X = self.state_input.Eval(context)
        p = k // self.steps_per_period
        if self.scalar_type is not float:
            err, raw, applied = self._decide_on_scalars(X, p)
            state.get_mutable_discrete_state(self.policy_error_index).SetFromVector(err)
            state.get_mutable_discrete_state(self.raw_slopes_index).SetFromVector(raw)
            state.get_mutable_discrete_state(self.slopes_index).SetFromVector(applied)
            return EventStatus.Succeeded()
        z = None
        if self.policy_state is not None:  # z_k from z_{k-1} and this period's (measured) error
            z_prev = context.get_discrete_state(self.policy_state_index).get_value()
            err = normalised_error(self.measured_state(X, p), self.reference_at(p), self.scales)
            z = self.policy_state.update(z_prev[None, :], err[None, :])[0]
            state.get_mutable_discrete_state(self.policy_state_index).SetFromVector(z)
        err, raw, applied = self.decide(X, p, context.get_time(), policy_state=z)
        state.get_mutable_discrete_state(self.policy_error_index).SetFromVector(err)
        state.get_mutable_discrete_state(self.raw_slopes_index).SetFromVector(raw)
        state.get_mutable_discrete_state(self.slopes_index).SetFromVector(applied)
        return EventStatus.Succeeded()

    def _decide_on_scalars(self, X: np.ndarray, period_index: int) -> tuple:
        """:meth:`decide` on Drake scalars (``AutoDiffXd``): the error and the
        applied slopes carry the derivatives of the policy, which must take an object array (e.g. a
        NumPy gain ``e @ K.T``); a policy marked ``input_independent`` (the zero and constant
        schedules) is called on the values, its slopes constants."""
        if self.noise_model is not None or self.policy_state is not None:
            raise ValueError(f"PeriodicPolicyController: a decision on {self.scalar_type.__name__} needs a controller "
                             "without measurement noise or a policy state")
        values = np.array([float(v.value()) if hasattr(v, "value") else float(v.Evaluate()) for v in X])
        err_v, raw_v, applied_v = self.decide(values, period_index)
        err = normalised_error(np.asarray(X, dtype=object), self.reference_at(period_index), self.scales)
        if getattr(self.policy, "input_independent", False):
            return err, raw_v, applied_v
        try:
            raw = np.asarray(self.policy(err[None, :]), dtype=object).reshape(N_SLOPES)
        except Exception as exc:
            raise ValueError(f"policy {self.policy_label!r} does not take {self.scalar_type.__name__} inputs at period "
                             f"{period_index} ({type(exc).__name__}: {exc})") from None
        return err, raw, _applied_on_scalars(raw, raw_v, applied_v, self)


def _applied_on_scalars(raw: np.ndarray, raw_values: np.ndarray, applied_values: np.ndarray, c: Any) -> np.ndarray:
    """The applied slopes of ``raw`` (Drake scalars) where the post-processing is linear: the
    zero-sum projection (or the identity) inside the slope bound; at the bound it is refused."""
    if c.zero_sum_projection:
        seg, seg_v = raw.reshape(N_SEGMENTS, -1), raw_values.reshape(N_SEGMENTS, -1)
        linear = (seg - seg.mean(axis=0, keepdims=True)).reshape(N_SLOPES)
        linear_values = (seg_v - seg_v.mean(axis=0, keepdims=True)).reshape(N_SLOPES)
    else:
        linear, linear_values = raw, raw_values
    if c.clip_slopes and np.max(np.abs(linear_values)) >= c.slope_bound:
        raise ValueError(f"policy {c.policy_label!r}: the slopes reach the bound {c.slope_bound:.6g} rad/s, where the "
                         "clipped projection has no derivative; convert a controller with clip_slopes=False")
    return linear


@TemplateSystem.define("PeriodicPolicyController_", T_list=SCALAR_TYPES)
def PeriodicPolicyController_(T):  # noqa: N802 (Drake's template naming)
    class Impl(_PeriodicPolicyControllerBody, LeafSystem_[T]):
        __doc__ = _PeriodicPolicyControllerBody.__doc__
        scalar_type = T

        def _construct(self, converter: Any = None, **options: Any) -> None:
            if isinstance(options.get("rng"), np.random.Generator):  # a copy must draw the same noise
                options["rng"] = _seed_from(options["rng"])
            _PeriodicPolicyControllerBody.__init__(self, converter=converter, **options)
            self._options = options  # the constructor's arguments, for Clone and scalar conversion

        def _construct_copy(self, other: Any, converter: Any = None) -> None:
            _PeriodicPolicyControllerBody.__init__(self, converter=converter, **other._options)
            self._options = other._options

    return Impl


#: The double controller (``PeriodicPolicyController_[float]``).
PeriodicPolicyController = PeriodicPolicyController_[None]
