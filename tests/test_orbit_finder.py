"""Orbit finder: shipped orbits, residuals, supplied Jacobians vs central differences, bad input,
solver failure, and (slow) solves from the reference orbit and from a perturbed guess."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from expert.orbit_bounds import check_guess, default_bounds, perturbed_guess
from expert.orbit_finder import OrbitSolveOptions, solve_orbit
from expert.orbit_problem import OrbitProblem
from expert.orbit_variables import (
    FD_STEPS,
    NODE_FD_STEPS,
    RESIDUAL_SCALES,
    VARIABLE_NAMES,
    initial_state_from_variables,
    kinematics_from_variables,
    unscaled_residuals,
    variables_from_orbit,
)
from fwuav_drake.integrators import simulate_model
from fwuav_drake.orbit import default_orbit, load_orbit, shipped_orbit
from fwuav_drake.tracking import perturbation_scales, tracking_error

REFERENCE_OBJECTIVE = 0.0787  # the reference implementation's value for its orbit


def _blocks(e):
    e = np.abs(np.asarray(e))
    return np.array([e[0:3].max(), e[3:6].max(), e[6:9].max(), e[9:12].max()])


# --------------------------------------------------------------------------------- reference orbit
def test_reference_orbit_closure_matches_stored_trajectory(reference_orbit, reference_traj):
    """Our one-period closure of the shipped reference orbit, integrated finely (1600 steps),
    matches the stored (ode45) trajectory's closure at t = T block by block (within 2x); the
    100-step residuals stored in the file are the ones recomputed here."""
    t, X, Xd = reference_traj["t"], reference_traj["X"], reference_traj["X_dot"].T
    T = reference_orbit.period
    i = int(np.searchsorted(t, T)) - 1  # cubic Hermite interpolation of the stored samples at T
    hh = t[i + 1] - t[i]
    s = (T - t[i]) / hh
    XT = ((2 * s**3 - 3 * s**2 + 1) * X[i] + (s**3 - 2 * s**2 + s) * hh * Xd[i]
          + (-2 * s**3 + 3 * s**2) * X[i + 1] + (s**3 - s**2) * hh * Xd[i + 1])  # fmt: skip
    stored = _blocks(tracking_error(XT, X[0]))
    fine = simulate_model(reference_orbit.model(), reference_orbit.X0, periods=1, steps_per_period=1600)
    ours = _blocks(tracking_error(fine.X[-1], reference_orbit.X0))
    ratio = ours / stored
    assert np.all((ratio > 0.5) & (ratio < 2.0)), (ours, stored)
    # the file reports the project-default (100-step) residuals, and they are what we get
    res = reference_orbit.info["residuals"]
    assert res["steps_per_period"] == 100
    coarse = simulate_model(reference_orbit.model(), reference_orbit.X0, periods=1, steps_per_period=100)
    again = unscaled_residuals(coarse.X[-1], reference_orbit.X0)
    for k in ("position_m", "attitude_rad", "velocity_m_s", "angular_velocity_rad_s"):
        assert res[k] == pytest.approx(again[k], rel=1e-9)
    assert 1e-6 < res["position_m"] < 1e-5 and 1e-3 < res["angular_velocity_rad_s"] < 1e-2
    assert reference_orbit.info["objective"]["value"] == pytest.approx(REFERENCE_OBJECTIVE, rel=2e-3)


def test_reference_objective_matches_the_reference_value(reference_orbit):
    """The energy objective of the reference orbit (100-step trapezoid) is the reference's 0.0787."""
    p = OrbitProblem(variant="reference", morphology=reference_orbit.morphology)
    ev = p.evaluate(variables_from_orbit(reference_orbit.kinematics, reference_orbit.X0), derivatives=False)
    assert ev.objective == pytest.approx(REFERENCE_OBJECTIVE, rel=2e-3)
    closure = simulate_model(reference_orbit.model(), reference_orbit.X0, periods=1, steps_per_period=100).X[-1]
    np.testing.assert_allclose(ev.residual * RESIDUAL_SCALES, tracking_error(closure, reference_orbit.X0), atol=1e-15)


