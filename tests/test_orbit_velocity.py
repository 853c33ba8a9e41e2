"""Orbits at a commanded velocity: the desired state with its translation, the hover left bit for bit
as it was, the closed-loop period against a moving orbit, solving with a velocity or a wind (and the
two agreeing), and the files recording velocity and wind."""
from __future__ import annotations

import json

import numpy as np
import pytest

from expert.orbit_finder import OrbitSolveOptions, solve_orbit
from expert.orbit_variables import VARIABLE_INDEX, variables_from_orbit
from fwuav_drake.closed_loop_period import PeriodSettings, advance_period
from fwuav_drake.integrators import simulate_model
from fwuav_drake.orbit import HoverOrbit, default_orbit, load_orbit, save_orbit, shipped_orbit
from fwuav_drake.tracking import normalised_error, weighted_error_norm


@pytest.fixture(scope="module")
def forward():
    return shipped_orbit("consistent", velocity=(0.5, 0.0, 0.0))


def test_a_hover_is_what_it_was_bit_for_bit():
    orbit = default_orbit("consistent")
    assert not orbit.is_moving and "velocity" not in orbit.fingerprint() and "wind" not in orbit.fingerprint()
    K = orbit.steps_per_period
    one = orbit.samples.X
    old = np.concatenate([orbit.X0[None], one[1:-1], orbit.X0[None], one[1:-1], orbit.X0[None]])  # the old tiling
    assert np.array_equal(orbit.reference_states(periods=2), old)
    t = np.arange(2 * K + 1) * orbit.period / K
    assert np.array_equal(orbit.desired_state(t), old)
    assert np.array_equal(orbit.desired_state(3 * orbit.period), orbit.X0)
    # scales computed by the old rule on the samples themselves
    from fwuav_drake.tracking import perturbation_scales

    fresh = HoverOrbit(variant=orbit.variant, kinematics=orbit.kinematics, X0=orbit.X0, morphology=orbit.morphology)
    assert np.array_equal(fresh.scales, perturbation_scales(fresh.samples.X))


def test_the_desired_state_advances_at_the_velocity(forward):
    K, T = forward.steps_per_period, forward.period
    run = simulate_model(forward.model(), forward.X0, periods=3, steps_per_period=K)
    assert np.allclose(run.X[K, 0:3] - forward.X0[0:3], forward.velocity * T, atol=1e-12)
    err = forward.trajectory_error(run.t, run.X, steps_per_period=K)
    assert np.max(err) < 1e-8  # every step, the translation included
    assert forward.closure(100) <= 1e-9
    # against the period-start state alone the same trajectory is far off (0.04 m per period)
    assert weighted_error_norm(run.X[K], forward.X0, forward.scales) > 10
    np.testing.assert_array_equal(forward.normalised_error(run.t[K], run.X[K]),
                                  normalised_error(run.X[K], forward.desired_state(T), forward.scales))


def test_the_closed_loop_period_tracks_a_moving_orbit(forward):
    settings = PeriodSettings()
    X = forward.X0[None].copy()
    delta = np.zeros((1, 6))
    for k in range(3):
        out = advance_period(forward.model(), X, delta, period_index=k, settings=settings, orbit=forward,
                             slopes=np.zeros((1, 60)))
        assert out.error[0] < 1e-8
        X, delta = out.X, out.deviation
    old = advance_period(forward.model(), forward.X0[None], np.zeros((1, 6)), period_index=0, settings=settings,
                         reference_state=forward.X0, scales=forward.scales, slopes=np.zeros((1, 60)))
    assert old.error[0] > 10  # what tracking the phase-0 state would do
    with pytest.raises(ValueError, match="not both"):
        advance_period(forward.model(), X, delta, period_index=0, settings=settings, orbit=forward,
                       reference_state=forward.X0, scales=forward.scales, slopes=np.zeros((1, 60)))


def test_hover_period_through_the_orbit_equals_the_reference_state_one():
    orbit = default_orbit("consistent")
    X = orbit.X0[None] + np.r_[1e-4, np.zeros(17)]
    kw = dict(period_index=2, settings=PeriodSettings(), slopes=np.full((1, 60), 0.01))
    a = advance_period(orbit.model(), X, np.zeros((1, 6)), orbit=orbit, **kw)
    b = advance_period(orbit.model(), X, np.zeros((1, 6)), reference_state=orbit.X0, scales=orbit.scales, **kw)
    assert np.array_equal(a.X, b.X) and np.array_equal(a.error, b.error)


