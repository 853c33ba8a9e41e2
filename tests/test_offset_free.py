"""The offset-free expert (expert/offset_free.py) and the MPC on a moving orbit: the wind period map
against the model in wind, the estimator recovering a known steady wind, the scheduled orbits, the
MPC's reference advancing at v, refusals."""
from __future__ import annotations

import runpy
from pathlib import Path

import numpy as np
import pytest

from expert.mpc import MPCConfig, MPCProblem, run_mpc
from expert.offset_free import OffsetFreeConfig, period_map_in_wind, run_offset_free, spliced_slopes, wind_correction
from expert.orbit_schedule import NewtonSchedule, scheduled_orbit
from fwuav_drake.disturbances import Disturbance, PlantPerturbation
from fwuav_drake.integrators import simulate_model
from fwuav_drake.orbit import shipped_orbit

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "offset_free_wind_table.py"


@pytest.fixture(scope="module")
def hover():
    return shipped_orbit("consistent")


def test_wind_period_map_is_the_model_in_wind(hover):
    """The translated still-air period equals one period of the model given the wind (independent path)."""
    rng = np.random.default_rng(0)
    slopes = rng.uniform(-0.5, 0.5, 60)
    slopes -= np.repeat(slopes.reshape(10, 6).mean(0)[None], 10, 0).ravel()
    w = np.array([0.3, -0.2, 0.05])
    still = hover.model()
    got = period_map_in_wind(still, hover.X0, slopes, w[None], 100)[0]
    want = simulate_model(hover.model(wind=w), hover.X0, periods=1, steps_per_period=100,
                          slopes=slopes.reshape(1, 60)).X[-1]
    assert np.max(np.abs(got - want)) < 1e-10


def test_estimator_recovers_a_known_steady_wind(hover):
    """Corrections from zero recover the plant's wind from one measured period (open loop); each
    divides the prediction error by about 20 (the sensitivity is a forward difference)."""
    w_true = np.array([0.25, -0.15, 0.0])
    plant = Disturbance(wind=tuple(w_true)).plant_model(hover.model())
    slopes = np.zeros(60)
    X_end = simulate_model(plant, hover.X0, periods=1, steps_per_period=100).X[-1]
    w = np.zeros(3)
    for _ in range(3):
        dw, _ = wind_correction(hover.model(), hover.X0, slopes, X_end, w, hover.scales, steps_per_period=100)
        w = w + dw
    assert np.max(np.abs(w - w_true)) < 1e-5
    _, residual = wind_correction(hover.model(), hover.X0, slopes, X_end, w, hover.scales, steps_per_period=100)
    assert residual < 1e-3


@pytest.mark.slow
def test_offset_free_run_estimates_the_wind_and_holds_its_place(hover):
    """A short closed loop in a 0.3 m/s headwind: the estimate converges, the position error shrinks."""
    w_true = np.array([-0.3, 0.0, 0.0])
    run = run_offset_free(hover.X0, np.zeros((6, 3)), start="consistent", disturbance=Disturbance(wind=tuple(w_true)),
                          config=MPCConfig(attempts=1), offset_free=OffsetFreeConfig(schedule="newton", schedule_step=0.5),
                          rng=np.random.default_rng(0))
    assert not run.diverged
    assert np.max(np.abs(run.wind_estimates[-1] - w_true)) < 5e-3
    assert run.position_errors[-1] < 0.2 * run.position_errors.max()


def test_scheduled_orbits(hover):
    """Nearest member: a headwind keeps the heading; the Newton schedule flies backward in a tailwind."""
    o = scheduled_orbit("consistent", (0, 0, 0), (-0.48, 0, 0))
    assert np.allclose(o.air_velocity, [0.5, 0, 0]) and np.allclose(o.velocity, 0)
    ns = NewtonSchedule("consistent")
    back, psi = ns.orbit(np.zeros(3), np.array([0.1, 0, 0]), 0.0)
    assert abs(psi) < 1e-12 and np.allclose(back.air_velocity, [-0.1, 0, 0]) and np.allclose(back.velocity, 0)
    assert back.closure() < 1e-9
    same, _ = ns.orbit(np.zeros(3), np.array([0.102, 0, 0]), 0.0)  # within the resolution: the same orbit
    assert same.kinematics == back.kinematics


