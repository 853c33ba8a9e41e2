"""The offset-free MPC expert: it estimates a steady wind from the state history and schedules the
orbit it tracks on that estimate, the model inside the MPC staying nominal otherwise.

Each period the estimator predicts the period-end state with the still-air model in the estimated
wind ``w_hat`` from the measured period-start state and the slopes applied, and corrects ``w_hat``
by the least-squares solution of ``S dw = r``: ``r`` the normalised 12-dim error of the measured
period-end state against the prediction, ``S`` (12, 3) the sensitivity of the period map to the wind
(forward differences). A steady wind is a translation of the air (:func:`period_map_in_wind`), so the
prediction and its three differences are one batched still-air period.

The scheduled wind ``w_s`` follows the estimate by at most ``schedule_step`` per period (the
transition walks along the family instead of jumping to the wind's orbit). The tracked orbit is the
shipped family member for the air-relative velocity ``v - w_s`` (:func:`fwuav_drake.orbit.shipped_orbit`;
``schedule="nearest"``: the member nearest in speed, in the wind that makes its air speed exact), seen
from the ground in that wind, its kinematics flown by the plant; the MPC's prediction model is that
orbit's model (the nominal model in the scheduled wind), told the estimate's component across the heading
at once (``lateral_at_once``: a crosswind is met by the model, not by an orbit; ``lateral_gate``: only
while the estimate changed more across than along). Within a period the wind is estimated again after
``replan_segment`` segments and, if its crosswind differs from the model's, the period is re-planned
with the flown slopes held (:class:`PinnedStartProblem`). A solve the MPC's
acceptance test rejects at a high cost is tried again by SNOPT from the SQP's point
(``fallback_solver``). The orbit is re-anchored at every period: the
MPC works in the frame translated to the reference point ``r``, which starts at the initial orbit's
phase-0 position and advances by ``v T`` per period (``v`` the commanded inertial velocity; 0 holds
the place).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from fwuav_drake.closed_loop_period import OK, PeriodSettings, advance_period
from fwuav_drake.disturbances import Disturbance
from fwuav_drake.integrators import N_SEGMENTS
from fwuav_drake.model import FlappingWingModel
from fwuav_drake.orbit import shipped_orbit, start_orbit_name
from fwuav_drake.periodic_orbit import HoverOrbit
from fwuav_drake.state import validate_state
from fwuav_drake.tracking import normalised_error, weighted_error_norm
from fwuav_drake.validation import three_numbers

from .mpc import MPCConfig, MPCProblem, MPCSolution
from .orbit_schedule import NewtonSchedule, commanded_orbit
from .offset_free_replan import (PinnedStartProblem, heading_axes, mostly_across, replanned_model_wind, replanned_solution,
                                 spliced_slopes)

__all__ = ["OffsetFreeConfig", "OffsetFreeRun", "period_map_in_wind", "wind_correction",
           "run_offset_free", "CommandedSolver", "translated_state", "PeriodDecision",
           "MPCDecider", "fly_scheduled", "validated_commands", "spliced_slopes", "PinnedStartProblem", "replanned_solution"]

SCHEDULES = ("nearest", "newton")


@dataclass(frozen=True)
class OffsetFreeConfig:
    """Settings of the offset-free expert.

    Attributes:
        estimate: estimate the wind and schedule the orbit on it (False: the nominal expert, the orbit
            scheduled on the commanded velocity alone, the MPC's model in still air).
        gain: fraction of the least-squares wind correction applied per period, in (0, 1].
        schedule_step: largest change of the scheduled wind per period [m/s] (> 0).
        schedule: how the orbit is picked for the scheduled air-relative velocity: ``"nearest"``
            shipped forward-family member, turned into the air (a tailwind turns the reference by
            180 deg), or ``"newton"``: the orbit at that air speed (to ``expert.orbit_schedule.NEWTON_RESOLUTION``) by
            Newton continuation from the nearest one solved or shipped, flown forward or backward,
            whichever keeps the reference's heading nearest the last one (:class:`NewtonSchedule`).
        wind_step: forward-difference step of the wind sensitivity [m/s] (> 0).
        max_turn_deg: largest change of the reference's heading per period [deg] (``"newton"``
            schedule; 180: none; 0: the heading is kept): the orbit flies the air-relative
            velocity's component along its heading; the MPC's model is given the whole scheduled
            wind (the orbit's wind plus the component across the heading). 0 (default): a
            crosswind is told to the model, not turned into (``lab/NOTES.md``).
        steady_tolerance: the orbit follows the estimate only while it changed by less than this
            over the last period [m/s] (``inf``: always): a gust is not scheduled on.
        model_at_once: tell the MPC's model (``"newton"`` schedule) the estimate at once (by at most
            ``schedule_step``), not only when the orbit follows it (measured in ``lab/NOTES.md``).
        lateral_at_once: tell the MPC's model (``"newton"`` schedule) the estimate's component across
            the reference's heading at once (by at most ``schedule_step``), the component along it
            only when the orbit follows it: a crosswind yaws the vehicle within a period or two
            (the reference variant's unstable yaw-rate mode), a wind along the heading is met by the
            orbit (``docs/expert.md``).
        fallback_solver: when a full solve is not accepted and its cost is above ``fallback_cost``,
            solve the same problem again from that solution with this solver (``"snopt"``,
            ``"ipopt"``; None: never) and keep the lower cost: far from the orbit the Gauss-Newton
            SQP stops without a descent step where SNOPT still moves (``lab/NOTES.md``).
        fallback_cost: the solve cost above which the fallback solver is tried (> 0).
        lateral_gate: with ``lateral_at_once``, tell the model a new across-heading estimate at once
            only while it changed more across the heading than along it over the last period (a
            crosswind's first estimate), otherwise only with the steady estimate (a gust along the
            heading gives a spurious lateral part; ``lab/NOTES.md``). Default True.
        replan_segment: re-plan within the period (0: never): after this many of the period's 10
            segments the wind is estimated again from the state measured there, and if its part
            across the heading differs from the one the model was told by more than
            ``steady_tolerance`` (and, with ``lateral_gate``, changed more across than along), the MPC
            is solved again from the period start with the model told it and the flown segments'
            slopes held (:class:`PinnedStartProblem`); the remaining segments fly its slopes. Default 2
            (the reference variant's unstable yaw mode grows too far in a period flown blind).
    """

    estimate: bool = True
    gain: float = 1.0
    schedule_step: float = 0.5
    schedule: str = "newton"
    wind_step: float = 1e-3
    max_turn_deg: float = 0.0
    steady_tolerance: float = 0.05
    model_at_once: bool = False
    lateral_at_once: bool = True
    fallback_solver: str | None = "snopt"
    fallback_cost: float = 10.0
    lateral_gate: bool = True
    replan_segment: int = 2

    def __post_init__(self) -> None:
        if not (isinstance(self.replan_segment, (int, np.integer)) and not isinstance(self.replan_segment, bool)
                and 0 <= self.replan_segment < N_SEGMENTS):
            raise ValueError(f"offset-free replan_segment must be an integer segment count in [0, {N_SEGMENTS - 1}], "
                             f"got {self.replan_segment!r}")
        if self.fallback_solver is not None and self.fallback_solver not in ("snopt", "ipopt"):
            raise ValueError(f"offset-free fallback_solver must be 'snopt', 'ipopt' or None, got {self.fallback_solver!r}")
        if not (self.fallback_cost > 0.0):
            raise ValueError(f"offset-free fallback_cost must be positive, got {self.fallback_cost!r}")
        if not (self.steady_tolerance > 0.0):
            raise ValueError(f"offset-free steady_tolerance must be a positive speed [m/s], got {self.steady_tolerance!r}")
        if not (np.isfinite(self.max_turn_deg) and 0.0 <= self.max_turn_deg <= 180.0):
            raise ValueError(f"offset-free max_turn_deg must be in [0, 180] deg, got {self.max_turn_deg!r}")
        if not (np.isfinite(self.gain) and 0.0 < self.gain <= 1.0):
            raise ValueError(f"offset-free gain must be in (0, 1], got {self.gain!r}")
        if not (np.isfinite(self.schedule_step) and self.schedule_step > 0.0):
            raise ValueError(f"offset-free schedule_step must be a positive speed [m/s], got {self.schedule_step!r}")
        if not (np.isfinite(self.wind_step) and self.wind_step > 0.0):
            raise ValueError(f"offset-free wind_step must be a positive speed [m/s], got {self.wind_step!r}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"offset-free schedule {self.schedule!r} is not one of {SCHEDULES}")


def period_map_in_wind(model: FlappingWingModel, X: np.ndarray, slopes: np.ndarray, winds: np.ndarray,
                       steps_per_period: int, segments: int = N_SEGMENTS) -> np.ndarray:
    """Period-end states (B, 18) of the still-air ``model`` flown from ``X`` (18,) with ``slopes`` (60,)
    in each steady wind ``winds`` (B, 3) [m/s]: the air-relative motion is the still-air one from
    ``xdot - w``, seen from the ground (position ``+ w t``, velocity ``+ w``); ``segments`` < 10: the
    states after that many of the period's segments instead (``t = segments T / 10``)."""
    W = np.asarray(winds, dtype=float)
    start = np.repeat(np.asarray(X, float)[None], len(W), 0)
    start[:, 12:15] -= W
    out = advance_period(model, start, np.zeros((len(W), 6)), period_index=0,
                         settings=PeriodSettings(steps_per_period=steps_per_period, zero_sum_projection=False, clip=False),
                         reference_state=start[0], scales=np.ones(12), slopes=np.repeat(np.asarray(slopes, float)[None], len(W), 0),
                         record_every=None if segments == N_SEGMENTS else steps_per_period // N_SEGMENTS)
    end = np.array(out.X) if segments == N_SEGMENTS else np.array(out.trajectory.X[:, segments])
    end[:, 0:3] += W * model.period * segments / N_SEGMENTS
    end[:, 12:15] += W
    return end


def wind_correction(model: FlappingWingModel, X_start: np.ndarray, slopes: np.ndarray, X_end: np.ndarray,
                    wind: np.ndarray, scales: np.ndarray, *, steps_per_period: int,
                    wind_step: float = 1e-3, segments: int = N_SEGMENTS) -> tuple[np.ndarray, float]:
    """The wind correction ``dw`` [m/s] (3,) that explains the measured period end ``X_end`` (18,) from
    ``X_start`` (18,) under ``slopes`` (60,), given the estimate ``wind`` (3,) and the still-air
    ``model`` (least squares on the normalised 12-dim error, ``scales`` the orbit's ``PV``), and the
    norm of the prediction error before the correction (``segments`` < 10: ``X_end`` measured after
    that many of the period's segments)."""
    w = np.asarray(wind, dtype=float)
    winds = np.vstack([w, w + wind_step * np.eye(3)])
    pred = period_map_in_wind(model, X_start, slopes, winds, steps_per_period, segments)
    r = normalised_error(np.asarray(X_end, float)[None], pred[:1], scales)[0]
    S = (normalised_error(pred[1:], np.repeat(pred[:1], 3, 0), scales) / wind_step).T  # (12, 3)
    dw = np.linalg.lstsq(S, r, rcond=None)[0]
    return dw, float(np.linalg.norm(r))


class CommandedSolver:
    """The expert's MPC step on a scheduled orbit: one :class:`MPCProblem` per (orbit, model wind),
    the solve from the state in the frame translated to the reference point, warm-started from the
    last period's solution shifted by a period (its nodes and integrals only on the same orbit).
    ``memory`` ``(guess, key)`` is what one period hands the next (None at the start). A solve that
    fails the acceptance test with a cost of ``fallback_cost`` or more is solved again by
    ``fallback_solver`` (``"snopt"``/``"ipopt"``; None: never) from the first solve's point, and the
    cheaper of the two is kept (:class:`OffsetFreeConfig`)."""

    def __init__(self, config: MPCConfig, *, fallback_solver: str | None = None, fallback_cost: float = 10.0) -> None:
        self.config = config
        self.fallback_solver, self.fallback_cost = fallback_solver, float(fallback_cost)
        self.problems: dict[tuple, MPCProblem] = {}
        self.fallbacks: dict[tuple, MPCProblem] = {}

    def problem(self, orbit: HoverOrbit, model_wind: np.ndarray) -> tuple[tuple, MPCProblem]:
        """``(key, problem)`` of the orbit tracked with the MPC's model in ``model_wind`` [m/s]."""
        key = (tuple(orbit.velocity), tuple(orbit.wind), tuple(orbit.X0[3:12]), tuple(model_wind))
        if key not in self.problems:
            same_wind = np.array_equal(model_wind, orbit.wind)
            self.problems[key] = MPCProblem(orbit, self.config, model=None if same_wind else orbit.model(wind=model_wind))
        return key, self.problems[key]

    def solve(self, key: tuple, X_translated: np.ndarray, *, rng: np.random.Generator, first_period: bool,
              memory: tuple | None) -> tuple[MPCSolution, tuple]:
        """The solution from the translated period-start state (18,) and the memory for the next period."""
        p = self.problems[key]
        guess, prev_key = (None, None) if memory is None else memory
        same = key == prev_key and guess is not None
        sol = p.solve(X_translated, rng=rng, t0=0.0, first_period=first_period,
                      guess_slopes=None if guess is None else guess[0], guess_nodes=guess[1] if same else None,
                      guess_integrals=guess[2] if same else None)
        sol = self.with_fallback(lambda: self._fallback_problem(key, p), X_translated, sol, rng=rng,
                                 first_period=first_period)
        return sol, self.memory_after(key, sol)

    def memory_after(self, key: tuple, sol: MPCSolution) -> tuple:
        """What a period hands the next: ``sol`` of problem ``key`` shifted by a period, and the key."""
        p = self.problems[key]
        return p.split(p.shift(p.initial_guess(None, sol.slopes, sol.nodes, sol.integrals))), key

    def fallback_config(self) -> MPCConfig:
        """The MPC settings of the fallback solve: ``fallback_solver``, one attempt, no warm-start phase."""
        return replace(self.config, solver=self.fallback_solver, attempts=1, sqp_warm_start_iterations=0)

    def _fallback_problem(self, key: tuple, p: MPCProblem) -> MPCProblem:
        if key not in self.fallbacks:
            self.fallbacks[key] = MPCProblem(p.orbit, self.fallback_config(), model=p.model)
        return self.fallbacks[key]

    def with_fallback(self, fallback_problem: Any, X_translated: np.ndarray, sol: MPCSolution, *,
                      rng: np.random.Generator, first_period: bool, guess_slopes: np.ndarray | None = None) -> MPCSolution:
        """``sol``, or, when it was rejected at a cost of ``fallback_cost`` or more, the cheaper of it and the
        solve of ``fallback_problem()`` (made on demand, with :meth:`fallback_config`) from ``sol``'s point
        (from ``guess_slopes`` when that point is not finite); the one rule for every solve of the expert."""
        if self.fallback_solver is None or sol.accepted or sol.cost < self.fallback_cost:
            return sol
        finite = np.all(np.isfinite(sol.slopes)) and np.all(np.isfinite(sol.nodes))
        again = fallback_problem().solve(X_translated, rng=rng, t0=0.0, first_period=first_period,
                                         guess_slopes=sol.slopes if finite else guess_slopes,
                                         guess_nodes=sol.nodes if finite else None,
                                         guess_integrals=sol.integrals if finite else None)
        return again if again.accepted or again.cost < sol.cost else sol


@dataclass(frozen=True, eq=False)
class OffsetFreeRun:
    """A run of the offset-free (or nominal) expert.

    Attributes:
        period_start_states: (P + 1, 18) states at the period boundaries.
        reference_points: (P + 1, 3) the reference point ``r`` [m] at each period start.
        period_errors: (P + 1,) weighted error against the orbit tracked in that period (anchored at
            ``r``; the last one against the last period's orbit), with the MPC's weights.
        position_errors: (P + 1,) ``|x - r|`` [m] at the period starts.
        wind_estimates: (P + 1, 3) the estimate ``w_hat`` [m/s] at each period start.
        scheduled_winds: (P, 3) the wind of the orbit tracked in each period [m/s].
        model_winds: (P, 3) the steady wind the MPC's prediction model was given in each period [m/s]
            (the orbit's wind, or more: ``lateral_at_once``, ``model_at_once``).
        solutions: the P :class:`MPCSolution`.
        diverged: the applied simulation diverged (the run stops there).
        replanned_periods: the periods re-planned within the period (``replan_segment``; their
            ``model_winds`` and ``solutions`` are the re-plan's).
    """

    period_start_states: np.ndarray
    reference_points: np.ndarray
    period_errors: np.ndarray
    position_errors: np.ndarray
    wind_estimates: np.ndarray
    scheduled_winds: np.ndarray
    model_winds: np.ndarray
    solutions: tuple[MPCSolution, ...] = field(default_factory=tuple)
    diverged: bool = False
    replanned_periods: tuple[int, ...] = ()


@dataclass(frozen=True)
class _ShiftedWind:
    """A plant's wind field seen from a period that starts at ``offset`` [s] of the run."""

    field: Any
    offset: float

    def __call__(self, t: np.ndarray) -> np.ndarray:
        return self.field(np.asarray(t, dtype=float) + self.offset)


def translated_state(X: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``X`` (18,) with the reference point ``r`` [m] (3,) subtracted from its position."""
    out = np.array(X, dtype=float)
    out[0:3] -= r
    return out


@dataclass(frozen=True, eq=False)
class PeriodDecision:
    """A decider's period (:func:`fly_scheduled`): raw ``slopes`` (60,) [rad/s], the ``weights`` (18,) of
    the period's recorded weighted error, and its ``record`` (an :class:`MPCSolution` for the MPC)."""

    slopes: np.ndarray
    weights: np.ndarray
    record: Any = None


class MPCDecider:
    """The MPC's full solve on the scheduled orbit (:class:`CommandedSolver`, warm-started). A decider of
    :func:`fly_scheduled` has ``steps_per_period``, ``zero_sum_projection`` and ``clip`` (the plant step's
    post-processing) and ``decide(period, X_translated, orbit, model_wind, velocity, wind_estimate, *,
    rng) -> PeriodDecision`` from the period-start state (18,) translated to the reference point; one
    with ``replan`` (this one) also re-plans within the period (``OffsetFreeConfig.replan_segment``),
    and only then is the wind estimated part-way through the period."""

    zero_sum_projection = False
    clip = False

    def __init__(self, config: MPCConfig, offset_free: "OffsetFreeConfig") -> None:
        self.solver = CommandedSolver(config, fallback_solver=offset_free.fallback_solver,
                                      fallback_cost=offset_free.fallback_cost)
        self.steps_per_period = config.steps_per_period
        self.memory: tuple | None = None
        self.memory_solution: MPCSolution | None = None  # this period's first solve (the re-plan's guess)

    def decide(self, period: int, X_translated: np.ndarray, orbit: HoverOrbit, model_wind: np.ndarray,
               velocity: np.ndarray, wind_estimate: np.ndarray, *, rng: np.random.Generator) -> PeriodDecision:
        key, p = self.solver.problem(orbit, model_wind)
        sol, self.memory = self.solver.solve(key, X_translated, rng=rng, first_period=(period == 0), memory=self.memory)
        self.memory_solution = sol
        return PeriodDecision(slopes=sol.slopes[:60], weights=p.weights, record=sol)

    def replan(self, period: int, X_translated: np.ndarray, orbit: HoverOrbit, model_wind: np.ndarray,
               flown: np.ndarray, *, rng: np.random.Generator) -> PeriodDecision:
        """The period re-planned from its start with the model in ``model_wind`` and the slopes ``flown``
        (6 m,) of the segments already flown held (``OffsetFreeConfig.replan_segment``), warm-started
        from this period's decision; a decider without ``replan`` decides once per period."""
        key, p = self.solver.problem(orbit, model_wind)
        sol = replanned_solution(self.solver, key, X_translated, flown, self.memory_solution, rng=rng,
                                 first_period=(period == 0))
        self.memory = self.solver.memory_after(key, sol)
        return PeriodDecision(slopes=sol.slopes[:60], weights=p.weights, record=sol)


def run_offset_free(x0: np.ndarray, commands: Any, *, start: str, disturbance: Disturbance,
                    config: MPCConfig | None = None, offset_free: OffsetFreeConfig | None = None,
                    rng: np.random.Generator, divergence_threshold: float | None = None) -> OffsetFreeRun:
    """Fly the offset-free expert (or, with ``offset_free.estimate=False``, the nominal one) from the
    period-start state ``x0`` (18,) for ``len(commands)`` periods in the plant ``disturbance`` (any
    :class:`~fwuav_drake.disturbances.Disturbance` with still-air parameters; gusts are flown at the
    run's time). ``commands`` (P, 3): the commanded inertial velocity [m/s] of each period. ``start``: the
    shipped orbit or variant whose families are scheduled on (see the module docstring).
    ``divergence_threshold``: a period ending above this weighted error (against the period's orbit,
    the orbit's ``PV``) ends the run as diverged (None: only a non-finite state does)."""
    config = config or MPCConfig()
    if config.mode != "full":
        raise ValueError("the offset-free expert re-plans on a changing orbit: it needs MPCConfig(mode='full')")
    of = offset_free or OffsetFreeConfig()
    return fly_scheduled(x0, commands, start=start, disturbance=disturbance, decider=MPCDecider(config, of),
                         offset_free=of, rng=rng, divergence_threshold=divergence_threshold)


def validated_commands(commands: Any) -> np.ndarray:
    """``commands`` as a (P, 3) array of finite commanded velocities [m/s], P >= 1 (``ValueError``, one line)."""
    cmd = np.asarray(commands, dtype=float)
    if cmd.ndim != 2 or cmd.shape[1] != 3 or len(cmd) < 1 or not np.all(np.isfinite(cmd)):
        raise ValueError(f"commands must be (P, 3) finite velocities [m/s] with P >= 1, got shape {cmd.shape}")
    return cmd


def fly_scheduled(x0: np.ndarray, commands: Any, *, start: str, disturbance: Disturbance, decider: Any,
                  offset_free: OffsetFreeConfig | None = None, rng: np.random.Generator,
                  divergence_threshold: float | None = None, newton: NewtonSchedule | None = None,
                  initial_estimate: Any = None, initial_heading: float = 0.0) -> OffsetFreeRun:
    """The offset-free loop with any ``decider`` (:class:`MPCDecider`, ``learn.scheduled_policy``): per period
    ``w_hat`` schedules the orbit (:func:`commanded_orbit`), the decider's slopes are flown, and
    :func:`wind_correction` corrects ``w_hat`` from the slopes applied. Arguments as :func:`run_offset_free`;
    ``newton``: the schedule to use (None: a new one); ``initial_estimate`` [m/s] (None: zero) is scheduled
    and told at once, ``initial_heading`` [rad] the reference's."""
    X = validate_state(np.asarray(x0, dtype=float), name="offset-free initial state")[0]
    cmd = validated_commands(commands)
    if not isinstance(disturbance, Disturbance):
        raise TypeError(f"disturbance must be a Disturbance, got {type(disturbance).__name__}")
    if not disturbance.parameters.is_nominal:
        raise ValueError("the offset-free expert estimates wind; give a disturbance without parameter errors")
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy Generator (np.random.default_rng(seed)), got {type(rng).__name__}")
    of = offset_free or OffsetFreeConfig()
    r = shipped_orbit(start_orbit_name(start)).X0[0:3].copy()
    w_hat = np.zeros(3) if initial_estimate is None else three_numbers(initial_estimate, "initial wind estimate")
    w_s = np.array([w_hat[0], w_hat[1], 0.0]) if of.estimate else np.zeros(3)
    w_told, heading = w_s.copy(), float(initial_heading)
    if not np.isfinite(heading):
        raise ValueError(f"initial_heading must be a finite angle [rad], got {initial_heading!r}")
    w_told_across = float(w_s @ heading_axes(heading)[1])  # lateral_at_once's [m/s]
    field_ = disturbance.wind_field()
    newton = None if of.schedule != "newton" else (NewtonSchedule(start) if newton is None else newton)
    starts, refs, errs, ests, sched, told_winds, sols, replans = [X], [r.copy()], [], [w_hat.copy()], [], [], [], []
    diverged = False
    t = 0.0
    K = decider.steps_per_period
    for P, v in enumerate(cmd):
        if of.estimate:
            horizontal = np.array([w_hat[0], w_hat[1], 0.0])  # the families hold horizontal air motion
            if of.model_at_once:
                w_told = w_told + np.clip(horizontal - w_told, -of.schedule_step, of.schedule_step)
            if len(ests) > 1 and np.max(np.abs(ests[-1] - ests[-2])) < of.steady_tolerance:
                w_s = w_s + np.clip(horizontal - w_s, -of.schedule_step, of.schedule_step)
            if not of.model_at_once:
                w_told = w_s
                if of.lateral_at_once and newton is not None:
                    across = heading_axes(heading)[1]
                    change = ests[-1] - (ests[-2] if len(ests) > 1 else np.zeros(3))
                    if not of.lateral_gate or mostly_across(change, heading) or np.max(np.abs(change)) < of.steady_tolerance:
                        w_told_across = w_told_across + np.clip(float(horizontal @ across) - w_told_across,
                                                                -of.schedule_step, of.schedule_step)
                    w_told = w_s + (w_told_across - float(w_s @ across)) * across
        w_sched = w_s if of.estimate else np.zeros(3)
        orbit, told, heading = commanded_orbit(start, newton, v, w_sched, w_told, heading, of)
        sched.append(orbit.wind.copy())
        told_winds.append(np.array(told, dtype=float))
        Xr = translated_state(X, r)
        decision = decider.decide(P, Xr, orbit, told, v, w_hat, rng=rng)
        errs.append(float(weighted_error_norm(Xr, orbit.X0, weights=decision.weights)))
        u = np.asarray(decision.slopes, dtype=float)
        still = orbit.model(wind=np.zeros(3))
        wind = field_ if not disturbance.time_varying else _ShiftedWind(field_, t)
        plant = still.replace(wind=wind)

        def fly(slopes: np.ndarray, record: bool = False):
            return advance_period(plant, X[None], np.zeros((1, 6)), period_index=0,
                                  settings=PeriodSettings(steps_per_period=K, zero_sum_projection=decider.zero_sum_projection,
                                                          clip=decider.clip, divergence_threshold=divergence_threshold),
                                  reference_state=orbit.X0 + np.concatenate([r, np.zeros(15)]), scales=orbit.scales,
                                  slopes=slopes[None], record_every=K // N_SEGMENTS if record else None)
        replanning = of.estimate and of.replan_segment > 0 and hasattr(decider, "replan")  # a policy decides once
        out = fly(u, record=replanning)
        w_start = w_hat
        if replanning and np.all(np.isfinite(out.trajectory.X[0, of.replan_segment])):
            m = of.replan_segment
            dw, _ = wind_correction(still, X, out.applied_slopes[0], out.trajectory.X[0, m], w_hat, orbit.scales,
                                    steps_per_period=K, wind_step=of.wind_step, segments=m)
            w_start = w_hat + of.gain * dw  # the period end's estimate starts from the mid-period one
            replan_wind = replanned_model_wind(told, w_start, w_start - w_hat, heading, of)
            if replan_wind is not None:
                told, w_told_across = replan_wind
                decision = decider.replan(P, Xr, orbit, told, u[:6 * m], rng=rng)
                u = spliced_slopes(u, np.asarray(decision.slopes, dtype=float), m)
                told_winds[-1] = np.array(told, dtype=float)
                replans.append(P)
                out = fly(u)
        sols.append(decision.record)
        X_end = out.X[0]
        if out.status[0] != OK:
            diverged = True
            break
        if of.estimate:
            dw, _ = wind_correction(still, X, out.applied_slopes[0], X_end, w_start, orbit.scales, steps_per_period=K,
                                    wind_step=of.wind_step)
            w_hat = w_start + of.gain * dw
        t += orbit.period
        r = r + v * orbit.period
        X = X_end
        starts.append(X)
        refs.append(r.copy())
        ests.append(w_hat.copy())
    if not diverged:
        errs.append(float(weighted_error_norm(translated_state(X, r), orbit.X0, weights=decision.weights)))
    starts_a, refs_a = np.asarray(starts), np.asarray(refs)
    return OffsetFreeRun(period_start_states=starts_a, reference_points=refs_a, period_errors=np.asarray(errs),
                         position_errors=np.linalg.norm(starts_a[:, 0:3] - refs_a, axis=1),
                         wind_estimates=np.asarray(ests), scheduled_winds=np.asarray(sched),
                         model_winds=np.asarray(told_winds).reshape(-1, 3), solutions=tuple(sols),
                         diverged=diverged, replanned_periods=tuple(replans))