# --------------------------------------------------------------------------------- consistent orbit
def test_consistent_orbit_is_periodic_and_complete():
    orbit = default_orbit("consistent")
    assert orbit.variant == "consistent" and orbit.model().variant == "consistent"
    traj = simulate_model(orbit.model(), orbit.X0, periods=1, steps_per_period=100)
    res = unscaled_residuals(traj.X[-1], orbit.X0)
    for k in ("position_m", "attitude_rad", "velocity_m_s", "angular_velocity_rad_s", "state_max_abs"):
        assert res[k] <= 1e-8, (k, res[k])
    assert np.linalg.norm(traj.X[-1, 0:3] - orbit.X0[0:3]) <= 1e-7
    np.testing.assert_allclose(orbit.scales, perturbation_scales(traj.X), rtol=1e-12)
    info = orbit.info
    assert info["residuals"]["steps_per_period"] == 100
    for k in ("position_m", "attitude_rad", "velocity_m_s", "angular_velocity_rad_s"):
        assert info["residuals"][k] <= 1e-12  # stored values: round-off level, like the recomputed ones
    assert info["solver"]["success"] is True
    assert len(info["floquet"]["multiplier_moduli"]) == 12
    # the orbit differs from the reference orbit (which does not close under this variant)
    ref = shipped_orbit("reference-verbatim")
    drift = simulate_model(orbit.model().replace(kinematics=ref.kinematics), ref.X0, periods=1).X[-1]
    assert np.linalg.norm(drift[0:3]) > 1e-3


def test_cli_simulate_default_consistent_orbit_returns():
    out = subprocess.run([sys.executable, "-m", "fwuav_drake.cli", "simulate", "--variant", "consistent",
                          "--periods", "1"], capture_output=True, text=True, check=True)  # fmt: skip
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    assert summary["closure_position_m"] <= 1e-7


# --------------------------------------------------------------------------------- gradients
def _drake_jacobian(problem, x):
    """The Jacobians as SNOPT/IPOPT receive them: through the AutoDiff path of the program."""
    from pydrake.autodiffutils import ExtractGradient, InitializeAutoDiff

    from expert.orbit_program import build_orbit_program

    prog, xvars, defect_binding, cost_binding = build_orbit_program(problem, x)
    x_ad = InitializeAutoDiff(x)
    cval = prog.EvalBinding(defect_binding, x_ad)
    J = ExtractGradient(cval)
    g = ExtractGradient(np.atleast_1d(prog.EvalBinding(cost_binding, x_ad)))[0]
    r = prog.EvalBinding(defect_binding, x)
    return r, J, g


@pytest.mark.parametrize("nodes", [1, 4])
def test_supplied_jacobians_match_central_differences(reference_orbit, nodes):
    """Defect and objective gradients handed to the solver equal central differences of the
    program's own (double) constraint and cost, column by column with one simulation per column,
    to 1e-6 relative (same steps; across the map's small jumps no finer agreement is defined)."""
    p = OrbitProblem(variant="reference", morphology=reference_orbit.morphology, nodes=nodes)
    x = p.initial_guess(variables_from_orbit(reference_orbit.kinematics, reference_orbit.X0))
    r, J, g = _drake_jacobian(p, x)
    np.testing.assert_allclose(r, p.evaluate(x, derivatives=False).residual, rtol=0, atol=1e-14)
    cols = [VARIABLE_NAMES.index(n) for n in ("beta", "phi_K", "theta_a", "f", "theta_B0", "W", "xdot0_x")]
    if nodes > 1:
        cols += [20 + 3, 20 + 12 + 10, 20 + 24 + 6]  # node eta, Omega, xdot entries
    steps = np.concatenate([FD_STEPS, np.tile(NODE_FD_STEPS, nodes - 1)])
    fresh = OrbitProblem(variant="reference", morphology=reference_orbit.morphology, nodes=nodes, R_ref=p.R_ref)
    for c in cols:
        xp, xm = x.copy(), x.copy()
        xp[c] += steps[c]
        xm[c] -= steps[c]
        ep, em = fresh.evaluate(xp, derivatives=False), fresh.evaluate(xm, derivatives=False)
        fd = (ep.residual - em.residual) / (2 * steps[c])
        scale = np.max(np.abs(J[:, c]))
        assert scale > 0
        np.testing.assert_allclose(J[:, c], fd, rtol=0, atol=1e-6 * scale, err_msg=p.variable_names[c])
        fd_g = (ep.objective - em.objective) / (2 * steps[c])
        assert g[c] == pytest.approx(fd_g, rel=1e-6, abs=1e-6 * np.max(np.abs(g)))