def test_mpc_reference_advances_with_a_moving_orbit():
    """On a moving orbit the MPC's window frame is the orbit's desired state: the orbit's own state at
    ``k T`` is at the reference, and the MPC started on the orbit stays on it over periods."""
    orbit = shipped_orbit("consistent", velocity=(0.5, 0, 0))
    p = MPCProblem(orbit, MPCConfig(attempts=1))
    for k in (1, 3):
        X = orbit.desired_state(k * orbit.period)
        assert np.max(np.abs(X[0:3] - orbit.X0[0:3])) > 0.01  # it moved
        assert np.max(np.abs(p.window_state(X, k * orbit.period) - orbit.X0)) < 1e-12
    run = run_mpc(orbit.X0, 3, problem=p, rng=np.random.default_rng(0))
    assert np.all(run.period_errors < 0.05)
    assert np.linalg.norm(run.period_start_states[-1, 0:3] - 3 * orbit.period * orbit.velocity) < 1e-3


def test_hover_window_state_is_the_state_itself(hover):
    p = MPCProblem(hover, MPCConfig())
    X = np.array(hover.X0)
    assert p.window_state(X, 5 * hover.period) is X


def test_refusals(hover):
    for bad in (dict(gain=0.0), dict(gain=np.nan), dict(schedule_step=0.0), dict(wind_step=-1.0), dict(schedule="cubic"),
                dict(max_turn_deg=-1.0), dict(max_turn_deg=270.0), dict(steady_tolerance=0.0),
                dict(fallback_solver="sqp"), dict(fallback_cost=0.0), dict(fallback_cost=np.nan)):
        with pytest.raises(ValueError):
            OffsetFreeConfig(**bad)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="commands"):
        run_offset_free(hover.X0, np.zeros((0, 3)), start="consistent", disturbance=Disturbance(), rng=rng)
    with pytest.raises(ValueError, match="commands"):
        run_offset_free(hover.X0, [[0.0, np.nan, 0.0]], start="consistent", disturbance=Disturbance(), rng=rng)
    with pytest.raises(ValueError, match="parameter errors"):
        run_offset_free(hover.X0, np.zeros((2, 3)), start="consistent", rng=rng,
                        disturbance=Disturbance(parameters=PlantPerturbation(thorax_mass=1.1)))
    with pytest.raises(ValueError, match="mode"):
        run_offset_free(hover.X0, np.zeros((2, 3)), start="consistent", disturbance=Disturbance(), rng=rng,
                        config=MPCConfig(mode="rti"))
    with pytest.raises(ValueError, match="initial state"):
        run_offset_free(np.full(18, np.nan), np.zeros((2, 3)), start="consistent", disturbance=Disturbance(), rng=rng)
    with pytest.raises(ValueError, match="beyond the shipped forward family"):
        scheduled_orbit("consistent", (0, 0, 0), (-5.0, 0, 0))
    with pytest.raises(ValueError, match="horizontal"):
        scheduled_orbit("consistent", (0, 0, 0), (0, 0, 0.3))


