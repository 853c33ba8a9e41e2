"""``FlightPlan``: which orbit each period of a Diagram run flies, for plants and schedules whose wing
kinematics change between periods (a command step from hover to forward flight and back).

The orbit of a period fixes its wing kinematics *and* its length ``T_p = 1 / f_p`` (the shipped
0.5 m/s forward orbit beats at 10.87 Hz, the hover at 11.76 Hz), so the event times of the plant,
the schedule and the controller follow from the plan: they are known when the Diagram is built.
Drake's Python ``LeafSystem`` cannot compute its next update time (``DoCalcNextUpdateTime`` is
not bound), so each system declares one periodic event per *block* of consecutive periods flying
the same orbit, at that block's step ``h_b = T_b / K`` from the block's start time ``t_b``, and an
event does nothing outside its block. The block starts are the floats Drake computes for the
previous block's events (``t_b = t_{b-1} + (n_{b-1} K) h_{b-1}``), so at a block boundary both
blocks' events fall on one instant (no spurious step). The last block goes on after the plan's
periods. Within a period the kinematics' phase is the step's time from the period start ``j h_p``
(each period starts at phase 0, as :func:`fwuav_drake.closed_loop_period.advance_period` does with
``period_index=0`` for a sequence of orbits).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple, Sequence

import numpy as np

from ..integrators import validate_steps_per_period
from ..model import FlappingWingModel

__all__ = ["FlightPlan", "PlanBlock", "PlanStep", "plan_poses", "simulate_plan", "log_plan_steps"]


class PlanBlock(NamedTuple):
    """Consecutive periods flying one orbit.

    Attributes: first_period, periods (None: the last block, without end); orbit; model (the
    orbit's model, the plant's physics in the block); period [s]; time_step ``T / K`` [s];
    start_time [s] (Drake's event time of the block's first step)."""

    first_period: int
    periods: int | None
    orbit: Any
    model: FlappingWingModel
    period: float
    time_step: float
    start_time: float


class PlanStep(NamedTuple):
    """Where an event time falls: block index, period index, step within the period, and the
    step's time from the period start ``j h`` [s] (the kinematics' phase time)."""

    block: int
    period: int
    step: int
    phase_time: float


@dataclass(frozen=True, eq=False)
class FlightPlan:
    """The orbit of each period of a run (module docstring).

    Attributes:
        orbits: one orbit per period (P,); periods after the last fly the last orbit. Consecutive
            periods with the same orbit object (or equal kinematics, model and ``X0``) form a block.
        steps_per_period: CG4 steps per period ``K`` (a multiple of 10), the same in every period.
    """

    orbits: tuple
    steps_per_period: int = 100
    #: The plan's blocks (:class:`PlanBlock`), derived from ``orbits``.
    blocks: tuple = field(init=False, repr=False)

    def __post_init__(self) -> None:
        orbits = tuple(self.orbits)
        if not orbits:
            raise ValueError("a flight plan needs at least one period's orbit")
        object.__setattr__(self, "orbits", orbits)
        K = validate_steps_per_period(self.steps_per_period)
        object.__setattr__(self, "steps_per_period", K)
        blocks: list[PlanBlock] = []
        start, first = 0.0, 0
        for p in range(1, len(orbits) + 1):
            if p < len(orbits) and _same_orbit(orbits[p], orbits[first]):
                continue
            o = orbits[first]
            h = o.period / K
            last = p == len(orbits)
            blocks.append(PlanBlock(first, None if last else p - first, o, o.model(), o.period, h, start))
            start = start + float((p - first) * K) * h  # Drake's event time of the next block's first step
            first = p
        object.__setattr__(self, "blocks", tuple(blocks))

    def __repr__(self) -> str:
        parts = [f"{'...' if b.periods is None else b.periods} x {b.orbit.frequency:.4g} Hz v={b.orbit.velocity.tolist()}"
                 for b in self.blocks]
        return f"FlightPlan({self.periods} periods, K={self.steps_per_period}: {'; '.join(parts)})"

    @classmethod
    def of(cls, orbits: Sequence[Any], *, steps_per_period: int = 100) -> "FlightPlan":
        return cls(tuple(orbits), steps_per_period)

    @property
    def periods(self) -> int:
        """The number of periods planned ``P``."""
        return len(self.orbits)

    def orbit(self, period: int) -> Any:
        """The orbit flown in period ``period`` (the last one's after the plan)."""
        return self.orbits[min(int(period), len(self.orbits) - 1)]

    def period_start(self, period: int) -> float:
        """Drake's event time [s] of the first step of period ``period`` (>= 0)."""
        p = int(period)
        b = max(i for i, blk in enumerate(self.blocks) if blk.first_period <= p)
        blk = self.blocks[b]
        return blk.start_time + float((p - blk.first_period) * self.steps_per_period) * blk.time_step

    def step_times(self, periods: int) -> np.ndarray:
        """The event times [s] of every step of the first ``periods`` periods and the end, (periods K + 1,)."""
        K, P = self.steps_per_period, int(periods)
        out = []
        for blk in self.blocks:
            n = P - blk.first_period if blk.periods is None else min(blk.periods, P - blk.first_period)
            if n > 0:
                out.append(blk.start_time + np.arange(n * K, dtype=float) * blk.time_step)
        return np.concatenate(out + [np.array([self.period_start(P)])])

    def locate(self, time: float, block: int | None = None) -> PlanStep | None:
        """The step at event time ``time`` [s]: in ``block`` if given (None when the time is not one
        of that block's steps), else in the latest block that holds it (the nearest step)."""
        if block is not None:
            return self._in_block(block, time)
        for b in range(len(self.blocks) - 1, -1, -1):
            where = self._in_block(b, time)
            if where is not None:
                return where
        raise ValueError(f"time {time!r} s is before the flight plan's start")

    def period_starting(self, time: float, block: int) -> int | None:
        """The period whose first step is at event time ``time`` [s] of ``block``, or None (another step,
        or not one of the block's): the gate of a once-per-period decision."""
        where = self._in_block(block, time)
        return None if where is None or where.step else where.period

    def _in_block(self, block: int, time: float) -> PlanStep | None:
        blk = self.blocks[block]
        k = int(round((time - blk.start_time) / blk.time_step))
        if k < 0 or (blk.periods is not None and k >= blk.periods * self.steps_per_period):
            return None
        p, j = divmod(k, self.steps_per_period)
        return PlanStep(block, blk.first_period + p, j, j * blk.time_step)

    def check_start(self, system: str, time: float) -> None:
        """Refuse, in one line, a simulation of ``system`` that does not start at ``t = 0``."""
        if time != 0.0:
            raise ValueError(f"{system}: a flight-plan run starts at t = 0, not at {time:.9g} s")


def _same_orbit(a: Any, b: Any) -> bool:
    if a is b:
        return True
    return a.fingerprint() == b.fingerprint() and a.kinematics.to_dict() == b.kinematics.to_dict() \
        and a.morphology.to_dict() == b.morphology.to_dict()


def log_plan_steps(builder: Any, plant: Any, schedule: Any) -> tuple[Any, Any]:
    """Per-step loggers ``(state_logger, deviation_logger)`` of a flight-plan Diagram's plant state and
    schedule deviation, added to ``builder`` (what :func:`simulate_plan` reads)."""
    from pydrake.systems.framework import TriggerType
    from pydrake.systems.primitives import LogVectorOutput

    loggers = []
    for port, name in ((plant.state_output, "state_logger"), (schedule.wing_deviation_output, "deviation_logger")):
        loggers.append(LogVectorOutput(port, builder, publish_triggers={TriggerType.kPerStep}))
        loggers[-1].set_name(name)
    return loggers[0], loggers[1]


def simulate_plan(diagram: Any, plant: Any, plan: FlightPlan, X0: np.ndarray | None, periods: int | None, *,
                  state_logger: Any, deviation_logger: Any, at_period_end: Any) -> tuple[int, Any, np.ndarray, np.ndarray, np.ndarray]:
    """Run a flight-plan ``diagram`` from ``X0`` (18,) (the first orbit's ``X0`` by default) at ``t = 0`` for
    ``periods`` (default: the plan's), calling ``at_period_end(context)`` at each period end, before that
    instant's events (what the period's decision held). Returns ``(P, context, t, X (N, 18), delta (N, 6))``
    at every step of the plan: the other blocks' events (Drake's periodic events never end) are simulator
    steps too, and the per-step loggers' samples there are dropped."""
    from pydrake.systems.analysis import Simulator

    from ..state import validate_state

    P = plan.periods if periods is None else int(periods)
    if P < 1:
        raise ValueError(f"periods must be a positive integer, got {periods}")
    X0 = validate_state(plan.orbit(0).X0 if X0 is None else X0, name="initial state")[0]
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    plant.SetState(plant.GetMyContextFromRoot(context), X0)
    simulator.Initialize()
    for p in range(P):
        simulator.AdvanceTo(plan.period_start(p + 1))
        at_period_end(context)
    times = plan.step_times(P)
    slog, dlog = state_logger.FindLog(context), deviation_logger.FindLog(context)
    keep = np.isin(slog.sample_times(), times)
    t, X, D = slog.sample_times()[keep], slog.data().T[keep], dlog.data().T[keep][:, 0:6]
    if len(t) != len(times):
        raise RuntimeError(f"the state log has {len(t)} samples on the plan's steps, expected {len(times)}")
    return P, context, t, X, D


def plan_poses(plan: FlightPlan, t: np.ndarray, X: np.ndarray, delta: np.ndarray | None = None) -> Any:
    """:func:`~fwuav_drake.systems.plant.appendage_poses` of a flight-plan run's samples at times ``t``
    (N,) on the plan's steps, states ``X`` (N, 18) and deviations ``delta`` (N, 6): each sample with
    its period's model at its phase time (the plant's own pose outputs, without a Diagram)."""
    from .plant import AppendagePoses, appendage_poses

    t = np.asarray(t, dtype=float)
    X = np.asarray(X, dtype=float)
    where = [plan.locate(float(ti)) for ti in t]
    blocks = np.array([w.block for w in where])
    phase = np.array([w.phase_time for w in where])
    out = [np.empty((len(t), 3, 3)) if i % 2 == 0 else np.empty((len(t), 3)) for i in range(8)]
    for b in np.unique(blocks):
        rows = np.flatnonzero(blocks == b)
        part = appendage_poses(plan.blocks[b].model, phase[rows], X[rows], None if delta is None else delta[rows])
        for arr, value in zip(out, part):
            arr[rows] = value
    return AppendagePoses(*out)