def test_jacobian_steps_are_above_the_jump_scale(reference_orbit):
    """Halving the central-difference steps changes the Jacobian by about a percent at most: the
    steps average over the map's jumps instead of resolving single ones."""
    z = variables_from_orbit(reference_orbit.kinematics, reference_orbit.X0)
    p1 = OrbitProblem(variant="reference", morphology=reference_orbit.morphology)
    p2 = OrbitProblem(variant="reference", morphology=reference_orbit.morphology, fd_steps=FD_STEPS / 2)
    J1, J2 = p1.evaluate(z).jacobian, p2.evaluate(z).jacobian
    lon = [0, 2, 4, 6, 8, 10]  # longitudinal rows (the lateral ones are round-off)
    informative = [i for i, n in enumerate(VARIABLE_NAMES) if n != "xdot0_y"]
    A, B = J1[np.ix_(lon, informative)], J2[np.ix_(lon, informative)]
    rel = np.linalg.norm(A - B) / np.linalg.norm(A)
    assert rel < 3e-2


@pytest.mark.parametrize("nodes", [1, 4])
def test_program_gets_linearly_independent_defect_rows(reference_orbit, nodes):
    """The symmetric hover's lateral rows depend on the lateral start state only through xdot0_y:
    exactly 5 rows are dependent (rank 12 K - 5). Those, and only those, are left out of the
    program; they are lateral and satisfied to round-off, and the kept rows have full rank."""
    from expert.orbit_program import independent_rows

    p = OrbitProblem(variant="reference", morphology=reference_orbit.morphology, nodes=nodes)
    x = p.initial_guess(variables_from_orbit(reference_orbit.kinematics, reference_orbit.X0))
    ev = p.evaluate(x)
    rows = independent_rows(ev.jacobian, ev.residual)
    assert len(rows) == 12 * nodes - 5 == np.linalg.matrix_rank(ev.jacobian, tol=1e-8 * np.abs(ev.jacobian).max())
    assert np.linalg.matrix_rank(ev.jacobian[rows]) == len(rows)
    dropped = sorted(set(range(12 * nodes)) - set(rows.tolist()))
    lateral = {"y", "R_roll", "R_yaw", "xdot_y", "Omega_x", "Omega_z"}
    assert all(p.residual_names[i].split("[")[1].rstrip("]") in lateral for i in dropped)
    assert np.max(np.abs(ev.residual[dropped])) <= 1e-10
    # a dependent row that is not satisfied is never left out
    J = np.array([[1.0, 0.0], [2.0, 0.0], [0.0, 1.0]])
    np.testing.assert_array_equal(independent_rows(J, np.zeros(3)), [1, 2])
    np.testing.assert_array_equal(independent_rows(J, np.array([1e-3, 0.0, 0.0])), [0, 1, 2])


def test_stall_rule_stops_only_when_near_feasible_points_stop_improving():
    """The stall monitor never stops a walk through infeasible points, stops once the recent
    near-feasible points no longer beat the earlier ones by the relative tolerance, and keeps the
    best near-feasible point it saw."""
    from expert.orbit_program import _Stalled, _StallMonitor
    from expert.orbit_problem import Evaluation

    def ev(objective, defect, tag):
        x = np.full(3, float(tag))
        return Evaluation(x=x, residual=np.array([defect]), jacobian=None, objective=objective,
                          objective_gradient=None, X_start=np.zeros((1, 18)), X_end=np.zeros((1, 18)),
                          samples=np.zeros((1, 2, 18)))  # fmt: skip

    mon = _StallMonitor(window=4, tolerance=1e-4, near_feasible=1e-4, start=ev(1.0, 0.0, 0))
    observe = mon.chain(None)
    for i in range(1, 20):  # a long walk far from feasibility, objective falling: never stopped
        observe(ev(1.0 - 0.01 * i, 1e-1, i), i)
    observe(ev(0.5, 1e-5, 20), 20)  # first near-feasible point after the walk: a big gain
    observe(ev(0.49, 1e-3, 21), 21)
    assert mon.best_objective == 0.5 and mon.best_x[0] == 20
    with pytest.raises(_Stalled):
        for i in range(22, 40):  # near-feasible points that improve by < 1e-4 relative
            observe(ev(0.5 - 1e-6 * (i - 21), 5e-5, i), i)
    assert 0.5 - 1e-5 < mon.best_objective < 0.5 and mon.best_x[0] > 21
    assert "improved the objective" in mon.reason
    off = _StallMonitor(window=None, tolerance=1e-4, near_feasible=1e-4, start=ev(1.0, 0.0, 0)).chain(None)
    for i in range(1, 40):
        off(ev(1.0, 0.0, i), i)  # window None: the rule is off


