"""``WingDeviationSchedule``: the continuous, piecewise-linear deviation ``Delta(t)`` of
``model.md`` section 8, from 60 slopes per flapping period; and ``SlopeSequenceSource``, an
open-loop source of per-period slopes.

Timing (the subtle part). All systems here update at Drake's periodic event times
``t_k = k dt`` (``dt = T / K``, offset 0), the plant's step times. Drake computes all discrete
updates at one time from the pre-update state of all systems, so what the plant reads at
``t_k`` must be a function of the schedule's state *before* its own update at ``t_k``. The
schedule's state therefore describes step ``k``:

* ``slope_sum`` (6): the sum of the slopes of all segments completed before step ``k`` (since
  ``t = 0``), so ``Delta`` at the start of the current segment is ``delta0 + (T/10) slope_sum``;
* ``held_slopes`` (60): the slopes of the current period, latched at its first step.

At the first step of a period (``k mod K == 0``) the output reads the ``slopes`` input directly
(feedthrough) and the update latches it: a controller that decides at the period start with an
*unrestricted* update (which Drake's simulator runs before the discrete updates of the same
instant) thus drives the very step that starts the period. The output at ``t_k`` is
``[Delta(t_k), slope]`` with ``Delta(t_k) = delta0 + (T/10) slope_sum + slope (j dt)``, ``j`` the
step within the segment: exactly the arithmetic of
:func:`fwuav_drake.integrators.deviation_from_slopes`.
"""
from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector, BasicVector_, Context, DiscreteValues, LeafSystem, LeafSystem_
from pydrake.systems.scalar_conversion import TemplateSystem

from ..integrators import N_SEGMENTS, validate_steps_per_period
from ..slope_policies import N_CHANNELS, N_SLOPES
from .plant import (SCALAR_TYPES, WING_DEVIATION_SIZE, event_interval, refuse_symbolic, validate_steps_per_event,
                    wing_deviation_size)

__all__ = ["WingDeviationSchedule", "WingDeviationSchedule_", "SlopeSequenceSource", "step_index", "time_value",
           "check_period_start"]


def step_index(time: float, time_step: float) -> int:
    """The integration step ``k`` of an event time ``t_k = k dt`` (robust to round-off)."""
    return int(round(time / time_step))


def time_value(context: Context) -> float:
    """The context's time [s] as a float, for contexts of any scalar type (the event clock)."""
    t = context.get_time()
    if isinstance(t, float):
        return t
    return float(t.value()) if hasattr(t, "value") else float(t.Evaluate())


def check_period_start(system: str, context: Context, period: float) -> None:
    """Refuse, in one line, a simulation of ``system`` that starts off a period boundary: its
    per-period state (latched slopes, decisions) is defined only from a period start."""
    t = time_value(context)
    p = round(t / period)
    if abs(t - p * period) > 1e-9 * period:
        raise ValueError(f"{system}: start time {t:.9g} s is not a period boundary p T (T = {period:.9g} s); "
                         "start a simulation at a multiple of the period")


def _check_grid(period: float, steps_per_period: int) -> tuple[float, int]:
    T = float(period)
    if not (np.isfinite(T) and T > 0):
        raise ValueError(f"period must be positive and finite, got {period!r}")
    return T, validate_steps_per_period(steps_per_period)


