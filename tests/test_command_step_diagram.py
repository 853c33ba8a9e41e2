"""A Diagram whose periods fly different orbits (``FlightPlan``): the plant and the schedule equal the
core period per orbit, and ``examples/command_step_in_drake.py`` (the command-scheduled MPC expert as
a Drake controller) equals ``run_offset_free``'s NumPy command step and writes a replay that follows
the insect."""
from __future__ import annotations

import runpy
from pathlib import Path

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem, TriggerType
from pydrake.systems.primitives import LogVectorOutput

from _meshcat_pages import animation_tracks, browser_path, check_insect_framed, html_commands, screenshot
from fwuav_drake.closed_loop_period import PeriodSettings, advance_period
from fwuav_drake.orbit import shipped_orbit
from fwuav_drake.systems import FlappingWingPlant, WingDeviationSchedule
from fwuav_drake.systems.flight_plan import FlightPlan

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "command_step_in_drake.py"


@pytest.fixture(scope="module")
def orbits():
    return shipped_orbit("consistent"), shipped_orbit("consistent", velocity=(0.5, 0.0, 0.0))


class _PlannedSlopes(LeafSystem):
    def __init__(self, plan: FlightPlan, slopes: np.ndarray) -> None:
        super().__init__()
        self.plan, self.slopes = plan, slopes
        self.out = self.DeclareVectorOutputPort("slopes", 60, self._calc, prerequisites_of_calc={self.time_ticket()})

    def _calc(self, context, output) -> None:
        output.SetFromVector(self.slopes[min(self.plan.locate(context.get_time()).period, len(self.slopes) - 1)])