# --------------------------------------------------------------------------------- bad input
def test_bad_guesses_and_bounds_give_clear_errors(reference_orbit):
    z = variables_from_orbit(reference_orbit.kinematics, reference_orbit.X0)
    lb, ub = default_bounds()
    bad = z.copy()
    bad[VARIABLE_NAMES.index("theta_m")] = 1.0
    with pytest.raises(ValueError, match="outside the bounds: theta_m"):
        solve_orbit(reference_orbit, guess=bad)
    nan = z.copy()
    nan[VARIABLE_NAMES.index("f")] = np.nan
    with pytest.raises(ValueError, match="not finite in: f"):
        solve_orbit(reference_orbit, guess=nan)
    lb2, ub2 = lb.copy(), ub.copy()
    lb2[0], ub2[0] = 0.3, 0.2
    with pytest.raises(ValueError, match="infeasible bounds.*beta"):
        solve_orbit(reference_orbit, options=OrbitSolveOptions(bounds=(lb2, ub2)))
    lb3 = lb.copy()
    lb3[VARIABLE_NAMES.index("phi_m")] = np.radians(80)
    with pytest.raises(ValueError, match=r"no point in the box satisfies \|phi_0\| \+ phi_m"):
        check_guess(z, lb3, ub)
    over = z.copy()
    over[VARIABLE_NAMES.index("psi_m")] = np.radians(4.9)
    over[VARIABLE_NAMES.index("psi_0")] = np.radians(-1)
    with pytest.raises(ValueError, match="violates psi_m - psi_0 <= 5 deg"):
        check_guess(over, lb, ub)
    with pytest.raises(ValueError, match="unknown solver"):
        OrbitSolveOptions(solver="fmincon")


def test_failed_solve_exits_nonzero_and_writes_no_file(tmp_path):
    """A Newton run capped at one iteration cannot close the consistent orbit from the reference
    one: exit status 3, the status and the violated constraints on the output, no orbit file."""
    out = tmp_path / "orbit.json"
    proc = subprocess.run([sys.executable, "-m", "fwuav_drake.cli", "orbit", "solve", "--variant", "consistent",
                           "--solver", "newton", "--max-iterations", "1", "--no-polish", "--out", str(out),
                           "-v", "0"], capture_output=True, text=True)  # fmt: skip
    assert proc.returncode == 3, proc.stderr
    assert not out.exists() and not list(tmp_path.iterdir())
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["success"] is False and "newton" in summary["status"]
    assert any(v.startswith("periodicity[") for v in summary["violated"])
    assert "violated" in proc.stderr


def test_perturbed_guess_is_seeded_and_inside_bounds(reference_orbit):
    z = variables_from_orbit(reference_orbit.kinematics, reference_orbit.X0)
    lb, ub = default_bounds()
    a = perturbed_guess(z, 0.02, np.random.default_rng(7), lb, ub)
    b = perturbed_guess(z, 0.02, np.random.default_rng(7), lb, ub)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(np.abs(a - z), 0.02 * (ub - lb), rtol=1e-12)
    check_guess(a, lb, ub)


def test_orbit_variables_round_trip(reference_orbit):
    z = variables_from_orbit(reference_orbit.kinematics, reference_orbit.X0)
    np.testing.assert_allclose(initial_state_from_variables(z), reference_orbit.X0, atol=1e-15)
    assert kinematics_from_variables(z).to_dict() == pytest.approx(reference_orbit.kinematics.to_dict())


# --------------------------------------------------------------------------------- slow solves
def _report_distance(z0, z):
    lines = [f"{n:10s} {a: .8f} -> {b: .8f}  ({b - a:+.3e})" for n, a, b in zip(VARIABLE_NAMES, z0, z)]
    print("\n" + "\n".join(lines))


@pytest.mark.slow
@pytest.mark.parametrize("solver,formulation", [("snopt", "multiple"), ("newton", "single")])
def test_reference_solve_from_reference_orbit(reference_orbit, solver, formulation):
    """From the shipped reference orbit: residuals <= 1e-8 and objective <= 1.01 x 0.0787. The
    Newton method gives the nearest periodic orbit (every parameter within 1e-3); SNOPT finds a
    better local optimum farther away (distances printed)."""
    z0 = variables_from_orbit(reference_orbit.kinematics, reference_orbit.X0)
    sol = solve_orbit(reference_orbit, options=OrbitSolveOptions(solver=solver, formulation=formulation,
                                                                 nodes=10, verbose=0))  # fmt: skip
    _report_distance(z0, sol.z)
    assert np.max(np.abs(sol.residual_scaled)) <= 1e-8
    assert sol.objective <= 1.01 * REFERENCE_OBJECTIVE
    if solver == "newton":
        assert np.max(np.abs(sol.z - z0)) < 1e-3
    traj = simulate_model(sol.orbit.model(), sol.orbit.X0, periods=1)
    assert np.max(np.abs(traj.X[-1] - sol.orbit.X0)) <= 1e-8