@TemplateSystem.define("WingDeviationSchedule_", T_list=SCALAR_TYPES)
def WingDeviationSchedule_(T):  # noqa: N802 (Drake's template naming)
    class Impl(LeafSystem_[T]):
        """Holds the 60 slopes of the current period and outputs ``[Delta(t), slope(t)]``.

        Args:
            period: flapping period ``T`` [s] (the plant's ``model.period``).
            steps_per_period: the plant's steps per period ``K`` (a multiple of 10).
            delta0: deviation at ``t = 0`` [rad] (6,), zero by default.
            plan: a :class:`~fwuav_drake.systems.flight_plan.FlightPlan` instead of ``period``: each
                period at its own step ``T_p / K``, the knot ``Delta`` of the period start held as
                discrete state (``knot``, folded at every period end; one step per event).
            steps_per_event: the plant's steps per event, 1, ``K / 10`` or ``K``
                (:func:`~fwuav_drake.systems.plant.validate_steps_per_event`); with a segment per
                event the schedule updates once per segment, at its start; with a period per event
                once per period, and ``wing_deviation`` holds the period's ``K`` rows ``[Delta_j,
                slope_j]`` (:meth:`period_rows`).

        Ports:

        * input ``slopes`` (60) [rad/s], segment-major; sampled at each period's first step and held
          for the period. Unconnected means zero slopes.
        * output ``wing_deviation`` (12): ``Delta(t_k)`` [rad] (6) and the slope of the segment
          containing ``t_k`` [rad/s] (6); connect it to the plant's ``wing_deviation`` input.

        With zero-sum slopes per channel, ``Delta`` returns to ``delta0`` at every period end. A
        ``TemplateSystem`` (float, ``AutoDiffXd``); a simulation must start at a
        period boundary (an initialization event refuses any other start in one line).
        """

        def _construct(self, *, period: float | None = None, steps_per_period: int = 100,
                       delta0: np.ndarray | None = None, steps_per_event: int = 1, plan=None, converter=None) -> None:
            LeafSystem_[T].__init__(self, converter)
            self.plan = plan
            if plan is not None:
                if period is not None or int(steps_per_period) != plan.steps_per_period or steps_per_event != 1:
                    raise ValueError("a flight-plan schedule takes its periods and steps per period from the plan "
                                     "(give no period, its steps_per_period, one step per event)")
                period = plan.blocks[0].period
            self.period, self.steps_per_period = _check_grid(period, steps_per_period)
            self.time_step = self.period / self.steps_per_period
            self.segment_duration = self.period / N_SEGMENTS
            self.steps_per_segment = self.steps_per_period // N_SEGMENTS
            self.steps_per_event = validate_steps_per_event(steps_per_event, self.steps_per_period)
            d0 = np.zeros(N_CHANNELS) if delta0 is None else np.array(delta0, dtype=float)
            if d0.shape != (N_CHANNELS,) or not np.all(np.isfinite(d0)):
                raise ValueError(f"delta0 must be {N_CHANNELS} finite deviations [rad], got {delta0!r}")
            self.delta0 = d0
            self.slope_sum_index = self.DeclareDiscreteState(N_CHANNELS)
            self.held_slopes_index = self.DeclareDiscreteState(N_SLOPES)
            self.slopes_input = self.DeclareVectorInputPort("slopes", N_SLOPES)
            self.per_period = self.steps_per_event == self.steps_per_period
            self.wing_deviation_output = self.DeclareVectorOutputPort(
                "wing_deviation", wing_deviation_size(self.steps_per_period, self.steps_per_event),
                self.CalcPeriodRows if self.per_period else self.CalcWingDeviation,
                prerequisites_of_calc={self.time_ticket(), self.xd_ticket(), self.all_input_ports_ticket()})
            self.knot_index = None
            if plan is None:
                self.DeclarePeriodicDiscreteUpdateEvent(
                    event_interval(self.period, self.steps_per_period, self.steps_per_event), 0.0,
                    self.DoCalcScheduleUpdate)
                self.DeclareInitializationPublishEvent(
                    lambda context: check_period_start("WingDeviationSchedule", context, self.period))
            else:  # periods of different lengths: the knot of the period start is state, folded at each period end
                self.knot_index = self.DeclareDiscreteState(BasicVector_[T](self.delta0.tolist()))
                for b, blk in enumerate(plan.blocks):
                    self.DeclarePeriodicDiscreteUpdateEvent(
                        blk.time_step, blk.start_time,
                        lambda context, discrete_state, b=b: self.DoCalcScheduleUpdate(context, discrete_state, b))
                self.DeclareInitializationPublishEvent(
                    lambda context: plan.check_start("WingDeviationSchedule", time_value(context)))

        def _construct_copy(self, other, converter=None) -> None:
            Impl._construct(self, period=None if other.plan is not None else other.period,
                            steps_per_period=other.steps_per_period, delta0=other.delta0,
                            steps_per_event=other.steps_per_event, plan=other.plan, converter=converter)

        def _current(self, context: Context, block: int | None = None) -> tuple[int, np.ndarray, float] | None:
            """(step k within the period, slopes (10,6) of the period containing t_k, step [s], segment
            duration [s]); None for an event time outside the plan's ``block``."""
            if self.plan is None:
                kk = step_index(time_value(context), self.time_step) % self.steps_per_period
                h, h_seg = self.time_step, self.segment_duration
            else:
                where = self.plan.locate(time_value(context), block)
                if where is None:
                    return None
                blk = self.plan.blocks[where.block]
                kk, h, h_seg = where.step, blk.time_step, blk.period / N_SEGMENTS
            if kk == 0:
                s = self.slopes_input.Eval(context) if self.slopes_input.HasValue(context) else np.zeros(N_SLOPES)
            else:
                s = context.get_discrete_state(self.held_slopes_index).CopyToVector()
            return kk, np.asarray(s).reshape(N_SEGMENTS, N_CHANNELS), h, h_seg

        def _knot_base(self, context: Context) -> np.ndarray:
            return self.delta0 if self.knot_index is None else context.get_discrete_state(self.knot_index).CopyToVector()

        def CalcWingDeviation(self, context: Context, output: BasicVector) -> None:
            kk, s, h, h_seg = self._current(context)
            seg, j = divmod(kk, self.steps_per_segment)
            rate = s[seg]
            knot = self._knot_base(context) + h_seg * context.get_discrete_state(self.slope_sum_index).CopyToVector()
            output.SetFromVector(np.concatenate([knot + rate * (j * h), rate]))

        def _running_sums(self, slope_sum: np.ndarray, slopes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            """(slopes (10, 6), the running sums (11, 6)): ``slope_sum``, then each segment's slope
            added in turn, in the order of the per-step update (``np.add.accumulate`` is sequential)."""
            s = np.asarray(slopes).reshape(N_SEGMENTS, N_CHANNELS)
            return s, np.add.accumulate(np.concatenate([np.asarray(slope_sum)[None], s]), axis=0)

        def period_rows(self, slope_sum: np.ndarray, slopes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            """``(rows (K, 12), slope_sum at the period's end)`` of a period with the 60 ``slopes``
            that starts with the running sum ``slope_sum`` (6): row ``k`` is ``[Delta(t_k), slope]``,
            the per-step output's arithmetic (the same sums, knots and offsets)."""
            s, sums = self._running_sums(slope_sum, slopes)
            knots = self.delta0 + self.segment_duration * sums[:-1]  # (10, 6)
            offsets = np.arange(self.steps_per_segment) * self.time_step
            rows = np.empty((N_SEGMENTS, self.steps_per_segment, 2 * N_CHANNELS), dtype=sums.dtype)
            rows[:, :, :N_CHANNELS] = knots[:, None, :] + s[:, None, :] * offsets[None, :, None]
            rows[:, :, N_CHANNELS:] = s[:, None, :]
            return rows.reshape(self.steps_per_period, 2 * N_CHANNELS), sums[-1]

        def _period_start(self, context: Context) -> tuple[np.ndarray, np.ndarray]:
            """(slope sum before the current period (6), its slopes (60)). With a period per event the
            update at ``t_pK`` stores the sum before period ``p`` and ``p``'s slopes; at the next period
            start, before its update, those slopes are folded into the sum here."""
            kk, s, _, _ = self._current(context)
            S = context.get_discrete_state(self.slope_sum_index).CopyToVector()
            if kk == 0:
                S = self._running_sums(S, context.get_discrete_state(self.held_slopes_index).CopyToVector())[1][-1]
            return S, s.reshape(N_SLOPES)

        def CalcPeriodRows(self, context: Context, output: BasicVector) -> None:
            rows = self.period_rows(*self._period_start(context))[0].reshape(-1)
            if T is float:  # through the NumPy view (cheaper than SetFromVector)
                output.get_mutable_value()[:] = rows
            else:
                output.SetFromVector(rows)

        def DoCalcScheduleUpdate(self, context: Context, discrete_state: DiscreteValues, block: int | None = None) -> None:
            if self.per_period:  # at t_pK: the sum before period p and p's slopes
                S, s = self._period_start(context)
                discrete_state.get_mutable_vector(self.slope_sum_index).SetFromVector(S)
                discrete_state.get_mutable_vector(self.held_slopes_index).SetFromVector(s)
                return
            current = self._current(context, block)
            if current is None:
                return
            kk, s, h, h_seg = current
            seg, j = divmod(kk, self.steps_per_segment)
            if kk == 0:
                discrete_state.get_mutable_vector(self.held_slopes_index).SetFromVector(s.reshape(N_SLOPES))
            if j + self.steps_per_event == self.steps_per_segment:  # the event ends the segment: its slope joins the sum
                S = context.get_discrete_state(self.slope_sum_index).CopyToVector() + s[seg]
                if self.plan is not None and seg == N_SEGMENTS - 1:  # the period ends: fold its sum into the knot
                    knot = self._knot_base(context) + h_seg * S
                    discrete_state.get_mutable_vector(self.knot_index).SetFromVector(knot)
                    S = np.zeros(N_CHANNELS)
                if T is float:  # through the NumPy view (cheaper than SetFromVector)
                    discrete_state.get_mutable_vector(self.slope_sum_index).get_mutable_value()[:] = S
                else:
                    discrete_state.get_mutable_vector(self.slope_sum_index).SetFromVector(S)

    return Impl


refuse_symbolic(WingDeviationSchedule_, "WingDeviationSchedule")

#: The double schedule (``WingDeviationSchedule_[float]``).
WingDeviationSchedule = WingDeviationSchedule_[None]


class SlopeSequenceSource(LeafSystem):
    """Open-loop slopes: outputs ``slopes[p]`` (60) [rad/s] during period ``p`` (zeros after the
    last one). The period is read from the step index of the current time, so the value at each
    period's first step is exact.

    Args:
        slopes: (P, 60) segment-major slopes [rad/s].
        period: flapping period [s]; steps_per_period: the plant's steps per period.
    """

    def __init__(self, slopes: np.ndarray, *, period: float, steps_per_period: int = 100) -> None:
        super().__init__()
        s = np.array(slopes, dtype=float)
        if s.ndim == 1:
            s = s[None]
        if s.ndim != 2 or s.shape[1] != N_SLOPES or not np.all(np.isfinite(s)):
            raise ValueError(f"slopes must be finite with shape (P, {N_SLOPES}), got {np.shape(slopes)}")
        self.slopes = s
        self.period, self.steps_per_period = _check_grid(period, steps_per_period)
        self.time_step = self.period / self.steps_per_period
        self.slopes_output = self.DeclareVectorOutputPort(
            "slopes", N_SLOPES, self.CalcSlopes, prerequisites_of_calc={self.time_ticket()})

    def CalcSlopes(self, context: Context, output: BasicVector) -> None:
        p = step_index(context.get_time(), self.time_step) // self.steps_per_period
        output.SetFromVector(self.slopes[p] if 0 <= p < len(self.slopes) else np.zeros(N_SLOPES))