def _open_loop(plan: FlightPlan, X0: np.ndarray, slopes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    builder = DiagramBuilder()
    plant = builder.AddSystem(FlappingWingPlant(plan=plan, initial_state=X0))
    schedule = builder.AddSystem(WingDeviationSchedule(plan=plan))
    source = builder.AddSystem(_PlannedSlopes(plan, slopes))
    builder.Connect(source.out, schedule.slopes_input)
    builder.Connect(schedule.wing_deviation_output, plant.wing_deviation_input)
    logger = LogVectorOutput(plant.state_output, builder, publish_triggers={TriggerType.kPerStep})
    simulator = Simulator(builder.Build())
    simulator.Initialize()
    simulator.AdvanceTo(plan.period_start(len(slopes)))
    log = logger.FindLog(simulator.get_context())
    return log.sample_times(), log.data().T


def test_each_period_flies_its_orbit_as_the_core_period_does(orbits):
    hover, forward = orbits
    sequence = [hover, hover, forward, forward, hover]
    plan = FlightPlan.of(sequence)
    assert [b.periods for b in plan.blocks] == [2, 2, None]
    assert plan.period_start(2) == plan.blocks[1].start_time and plan.blocks[1].time_step == forward.period / 100
    rng = np.random.default_rng(4)
    slopes = 0.3 * rng.standard_normal((5, 60))
    slopes[1] += 0.05  # a period whose slopes do not sum to zero: the deviation carries into the forward block
    t, X = _open_loop(plan, hover.X0, slopes)
    steps = plan.step_times(5)
    on_plan = np.isin(t, steps)
    assert on_plan.sum() == len(steps) == 501  # the other blocks' events are extra instants, nothing more
    extra = np.abs(X[~on_plan][:, None, :] - X[on_plan][None, :, :]).max(axis=2)
    assert np.all(extra.min(axis=1) == 0.0)  # at those instants nothing moved: their states are logged step states
    X = X[on_plan]
    state, deviation = hover.X0[None], np.zeros((1, 6))
    for p, orbit in enumerate(sequence):
        out = advance_period(orbit.model(), state, deviation, period_index=0, orbit=orbit, slopes=slopes[p][None],
                             settings=PeriodSettings(zero_sum_projection=False, clip=False))
        np.testing.assert_allclose(X[(p + 1) * 100], out.X[0], rtol=0, atol=1e-12)
        state, deviation = out.X, out.deviation


def test_a_one_orbit_plan_is_the_plain_plant(orbits):
    hover, _ = orbits
    slopes = 0.2 * np.random.default_rng(5).standard_normal((2, 60))
    t, X = _open_loop(FlightPlan.of([hover]), hover.X0, slopes)
    from fwuav_drake.systems import build_closed_loop, simulate_diagram

    plain = simulate_diagram(build_closed_loop(orbit=hover, open_loop_slopes=slopes), periods=2)
    np.testing.assert_allclose(t, plain.t, rtol=0, atol=1e-15)
    np.testing.assert_allclose(X, plain.X, rtol=0, atol=1e-11)  # round-off: the kinematics from each period start


def test_a_plan_refuses_a_model_or_a_late_start(orbits):
    plan = FlightPlan.of([orbits[0], orbits[1]])
    with pytest.raises(ValueError, match="takes its models"):
        FlappingWingPlant(orbits[0].model(), plan=plan)
    with pytest.raises(ValueError, match="at least one"):
        FlightPlan.of([])
    with pytest.raises(ValueError, match="starts at t = 0"):
        plan.check_start("x", 0.1)


def test_the_expert_needs_a_schedule_fixed_when_built():
    from expert.command_system import commanded_flight_plan
    from expert.offset_free import OffsetFreeConfig

    with pytest.raises(ValueError, match="estimate=False"):
        commanded_flight_plan("consistent", [[0.0, 0.0, 0.0]], offset_free=OffsetFreeConfig())
    with pytest.raises(ValueError, match="finite velocities"):
        commanded_flight_plan("consistent", [[np.nan, 0.0, 0.0]])


@pytest.fixture(scope="module")
def example():
    """The example's globals (``main``, ...), run as a module that is not ``__main__``."""
    return runpy.run_path(str(EXAMPLE), run_name="command_step_in_drake")


@pytest.fixture(scope="module")
def short_step(example, tmp_path_factory):
    """Forward one period, then hover one: the smallest step (2 periods), compared and replayed."""
    out = tmp_path_factory.mktemp("command_step") / "step.html"
    return example["main"](["--before", "0", "--forward", "1", "--after", "1", "--out", str(out)])


def test_the_diagram_flies_the_numpy_command_step(short_step):
    s = short_step
    assert s["max_state_difference"] < 1e-9 and s["max_reference_difference"] == 0.0
    assert s["max_slope_difference"] < 1e-6
    plan = s["flight"].plan
    assert [round(plan.orbit(p).frequency, 2) for p in range(2)] == [10.87, 11.76]  # the plant's wing beat changes
    traj = s["trajectory"]
    assert traj.X[-1, 0] - traj.X[0, 0] > 0.5 * 0.5 * plan.orbit(0).period  # it went forward
    assert s["max_position_error_mm"] < 50.0


def test_the_replay_follows_the_insect(short_step):
    page = Path(short_step["page"])
    assert page.stat().st_size < 5e6
    tracks = animation_tracks(html_commands(page))
    root = np.array([k["value"] for k in tracks["/fwuav"][".position"]])
    ground = np.array([k["value"] for k in tracks["/fwuav_ground"][".position"]])
    np.testing.assert_allclose(root[:, 0:3] - root[0, 0:3], ground[:, 0:3] - ground[0, 0:3], atol=1e-12)
    # the scene moves back (three.js x is Drake's x) by about the distance flown, times the zoom
    flown = short_step["trajectory"].X[-1, 0] - short_step["trajectory"].X[0, 0]
    assert -root[-1, 0] == pytest.approx(10.0 * flown, rel=0.3)


@pytest.mark.slow
def test_the_insect_stays_in_view_along_the_replay(short_step, tmp_path):
    browser = browser_path()
    if browser is None:
        pytest.skip("no headless Chromium")
    for ms in (500, 2500):
        check_insect_framed(screenshot(browser, Path(short_step["page"]), tmp_path / f"at{ms}.png", ms))


def test_bad_speed_is_one_line(example, capsys):
    with pytest.raises(SystemExit) as err:
        example["main"](["--speed", "nan"])
    assert err.value.code == 2 and "--speed" in capsys.readouterr().err
