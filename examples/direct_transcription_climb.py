"""A climb of a few millimetres solved by Drake's ``DirectTranscription`` on the plant, compared
with the project's MPC on the same start and the same tracking cost.

The insect starts ``--climb`` metres below its hover orbit (``e3`` points down, so ``z`` is
larger) and must be back on the orbit. Drake's ``DirectTranscription`` takes the plant itself
(scalar-converted to ``AutoDiffXd`` for the constraint gradients: every step of the transcription
is one CG4 step of the plant, the same equations as the simulation). Its inputs are the plant's
``wing_deviation`` input ``(Delta_k, slope_k)`` at every step; linear constraints make them the
schedule's piecewise-linear deviation (``Delta_{k+1} = Delta_k + dt slope_k``, one slope per
segment, zero-sum per period and channel, ``|slope| <= 0.5 f``). The cost is the one both runs
are judged by: the mean over the steps of ``||X_k - X_d(t_k)||_W^2`` (``W = 1/PV``).

The MPC (``expert.mpc.run_mpc``, two-period horizon, one period applied) runs on the same grid.

    python examples/direct_transcription_climb.py [--climb 0.002] [--periods 2] [--steps-per-period 20]
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
from pydrake.planning import DirectTranscription
from pydrake.solvers import SnoptSolver, SolverOptions

from expert.mpc import MPCConfig, run_mpc
from fwuav_drake.integrators import simulate_model
from fwuav_drake.orbit import default_orbit
from fwuav_drake.slope_policies import N_CHANNELS, slope_bound
from fwuav_drake.systems import FlappingWingPlant
from fwuav_drake.tracking import state_weights


def tracking_cost(orbit, X: np.ndarray, K: int, periods: int) -> float:
    """Mean over the steps 1..P K of ``||X_k - X_d(t_k)||_W^2``."""
    ref = orbit.reference_states(K, periods=periods)
    w = state_weights(orbit.scales)
    return float(np.mean(np.sum(((X[1:] - ref[1:]) * w) ** 2, axis=1)))


def solve_direct_transcription(orbit, X_start: np.ndarray, *, K: int, periods: int, major_iterations: int):
    plant = FlappingWingPlant.from_orbit(orbit, steps_per_period=K)
    context = plant.CreateDefaultContext()
    N = periods * K + 1
    dt = DirectTranscription(plant, context, N, input_port_index=plant.wing_deviation_input.get_index())
    prog = dt.prog()
    h = plant.time_step
    bound = slope_bound(orbit.frequency)
    per_seg = K // 10
    prog.AddBoundingBoxConstraint(X_start, X_start, dt.initial_state())
    prog.AddBoundingBoxConstraint(np.zeros(N_CHANNELS), np.zeros(N_CHANNELS), dt.input(0)[0:6])
    ref = orbit.reference_states(K, periods=periods)
    w = state_weights(orbit.scales)
    for k in range(N - 1):
        u, u1 = dt.input(k), dt.input(k + 1)
        prog.AddBoundingBoxConstraint(-bound, bound, u[6:12])
        prog.AddLinearEqualityConstraint(u1[0:6] - u[0:6] - h * u[6:12], np.zeros(6))  # Delta is continuous
        if k % per_seg:  # one slope per segment
            prog.AddLinearEqualityConstraint(u[6:12] - dt.input(k - 1)[6:12], np.zeros(6))
        x = dt.state(k + 1)
        prog.AddQuadraticErrorCost(np.diag(w ** 2) / (N - 1), ref[k + 1], x)
    for p in range(1, periods + 1):  # zero-sum slopes: Delta back to zero at each period end
        prog.AddBoundingBoxConstraint(np.zeros(N_CHANNELS), np.zeros(N_CHANNELS), dt.input(p * K)[0:6])
    # initial guess: the open-loop nominal motion from the start
    guess = simulate_model(plant.model, X_start, periods=periods, steps_per_period=K).X
    for k in range(N):
        prog.SetInitialGuess(dt.state(k), guess[k])
    options = SolverOptions()
    snopt = SnoptSolver.id()
    options.SetOption(snopt, "Major iterations limit", int(major_iterations))
    options.SetOption(snopt, "Major optimality tolerance", 1e-5)
    options.SetOption(snopt, "Major feasibility tolerance", 1e-8)
    t0 = time.perf_counter()
    result = SnoptSolver().Solve(prog, None, options)
    wall = time.perf_counter() - t0
    X = np.array([result.GetSolution(dt.state(k)) for k in range(N)])
    U = np.array([result.GetSolution(dt.input(k)) for k in range(N)])
    return X, U, result, wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--climb", type=float, default=0.002, help="start this far below the orbit [m]")
    parser.add_argument("--periods", type=int, default=2)
    parser.add_argument("--steps-per-period", type=int, default=20)
    parser.add_argument("--major-iterations", type=int, default=200)
    parser.add_argument("--json", help="write the numbers to this file")
    a = parser.parse_args()
    if not (np.isfinite(a.climb) and 0 < a.climb < 0.05):
        parser.error(f"--climb must be in (0, 0.05) m, got {a.climb}")
    if a.periods < 1 or a.steps_per_period < 10 or a.steps_per_period % 10:
        parser.error("--periods must be >= 1 and --steps-per-period a positive multiple of 10")
    orbit = default_orbit("consistent")
    K, P = a.steps_per_period, a.periods
    X_start = orbit.X0.copy()
    X_start[2] += a.climb
    X_dt, U_dt, result, wall_dt = solve_direct_transcription(orbit, X_start, K=K, periods=P,
                                                           major_iterations=a.major_iterations)
    # the transcription's slopes flown by the plain integrator (its states are the plant's steps)
    check = simulate_model(orbit.model(), X_start, periods=P, steps_per_period=K,
                           slopes=U_dt[:-1:K // 10, 6:12].reshape(P, 60)).X
    t0 = time.perf_counter()
    run = run_mpc(X_start, P, orbit=orbit, config=MPCConfig(steps_per_period=K), rng=np.random.default_rng(0))
    wall_mpc = time.perf_counter() - t0
    out = {
        "climb_m": a.climb, "periods": P, "steps_per_period": K,
        "direct_transcription": {
            "solver": result.get_solver_id().name(), "success": bool(result.is_success()),
            "info": int(result.get_solver_details().info), "wall_s": wall_dt,
            "cost": tracking_cost(orbit, X_dt, K, P),
            "replay_max_state_difference": float(np.max(np.abs(check - X_dt))),
            "final_weighted_error": float(orbit.trajectory_error(np.array([P * orbit.period]), X_dt[-1:],
                                                                 steps_per_period=K)[0]),
        },
        "mpc": {"wall_s": wall_mpc, "cost": tracking_cost(orbit, run.states, K, P),
                "accepted": run.accepted.tolist(),
                "final_weighted_error": float(run.period_errors[-1])},
        "open_loop_cost": tracking_cost(orbit, simulate_model(orbit.model(), X_start, periods=P, steps_per_period=K).X,
                                        K, P),
    }
    print(json.dumps(out, indent=2))
    if a.json:
        from pathlib import Path

        from fwuav_drake.fileio import atomic_write_text

        atomic_write_text(Path(a.json), json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