def test_files_record_velocity_and_wind_and_old_files_mean_hover(forward, tmp_path):
    windy = shipped_orbit("consistent", velocity=(0.0, 0.0, 0.0), wind=(0.0, 0.3, 0.0))
    for orbit in (forward, windy):
        back = load_orbit(save_orbit(orbit, tmp_path / "o.json"))
        assert np.array_equal(back.velocity, orbit.velocity) and np.array_equal(back.wind, orbit.wind)
        assert back.fingerprint() == orbit.fingerprint()
    hover = default_orbit("consistent")
    data = json.loads(save_orbit(hover, tmp_path / "h.json").read_text())
    assert "velocity" not in data  # a still-air hover's file is the one written before orbits moved
    assert set(data) == {"format", "format_version", "variant", "model", "kinematics", "frequency", "X0",
                         "perturbation_scales", "steps_per_period", *hover.info}
    old = load_orbit(tmp_path / "h.json")
    assert not old.is_moving and not np.any(old.wind)
    assert forward.fingerprint()["velocity"] == [0.5, 0.0, 0.0]


@pytest.mark.parametrize("bad", [(np.nan, 0, 0), (1.0, 0.0), "fast", (np.inf, 0, 0)])
def test_velocity_and_wind_must_be_three_finite_numbers(bad):
    orbit = default_orbit("consistent")
    for kw in ({"velocity": bad}, {"wind": bad}):
        with pytest.raises(ValueError, match="must be three finite numbers"):
            HoverOrbit(variant=orbit.variant, kinematics=orbit.kinematics, X0=orbit.X0, morphology=orbit.morphology,
                       **kw)
        with pytest.raises(ValueError, match="must be three finite numbers"):
            solve_orbit(orbit, options=OrbitSolveOptions(solver="newton", formulation="single", verbose=0), **kw)


def test_wind_is_the_same_problem_in_the_air_frame():
    """Hovering in place in a 0.3 m/s head wind along -x = flying forward at 0.3 m/s in still air:
    the same kinematics, the start velocity shifted by the wind, both periodic on their own model."""
    hover = default_orbit("consistent")
    opts = OrbitSolveOptions(solver="newton", formulation="single", verbose=0, tolerance=1e-10)
    w = np.array([-0.3, 0.0, 0.0])
    in_wind = solve_orbit(hover, options=opts, velocity=(0.0, 0.0, 0.0), wind=w).orbit
    in_air = solve_orbit(hover, options=opts, velocity=-w).orbit
    za, zb = variables_from_orbit(in_wind.kinematics, in_wind.X0), variables_from_orbit(in_air.kinematics, in_air.X0)
    v = slice(VARIABLE_INDEX["xdot0_x"], VARIABLE_INDEX["xdot0_z"] + 1)
    np.testing.assert_allclose(za[v] - w, zb[v], atol=1e-7)
    other = [i for i in range(20) if i not in range(v.start, v.stop)]
    np.testing.assert_allclose(za[other], zb[other], atol=1e-7)
    assert in_wind.closure() <= 1e-9 and in_air.closure() <= 1e-9
    assert not in_wind.is_moving and np.array_equal(in_wind.wind, w)
    # the windy orbit is periodic only with its wind: in still air it drifts off
    still = simulate_model(in_wind.model(wind=np.zeros(3)), in_wind.X0, periods=1).X[-1]
    assert weighted_error_norm(still, in_wind.X0, in_wind.scales) > 1.0


def test_cli_solve_with_a_velocity_writes_a_moving_orbit(tmp_path, capsys):
    from expert.orbit_finder import orbit_diagnostics
    from fwuav_drake.cli import main
    from fwuav_drake.orbit import shipped_orbit_path

    out = tmp_path / "fwd.json"
    argv = ["orbit", "solve", "--init", str(shipped_orbit_path("consistent")), "--velocity", "0.2,0,0",
            "--solver", "newton", "--formulation", "single", "--out", str(out), "-v", "0"]
    assert main(argv) == 0
    orbit = load_orbit(out)
    assert np.array_equal(orbit.velocity, [0.2, 0.0, 0.0]) and orbit.closure() <= 1e-9
    assert orbit_diagnostics(orbit)["residuals"]["scaled_max_abs"] < 1e-8
    assert json.loads(out.read_text())["objective"]["name"] == "power"  # the default for a moving orbit


def test_a_forward_orbit_becomes_a_hover_in_the_head_wind_without_continuation():
    forward = shipped_orbit("consistent", velocity=(0.3, 0.0, 0.0))
    opts = OrbitSolveOptions(solver="newton", formulation="single", verbose=0, tolerance=1e-10)
    sol = solve_orbit(forward, options=opts, velocity=(0.0, 0.0, 0.0), wind=(-0.3, 0.0, 0.0))
    assert "continuation_members" not in sol.iterations  # the same air-relative velocity: nothing to continue
    assert sol.orbit.closure() <= 1e-9 and not sol.orbit.is_moving
    np.testing.assert_allclose(sol.orbit.X0[12:15], forward.X0[12:15] + [-0.3, 0.0, 0.0], atol=1e-9)
    assert sol.orbit.kinematics.f == pytest.approx(forward.kinematics.f, abs=1e-9)