def test_table_script_refuses_bad_counts(tmp_path, capsys):
    main = runpy.run_path(str(EXAMPLE))["main"]
    assert main(["--out", str(tmp_path / "r.json"), "--ics", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--ics" in err[0]
    other = tmp_path / "other.json"  # made under other expert settings: not reused, nothing run
    other.write_text('{"label": "x", "settings": {"offset-free": "OffsetFreeConfig(gain=0.5)"}, "runs": {}}')
    assert main(["--out", str(other), "--ics", "1", "--variants", "reference"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "other expert settings" in err[0]
    assert other.read_text().startswith('{"label": "x"')
    assert main(["--out", str(other), "--variants", "reference,cubic"]) == 2


def test_closed_loop_trajectory_on_a_moving_orbit():
    """The recorded closed loop measures against the orbit's desired state: a zero policy from the
    moving orbit's phase-0 state stays on it (error of the order of its closure), not v t away."""
    from learn.evaluation.closed_loop import ClosedLoopConfig
    from learn.evaluation.trajectory import simulate_closed_loop

    orbit = shipped_orbit("consistent", velocity=(0.5, 0, 0))
    run = simulate_closed_loop(lambda e: np.zeros((len(e), 60)), orbit, orbit.X0, ClosedLoopConfig(periods=2))
    assert np.all(run.period_errors < 1e-3)
    assert np.max(np.abs(run.tracking_error)) < 1e-3
    assert run.X[-1, 0] > 0.5 * 2 * orbit.period * 0.9  # it did fly forward


@pytest.mark.slow
def test_the_envelope_bench_times_hover_and_the_forward_orbit_on_the_same_problems():
    import argparse

    from expert.envelope_bench import bench_envelope_expert

    out = bench_envelope_expert(argparse.Namespace(quick=True, problems=None, variant="consistent"))
    row = out["consistent"]
    assert out["problems"] == 2 and row["hover"]["accepted"] == 2 and row["forward"]["accepted"] == 2
    assert row["ratio_forward_over_hover"] == row["forward"]["median_solve_s"] / row["hover"]["median_solve_s"]


def test_crosswind_is_told_to_the_model_at_once_and_a_headwind_waits(hover):
    """``lateral_at_once``: after one period in a steady crosswind the MPC's model is given the
    estimate across the heading (the plant's wind, to the estimator's 1 %) while the orbit stays the
    hover's; without it the model waits for a steady estimate (still air in period 2)."""
    w_true = np.array([0.0, 0.2, 0.0])
    runs = {lat: run_offset_free(hover.X0, np.zeros((2, 3)), start="consistent", disturbance=Disturbance(wind=tuple(w_true)),
                                 config=MPCConfig(attempts=1), rng=np.random.default_rng(0),
                                 offset_free=OffsetFreeConfig(lateral_at_once=lat, fallback_solver=None, replan_segment=0))
            for lat in (True, False)}
    told = runs[True]
    assert np.all(told.model_winds[0] == 0) and np.all(told.scheduled_winds == 0)
    assert np.max(np.abs(told.model_winds[1] - w_true)) < 0.01 * 0.2 + 1e-3
    assert np.all(runs[False].model_winds == 0)
    assert np.array_equal(told.period_start_states[1], runs[False].period_start_states[1])  # same first period


def test_fallback_solver_keeps_the_lower_cost(hover):
    """A solve the acceptance test rejects above ``fallback_cost`` is solved again by SNOPT from the
    SQP's point; the kept solution costs no more than the SQP's alone (same start, same problem)."""
    x0 = np.array(hover.X0)
    x0[15:18] += np.array([3.0, -2.0, 4.0])  # a body-rate kick
    strict = MPCConfig(attempts=1, cost_threshold=1e-9)
    costs = {}
    for solver in ("snopt", None):
        run = run_offset_free(x0, np.zeros((1, 3)), start="consistent", disturbance=Disturbance(), config=strict,
                              offset_free=OffsetFreeConfig(fallback_solver=solver, fallback_cost=1e-9, replan_segment=0),
                              rng=np.random.default_rng(0))
        costs[solver] = run.solutions[0].cost
        assert not run.solutions[0].accepted
    assert costs["snopt"] <= costs[None]


@pytest.mark.slow
def test_reference_variant_holds_a_crosswind_the_previous_expert_lost():
    """Reference variant, 0.1 m/s crosswind from the first evaluation condition (docs/expert.md):
    the present defaults bring the vehicle back to its place, the expert without ``lateral_at_once``,
    the fallback and the re-plan loses it (the evaluation's divergence threshold)."""
    from fwuav_drake.orbit import default_orbit
    from learn.evaluation.closed_loop import DEFAULT_DIVERGENCE_THRESHOLD
    from learn.evaluation.initial_conditions import evaluation_initial_conditions

    orbit = default_orbit("reference")
    x0 = evaluation_initial_conditions(orbit).kept_only().X0[0]
    common = dict(start="reference", disturbance=Disturbance.steady_wind(0.1, (0, 1, 0)), config=MPCConfig(attempts=1),
                  rng=np.random.default_rng(0), divergence_threshold=DEFAULT_DIVERGENCE_THRESHOLD)
    now = run_offset_free(x0, np.zeros((5, 3)), offset_free=OffsetFreeConfig(), **common)
    assert not now.diverged and now.position_errors[-1] < 2e-3 and now.period_errors[-1] < 2.0
    before = run_offset_free(x0, np.zeros((5, 3)), offset_free=OffsetFreeConfig(lateral_at_once=False, fallback_solver=None,
                                                                               lateral_gate=False, replan_segment=0),
                             **common)
    assert before.diverged


def test_docs_wind_table_is_the_committed_runs():
    """The table in docs/expert.md is the example's ``--table`` of the committed run files."""
    root = Path(__file__).resolve().parents[1]
    files = [root / "docs" / "data" / "offset_free_wind" / n
             for n in ("previous_two_conditions.json", "before_replanning.json", "present.json")]
    table = runpy.run_path(str(EXAMPLE))["table"](files)
    assert len(table.splitlines()) > 50
    assert table in (root / "docs" / "expert.md").read_text()


def test_forward_only_schedule_turns_into_a_tailwind_at_the_rate_given():
    """``forward_only``: a tailwind is not flown backward but turned into by at most ``max_turn`` per
    period (the hover turned while the air comes from behind); a crosswind is met by the component
    along the turned heading. The default schedule flies backward (test_scheduled_orbits)."""
    from fwuav_drake.periodic_orbit import turned_orbit

    ns = NewtonSchedule("consistent", forward_only=True)
    turn = np.radians(30.0)
    o, psi = ns.orbit(np.zeros(3), np.array([0.1, 0, 0]), 0.0, turn)
    assert abs(abs(psi) - turn) < 1e-12 and np.allclose(o.air_velocity, 0) and np.allclose(o.velocity, 0)
    assert np.allclose(o.X0[3:12], turned_orbit(shipped_orbit("consistent"), psi).X0[3:12])
    o, psi = ns.orbit(np.zeros(3), np.array([0.0, 0.2, 0.0]), 0.0, turn)
    assert abs(psi + turn) < 1e-12
    assert np.allclose(o.air_velocity, 0.1 * np.array([np.cos(psi), np.sin(psi), 0.0]), atol=1e-12)


def test_part_period_map_in_wind_is_the_model_in_wind_at_that_segment(hover):
    """``segments=m``: the state after m of the 10 segments equals the model given the wind, recorded
    at that instant (independent path: ``simulate_model`` with a per-segment record)."""
    rng = np.random.default_rng(1)
    slopes = rng.uniform(-0.5, 0.5, 60)
    slopes -= np.repeat(slopes.reshape(10, 6).mean(0)[None], 10, 0).ravel()
    w = np.array([-0.1, 0.4, 0.0])
    traj = simulate_model(hover.model(wind=w), hover.X0, periods=1, steps_per_period=100, slopes=slopes.reshape(1, 60),
                          record_every=10)
    for m in (3, 5):
        got = period_map_in_wind(hover.model(), hover.X0, slopes, w[None], 100, segments=m)[0]
        assert np.max(np.abs(got - traj.X[m])) < 1e-10


def test_part_period_estimate_recovers_a_crosswind(hover):
    """Half a period measured is enough to recover a steady wind (open loop, corrections from zero)."""
    w_true = np.array([0.05, 0.5, 0.0])
    traj = simulate_model(Disturbance(wind=tuple(w_true)).plant_model(hover.model()), hover.X0, periods=1,
                          steps_per_period=100, record_every=10)
    w = np.zeros(3)
    for _ in range(3):
        dw, _ = wind_correction(hover.model(), hover.X0, np.zeros(60), traj.X[5], w, hover.scales,
                                steps_per_period=100, segments=5)
        w = w + dw
    assert np.max(np.abs(w - w_true)) < 1e-4


def test_spliced_slopes_keep_the_first_segments_and_the_zero_sum():
    rng = np.random.default_rng(2)
    a, b = (rng.normal(size=(10, 6)) for _ in range(2))
    a -= a.mean(0)
    b -= b.mean(0)
    out = spliced_slopes(a.ravel(), b.ravel(), 4).reshape(10, 6)
    assert np.array_equal(out[:4], a[:4])
    assert np.max(np.abs(out.sum(0))) < 1e-12
    d = out[4:] - b[4:]  # the second part moved by one constant per channel
    assert np.max(np.abs(d - d[0])) < 1e-12
    assert np.max(np.abs(spliced_slopes(a.ravel(), b.ravel(), 0) - b.ravel())) < 1e-12


def test_new_option_refusals():
    for bad in (-1, 10, 2.5, True):
        with pytest.raises(ValueError, match="replan_segment"):
            OffsetFreeConfig(replan_segment=bad)


def test_pinned_start_problem_holds_the_flown_slopes(hover):
    """The re-plan's problem keeps the first segments' slopes as given (to 1e-8) and each period's
    zero sum, and optimises the rest."""
    from expert.offset_free import PinnedStartProblem

    x0 = np.array(hover.X0)
    x0[15:18] += np.array([0.5, -0.3, 0.2])
    base = MPCProblem(hover, MPCConfig(attempts=1))
    pinned = np.random.default_rng(3).uniform(-0.05, 0.05, 18) * base.bound
    sol = PinnedStartProblem(base, pinned).solve(x0, rng=np.random.default_rng(0))
    assert np.max(np.abs(sol.slopes[:18] - pinned)) < 1e-8
    assert np.max(np.abs(sol.slopes.reshape(2, 10, 6).sum(1))) < 1e-8
    assert np.max(np.abs(sol.slopes[18:])) > 1e-3 and np.isfinite(sol.cost)


@pytest.mark.slow
def test_replan_within_the_period_tells_the_model_a_crosswind_in_the_first_period(hover):
    """``replan_segment=3``: the first period of a 0.3 m/s crosswind is re-planned with the wind
    estimated from its first 3 segments (the plant's, to 2 %); it ends nearer its place than the
    same period flown without the re-plan."""
    w_true = np.array([0.0, 0.3, 0.0])
    runs = {m: run_offset_free(hover.X0, np.zeros((1, 3)), start="consistent", disturbance=Disturbance(wind=tuple(w_true)),
                               config=MPCConfig(attempts=1), rng=np.random.default_rng(0),
                               offset_free=OffsetFreeConfig(replan_segment=m, lateral_gate=True))
            for m in (0, 3)}
    assert runs[3].replanned_periods == (0,) and runs[0].replanned_periods == ()
    assert np.max(np.abs(runs[3].model_winds[0] - w_true)) < 0.02 * 0.3
    assert np.all(runs[0].model_winds[0] == 0)
    assert runs[3].period_errors[-1] < runs[0].period_errors[-1]


@pytest.mark.slow
def test_lateral_gate_tells_a_crosswind_at_once_and_holds_back_a_wind_along_the_heading(hover):
    """``lateral_gate``: after one period the model is told the estimate's lateral part at once only
    when it changed more across the heading than along it (a wind mostly across); a wind mostly along
    the heading keeps the model in still air until the estimate is steady."""
    told = {}
    for w in ((0.1, 0.3, 0.0), (0.3, 0.1, 0.0)):
        run = run_offset_free(hover.X0, np.zeros((2, 3)), start="consistent", disturbance=Disturbance(wind=w),
                              config=MPCConfig(attempts=1), rng=np.random.default_rng(0),
                              offset_free=OffsetFreeConfig(lateral_gate=True, replan_segment=0, fallback_solver=None))
        told[w] = run.model_winds[1]
    assert abs(told[(0.1, 0.3, 0.0)][1] - 0.3) < 0.01 and told[(0.1, 0.3, 0.0)][0] == 0
    assert np.all(told[(0.3, 0.1, 0.0)] == 0)


def test_replanned_model_wind_moves_only_the_crosswind_and_is_gated():
    """The re-plan's model wind: the part across the heading moved to the estimate's (by at most
    ``schedule_step``), none within ``steady_tolerance``, none for a change mostly along the heading."""
    from expert.offset_free_replan import mostly_across, replanned_model_wind

    of = OffsetFreeConfig(schedule_step=0.5)
    told = np.array([0.2, 0.0, 0.0])
    wind, lateral = replanned_model_wind(told, np.array([0.3, 0.4, 0.0]), np.array([0.1, 0.4, 0.0]), 0.0, of)
    assert np.allclose(wind, [0.2, 0.4, 0.0]) and lateral == pytest.approx(0.4)
    heading = np.pi / 2  # across is -x
    wind, _ = replanned_model_wind(np.zeros(3), np.array([-0.9, 0.0, 0.0]), np.array([-0.9, 0.0, 0.0]), heading, of)
    assert np.allclose(wind, [-0.5, 0.0, 0.0])  # clipped at schedule_step
    assert replanned_model_wind(told, np.array([0.2, 0.04, 0.0]), np.array([0.0, 0.04, 0.0]), 0.0, of) is None
    gust = np.array([0.3, 0.09, 0.0])  # a gust along the heading with a spurious lateral part
    assert not mostly_across(gust, 0.0) and mostly_across(gust, np.pi / 2)
    assert replanned_model_wind(np.zeros(3), gust, gust, 0.0, of) is None
    assert replanned_model_wind(np.zeros(3), gust, gust, 0.0, OffsetFreeConfig(lateral_gate=False)) is not None