@pytest.mark.slow
def test_perturbed_guess_converges_back(reference_orbit):
    z0 = variables_from_orbit(reference_orbit.kinematics, reference_orbit.X0)
    lb, ub = default_bounds()
    guess = perturbed_guess(z0, 0.02, np.random.default_rng(2024), lb, ub)
    sol = solve_orbit(reference_orbit, guess=guess,
                      options=OrbitSolveOptions(solver="snopt", formulation="multiple", nodes=10, verbose=0))
    _report_distance(z0, sol.z)
    assert np.max(np.abs(sol.residual_scaled)) <= 1e-8


@pytest.mark.slow
def test_ipopt_multiple_shooting_reaches_a_periodic_orbit(reference_orbit):
    sol = solve_orbit(reference_orbit, options=OrbitSolveOptions(solver="ipopt", formulation="multiple",
                                                                 nodes=10, max_iterations=30, verbose=0))  # fmt: skip
    assert np.max(np.abs(sol.residual_scaled)) <= 1e-8
    assert "ipopt" in sol.status and sol.iterations.get("ipopt_iterations") is not None
    # With only independent defect rows in the program (LICQ), IPOPT's multipliers stay bounded:
    # its dual infeasibility is O(1e-2) (it was 1e7-1e10 with the 5 dependent lateral rows), and
    # it lowers the objective well below the reference orbit's.
    import re
    from pathlib import Path

    text = Path(sol.iterations["solver_log"]).read_text()
    inf_du = [float(m) for m in re.findall(r"^\s*\d+r?\s+\S+\s+\S+\s+(\S+)\s", text, flags=re.M)[1:]]
    assert inf_du and max(inf_du) < 10.0, max(inf_du)
    assert sol.objective < 0.9 * REFERENCE_OBJECTIVE


def test_orbit_file_round_trip(tmp_path):
    from fwuav_drake.orbit import save_orbit

    orbit = default_orbit("consistent")
    p = save_orbit(orbit, tmp_path / "o.json")
    again = load_orbit(p)
    np.testing.assert_array_equal(again.X0, orbit.X0)
    assert again.info["solver"] == orbit.info["solver"]


def test_cli_show_and_floquet(tmp_path):
    import shutil

    from fwuav_drake.orbit import packaged_orbit_path

    src = tmp_path / "consistent.json"
    shutil.copy(packaged_orbit_path("consistent"), src)
    png = tmp_path / "orbit.png"
    subprocess.run([sys.executable, "-m", "fwuav_drake.cli", "orbit", "show", str(src), "--out", str(png)],
                   check=True, capture_output=True)  # fmt: skip
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    proc = subprocess.run([sys.executable, "-m", "fwuav_drake.cli", "orbit", "floquet", str(src)],
                          check=True, capture_output=True, text=True)  # fmt: skip
    d = json.loads(proc.stdout)
    assert len(d["multiplier_moduli"]) == 12 and d["spectral_radius"] > 1


def test_power_objective_is_dissipation(reference_orbit):
    """Under the consistent variant the aerodynamic power is sum dF.U = -sum rho/2 c C_D |U|^3 dr
    (lift is normal to U), so it is never positive along the orbit; the objective is its mean."""
    from expert.orbit_problem import aerodynamic_power
    from fwuav_drake.state import unpack_state

    orbit = default_orbit("consistent")
    traj = simulate_model(orbit.model(), orbit.X0, periods=1)
    terms = orbit.model().terms(traj.t, traj.X, validate=False)
    s = unpack_state(traj.X)
    P = aerodynamic_power(terms, s.xdot, s.Omega)
    assert np.max(P) <= 1e-12 * np.max(np.abs(P)) and np.min(P) < 0
    p = OrbitProblem(variant="consistent", objective="power")
    ev = p.evaluate(variables_from_orbit(orbit.kinematics, orbit.X0), derivatives=False)
    h = orbit.period / 100
    assert ev.objective == pytest.approx(-(np.sum(P) - 0.5 * (P[0] + P[-1])) * h / orbit.period, rel=1e-12)
