"""The MPC expert: a two-period horizon, one applied period, solved by multiple shooting in Drake.

The problem itself (decision variables, objective, shooting nodes, derivatives) is
:mod:`expert.mpc_shooting`; the default solver is the Gauss-Newton SQP of :mod:`expert.sqp`. This
module holds the settings (:class:`MPCConfig`), one solve with its retries and acceptance rule
(:meth:`MPCProblem.solve`), and the receding-horizon controller (:func:`run_mpc`).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from fwuav_drake.closed_loop_period import OK, PeriodSettings, advance_period
from fwuav_drake.integrators import validate_steps_per_period
from fwuav_drake.model import FlappingWingModel
from fwuav_drake.orbit import HoverOrbit
from fwuav_drake.slope_policies import N_CHANNELS
from fwuav_drake.state import validate_state
from fwuav_drake.tracking import normalised_error, weighted_error_norm

from .mpc_programs import drake_solver
from .mpc_shooting import FD_SCHEMES, N_HORIZON_SLOPES, EvaluationCounter, ShootingProblem, project_horizon_zero_sum
from .mpc_rti import RealTimeIteration, RTIPreparation
from .sqp import QP_METHODS, SQPOptions, solve_sqp

__all__ = [
    "MPCConfig",
    "MPCProblem",
    "MPCSolution",
    "MPCRun",
    "run_mpc",
    "cached_problem",
    "REFERENCE_OLD_WEIGHTS",
    "MPC_SOLVERS",
    "MPC_MODES",
    "SNOPT_ACCEPTED_INFO",
]

MPC_SOLVERS = ("snopt", "ipopt", "sqp")
MPC_MODES = ("full", "rti")

#: The reference's hand-tuned weights of the stored run: 15 (x), 1.5 (R entries), 5 (xdot), 1 (Omega).
REFERENCE_OLD_WEIGHTS = np.concatenate([np.full(3, 15.0), np.full(9, 1.5), np.full(3, 5.0), np.full(3, 1.0)])

# SNOPT exit codes (``info``) that can give a usable label: 1 optimality conditions satisfied;
# 3 requested accuracy could not be achieved (finite-difference noise limits the attainable
# optimality); 32 major iterations limit (the reference accepts fmincon's iteration-limit exit
# too, as long as the objective is below the threshold). Feasibility is checked separately.
SNOPT_ACCEPTED_INFO = (1, 3, 32)


@dataclass(frozen=True)
class MPCConfig:
    """Settings of the MPC expert.

    Attributes:
        solver: ``"sqp"`` (default: the project's Gauss-Newton SQP, :func:`expert.sqp.solve_sqp`),
            ``"snopt"`` or ``"ipopt"`` (each started from the SQP point, see ``sqp_warm_start_iterations``).
        weights: 18 state weights ``W`` on the raw state; None means ``1/PV`` of the orbit.
        slope_bound_factor: bound ``|u| <= factor * f`` [rad/s] (0.5 by ``decisions.md``).
        major_iterations_limit: SQP iteration limit (solver "sqp"); SNOPT "Major iterations limit" and
            IPOPT ``max_iter`` for those solvers.
        major_optimality_tolerance: SNOPT "Major optimality tolerance" (IPOPT ``tol``).
        major_feasibility_tolerance: SNOPT "Major feasibility tolerance" (IPOPT
            ``constr_viol_tol``); defects are in units of ``PV``.
        fd_step_node: central-difference step on node coordinates [units of ``PV``].
        fd_step_slope: central-difference step on a slope [rad/s].
        fd_scheme: defect Jacobian by ``"central"`` differences of whole segments (default: two
            simulations per column), ``"forward"`` ones (one; first-order error at these large steps)
            or ``"tangent"`` sensitivities through the CG4 stages (:mod:`expert.segment_tangents`);
            the last two reach other local optima on the bench problems (``docs/expert.md``).
        attempts: solves per MPC period before it is flagged as failed (first guess + retries).
        cost_threshold: acceptance requires a finite objective below this value.
        min_evaluations: acceptance requires at least this many problem evaluations (the analogue
            of the reference's minimum iteration count: the solver really moved).
        max_defect: acceptance requires the largest shooting defect below this [units of PV].
        retry_scale: retries perturb the guess by ``retry_scale * U(-1, 1) * bound`` (period 1,
            all slopes) or half of it on the second half (later periods), as the reference does.
        steps_per_period: CG4 steps per period (a multiple of 10).
        sqp_trust_slope: largest slope change per Gauss-Newton SQP iteration [rad/s].
        sqp_step_tolerance: SQP convergence: largest slope change of a lightly damped full step [rad/s].
        sqp_regularisation: initial Levenberg-Marquardt damping on the slopes in the SQP's QP.
        sqp_warm_start_iterations: SQP iterations run before SNOPT/IPOPT (0: none).
        sqp_cost_tolerance: SQP convergence: relative change of the objective in a full step at a
            feasible point.
        sqp_chord_slope: after a full SQP step that moved no slope by more than this [rad/s], the
            next iteration keeps the defect Jacobian (a chord step); 0 recomputes it every time.
        slope_effort_weight: ``lambda`` of a slope-effort term ``lambda/2 sum u^2`` over the 120 slopes
            [objective units per (rad/s)^2]; 0 (default): the paper's objective, whose minimisers are far
            from unique (``docs/learning.md``); a small ``lambda`` makes the slopes a function of the state,
            which a network can imitate. ``MPCSolution.cost`` stays the tracking objective without it.
        mode: ``"full"`` (default): every period of :func:`run_mpc` a full solve (:meth:`MPCProblem.solve`,
            converged: the labels); ``"rti"``: the real-time iteration (:mod:`expert.mpc_rti`) after a
            full solve in the first period (not a label: data sets refuse it).
        rti_fd_scheme: the real-time iteration's defect Jacobian (``fd_scheme``'s choices; tangent
            sensitivities by default: near the orbit the difference Jacobians are too inaccurate for
            the steps to converge, ``docs/expert.md``); the first period's solve keeps ``fd_scheme``.
        rti_damping: the real-time iteration's fixed Levenberg-Marquardt damping on the slopes (0.1:
            median period-3 error 1.5e-5 against 2.2e-4 at 1e-3 and 3.0e-5 at 1, ``docs/expert.md``).
        rti_preparation_iterations: Gauss-Newton steps taken in the preparation at the predicted
            state before the final linearisation (the converging work done before the state arrives;
            each on the preparation's one Jacobian, with fresh defects and objective model: chord
            steps); 0: the shifted solution is linearised as it is. 2: from the committed initial
            conditions the period-3 error is 0.00-2.3x the full solve's (1: up to 35x; ``docs/expert.md``).
        rti_jacobian_every: a fresh linearisation every this many periods, else the last one's
            segment Jacobians shifted by a period (1: always fresh; ``docs/expert.md``).
        rti_reweightings: QPs after the first in the feedback phase, each with the node weights
            ``w_j / ||r_j||`` at the previous QP's linearised residuals (iteratively reweighted least
            squares on the linearised sum of norms, the objective's own form); 0: one QP.
        sqp_qp: the SQP's QP: ``"sparse"`` (default: all 420 variables by Clarabel) or ``"condensed"``
            over the shooting nodes (:mod:`expert.condensed_qp`): the same step to ~1e-6, but the
            iterates part and reach other local optima (median cost +1.9 % on the bench, ``docs/expert.md``).
        sqp_polish_cost_change, sqp_polish_qp: :class:`expert.sqp.SQPOptions`'s ``polish_cost_change``
            and ``polish_qp_method`` (the SQP's polish phase; 0, the default: none).
        snopt_options: further SNOPT options as ``(name, value)`` pairs with SNOPT's own names,
            e.g. ``(("Scale option", 0),)``, set after the ones above (solver "snopt" only).

    The SQP's fixed constants (damping factors, line-search trials, ...) are the defaults of
    :class:`expert.sqp.SQPOptions`; :meth:`sqp_options` fills in the settings above.
    """

    solver: str = "sqp"
    weights: tuple[float, ...] | None = None
    slope_bound_factor: float = 0.5
    major_iterations_limit: int = 30
    major_optimality_tolerance: float = 1e-5
    major_feasibility_tolerance: float = 1e-4
    fd_step_node: float = 1e-2
    fd_step_slope: float = 3e-2
    fd_scheme: str = "central"
    attempts: int = 3
    cost_threshold: float = 2.0
    min_evaluations: int = 2
    max_defect: float = 1e-2
    retry_scale: float = 1e-2
    steps_per_period: int = 100
    sqp_trust_slope: float = 2.0
    sqp_step_tolerance: float = 1e-3
    sqp_regularisation: float = 1e-3
    sqp_warm_start_iterations: int = 30
    sqp_cost_tolerance: float = 1e-4
    sqp_chord_slope: float = 0.3
    snopt_options: tuple[tuple[str, int | float | str], ...] = ()
    slope_effort_weight: float = 0.0
    sqp_qp: str = "sparse"
    sqp_polish_cost_change: float = 0.0
    sqp_polish_qp: str = "condensed"
    mode: str = "full"
    rti_fd_scheme: str = "tangent"
    rti_damping: float = 0.1
    rti_reweightings: int = 0
    rti_preparation_iterations: int = 2
    rti_jacobian_every: int = 4

    def __post_init__(self) -> None:
        if self.solver not in MPC_SOLVERS:
            raise ValueError(f"unknown MPC solver {self.solver!r}; expected one of {MPC_SOLVERS}")
        if self.rti_fd_scheme not in FD_SCHEMES:
            raise ValueError(f"unknown RTI difference scheme {self.rti_fd_scheme!r}; expected one of {FD_SCHEMES}")
        if self.fd_scheme not in FD_SCHEMES:
            raise ValueError(f"unknown finite-difference scheme {self.fd_scheme!r}; expected one of {FD_SCHEMES}")
        if self.mode not in MPC_MODES:
            raise ValueError(f"unknown MPC mode {self.mode!r}; expected one of {MPC_MODES}")
        if self.sqp_qp not in QP_METHODS or self.sqp_polish_qp not in QP_METHODS:
            raise ValueError(f"unknown SQP QP method (sqp_qp={self.sqp_qp!r}, sqp_polish_qp={self.sqp_polish_qp!r}); "
                             f"expected one of {QP_METHODS}")
        if self.weights is not None:
            w = np.asarray(self.weights, dtype=float)
            if w.shape != (18,) or not np.all(np.isfinite(w)) or np.any(w < 0):
                raise ValueError(f"MPC weights must be 18 non-negative finite numbers, got {self.weights!r}")
            object.__setattr__(self, "weights", tuple(float(v) for v in w))
        validate_steps_per_period(self.steps_per_period)
        for name in ("slope_bound_factor", "major_optimality_tolerance", "major_feasibility_tolerance",
                     "fd_step_node", "fd_step_slope", "cost_threshold", "max_defect", "rti_damping"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"MPC setting {name} must be positive and finite, got {v}")
        for name in ("slope_effort_weight", "sqp_polish_cost_change"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"MPC setting {name} must be non-negative and finite, got {getattr(self, name)}")
        for name, least in (("rti_reweightings", 0), ("rti_preparation_iterations", 0), ("rti_jacobian_every", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < least:
                raise ValueError(f"{name} must be an integer of at least {least}, got {v}")
        if self.attempts < 1 or self.major_iterations_limit < 1:
            raise ValueError("attempts and major_iterations_limit must be at least 1")
        pairs = []
        for pair in self.snopt_options:
            if (len(pair) != 2 or not isinstance(pair[0], str)
                    or isinstance(pair[1], bool) or not isinstance(pair[1], (int, float, str))):
                raise ValueError(f"snopt_options must be (name, number or text) pairs, got {pair!r}")
            pairs.append((pair[0], pair[1]))
        object.__setattr__(self, "snopt_options", tuple(pairs))

    def to_dict(self) -> dict[str, Any]:
        """The settings as JSON-ready values (a data set's manifest, the workers' messages).

        ``snopt_options`` and ``slope_effort_weight`` are written only when set: the committed data
        sets were made before they existed, and their manifests must keep matching the defaults.
        ``mode`` and the ``rti_*`` settings are written only in mode ``"rti"``, ``sqp_qp`` only when
        ``"condensed"``, ``sqp_polish_*`` only with a polish phase."""
        d = dict(self.__dict__)
        d["weights"] = None if self.weights is None else list(self.weights)
        if self.snopt_options:
            d["snopt_options"] = [list(pair) for pair in self.snopt_options]
        else:
            del d["snopt_options"]
        if not self.slope_effort_weight:
            del d["slope_effort_weight"]
        if self.sqp_qp == "sparse":
            del d["sqp_qp"]
        if not self.sqp_polish_cost_change:
            del d["sqp_polish_cost_change"], d["sqp_polish_qp"]
        if self.mode == "full":
            del d["mode"]
            del d["rti_fd_scheme"], d["rti_damping"], d["rti_reweightings"], d["rti_preparation_iterations"], d["rti_jacobian_every"]
        return d

    def sqp_options(self) -> SQPOptions:
        """The options of :func:`expert.sqp.solve_sqp` under these settings."""
        return SQPOptions(iterations_limit=self.major_iterations_limit, feasibility_tolerance=self.major_feasibility_tolerance,
                          trust_radius=self.sqp_trust_slope, step_tolerance=self.sqp_step_tolerance,
                          initial_damping=self.sqp_regularisation, cost_tolerance=self.sqp_cost_tolerance,
                          chord_step=self.sqp_chord_slope, qp_method=self.sqp_qp, polish_qp_method=self.sqp_polish_qp,
                          polish_cost_change=self.sqp_polish_cost_change)


@dataclass(frozen=True, eq=False)
class MPCSolution:
    """One MPC solve.

    Attributes:
        slopes: (120,) optimal slopes [rad/s] of the horizon (the first 60 are applied).
        nodes: (20, 12) chart coordinates of the predicted states at the segment ends.
        integrals: (20, 3) ``W_x I`` at the segment ends.
        cost: objective at the solution (the simulated one, recomputed by single shooting).
        accepted: passed the acceptance rule (status, finite cost below threshold, evaluations).
        status: solver status text (e.g. ``"snopt info 1"``).
        solve_s: wall time of all attempts [s].
        attempts: attempts made.
        evaluations: problem evaluations (batched simulations) of the accepted/last attempt.
        max_defect: largest defect at the solution [units of PV].
        feedback_s: a real-time iteration's feedback phase alone [s] (``solve_s`` is its preparation
            plus feedback); None for a full solve.
    """

    slopes: np.ndarray
    nodes: np.ndarray
    integrals: np.ndarray
    cost: float
    accepted: bool
    status: str
    solve_s: float
    attempts: int
    evaluations: int
    max_defect: float
    feedback_s: float | None = None


class MPCProblem(ShootingProblem):
    """The horizon problem of one orbit with its solvers; :meth:`solve` optimises from a
    period-start state (the NLP's pieces are those of :class:`expert.mpc_shooting.ShootingProblem`).

    Args:
        orbit: the hover orbit (reference motion, model, ``PV``).
        config: solver and problem settings.
        model: the prediction model (default ``orbit.model()``; see
            :class:`expert.mpc_shooting.ShootingProblem`).
    """

    def __init__(self, orbit: HoverOrbit, config: MPCConfig | None = None, *, model: FlappingWingModel | None = None) -> None:
        self.config = config or MPCConfig()
        c = self.config
        super().__init__(orbit, steps_per_period=c.steps_per_period, weights=c.weights,
                         slope_bound_factor=c.slope_bound_factor, fd_step_node=c.fd_step_node,
                         fd_step_slope=c.fd_step_slope, fd_scheme=c.fd_scheme,
                         slope_effort_weight=c.slope_effort_weight, model=model)

    def solve_once(self, X0: np.ndarray, guess: np.ndarray, t0: float = 0.0) -> tuple[np.ndarray, str, bool, int]:
        """One solver run from the decision-vector ``guess``; returns (solution, status, ok,
        problem evaluations)."""
        c = self.config
        counter = EvaluationCounter()
        if c.solver == "sqp":
            res = solve_sqp(self.sqp_problem(X0, t0, counter=counter), guess, c.sqp_options())
            return res.x, res.status, res.ok, counter.count
        if c.sqp_warm_start_iterations > 0:
            # A few Gauss-Newton SQP iterations bring the guess close to feasibility and optimality
            # cheaply; SNOPT/IPOPT then finish (their quasi-Newton Hessian needs many iterations
            # from a poor point).
            warm = replace(c.sqp_options(), iterations_limit=c.sqp_warm_start_iterations)
            guess = solve_sqp(self.sqp_problem(X0, t0, counter=counter), guess, warm).x
        prog, v = self.mathematical_program(X0, t0, counter=counter)
        solver, opts = drake_solver(c)
        res = solver.Solve(prog, guess, opts)
        x = res.GetSolution(v)
        if c.solver == "snopt":
            info = int(res.get_solver_details().info)
            status = f"snopt info {info}"
            ok = info in SNOPT_ACCEPTED_INFO
        else:
            status = f"ipopt {res.get_solution_result().name}"
            ok = bool(res.is_success())
        return np.asarray(x, float), status, ok, counter.count

    def solve(self, X0: np.ndarray, *, rng: np.random.Generator, guess_slopes: np.ndarray | None = None,
              guess_nodes: np.ndarray | None = None, guess_integrals: np.ndarray | None = None, t0: float = 0.0,
              first_period: bool = True) -> MPCSolution:
        """Solve the horizon problem from the period-start state ``X0`` (18,) at time ``t0`` [s].

        ``guess_slopes`` (120,) warm-starts the slopes (zero by default); the nodes start from a
        roll-out of the guess (or ``guess_nodes``). A failed attempt is retried from a perturbed
        guess drawn from ``rng`` (seeded by the caller for reproducibility). The returned solution
        has ``accepted=False`` if every attempt failed the acceptance rule.
        """
        X0 = self.window_state(validate_state(np.asarray(X0, dtype=float), name="MPC initial state")[0], t0)
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        c = self.config
        base = np.zeros(N_HORIZON_SLOPES) if guess_slopes is None else np.asarray(guess_slopes, float).copy()
        if base.shape != (N_HORIZON_SLOPES,) or not np.all(np.isfinite(base)):
            raise ValueError(f"guess_slopes must be 120 finite numbers, got shape {base.shape}")
        base = project_horizon_zero_sum(np.clip(base, -self.bound, self.bound))
        t_start = time.perf_counter()
        best = None
        for attempt in range(1, c.attempts + 1):
            slopes = base.copy()
            if attempt > 1:
                noise = rng.uniform(-1.0, 1.0, N_HORIZON_SLOPES) * self.bound
                if first_period:
                    slopes = c.retry_scale * noise
                else:
                    slopes[60:] = 0.5 * c.retry_scale * noise[60:]
                slopes = project_horizon_zero_sum(slopes)
            if guess_nodes is not None and attempt == 1:
                guess = self.initial_guess(X0, slopes, guess_nodes, guess_integrals)
            else:
                guess = self.rollout_guess(X0, slopes, t0)
            x, status, ok, n_eval = self.solve_once(X0, guess, t0)
            s, n, q = self.split(x)
            s = project_horizon_zero_sum(np.clip(s, -self.bound, self.bound))
            cost = self.horizon_cost(X0, s, t0) if np.all(np.isfinite(s)) else np.inf
            max_def = float(np.max(np.abs(self.defects(x, X0, t0, jacobian=False)[0]))) if np.all(np.isfinite(x)) else np.inf
            accepted = bool(ok and np.isfinite(cost) and cost < c.cost_threshold and n_eval >= c.min_evaluations
                            and max_def <= c.max_defect)
            sol = dict(slopes=s, nodes=n, integrals=q, cost=float(cost), accepted=accepted, status=status,
                       attempts=attempt, evaluations=n_eval, max_defect=max_def)
            if best is None or (accepted and not best["accepted"]) or (
                    accepted == best["accepted"] and sol["cost"] < best["cost"]):
                best = sol
            if accepted:
                break
        best["attempts"] = attempt
        return MPCSolution(solve_s=time.perf_counter() - t_start, **best)



@dataclass(frozen=True, eq=False)
class MPCRun:
    """A receding-horizon run.

    Attributes:
        slopes: (P, 60) applied slopes [rad/s] per period.
        states: (P K + 1, 18) applied trajectory on the integration grid.
        period_start_states: (P + 1, 18) states at the period boundaries.
        period_errors: (P + 1,) weighted 18-dim error ``||W (X - X_d)||`` (no integral term) at
            t = 0 and each period end (with the MPC's weights).
        normalised_errors: (P + 1, 12) normalised 12-dim error at the period boundaries.
        solutions: the P :class:`MPCSolution` (status, time, cost, acceptance of every solve).
    """

    slopes: np.ndarray
    states: np.ndarray
    period_start_states: np.ndarray
    period_errors: np.ndarray
    normalised_errors: np.ndarray
    solutions: tuple[MPCSolution, ...] = field(default_factory=tuple)

    @property
    def accepted(self) -> np.ndarray:
        return np.array([s.accepted for s in self.solutions])

    @property
    def solve_times(self) -> np.ndarray:
        return np.array([s.solve_s for s in self.solutions])

    @property
    def statuses(self) -> list[str]:
        return [s.status for s in self.solutions]


def rti_solution(rti: RealTimeIteration, prep: RTIPreparation, X0: np.ndarray) -> MPCSolution:
    """The feedback phase of the real-time iteration from the measured ``X0`` (18,) with the
    preparation ``prep``, as an :class:`MPCSolution`: ``solve_s`` the period's work (preparation plus
    feedback), ``feedback_s`` the feedback alone, ``max_defect`` the linearisation point's, ``cost``
    the simulated cost of the new slopes (a diagnostic, not part of the timed work)."""
    step = rti.feedback(prep, X0)
    p = rti.problem
    _, nodes, integrals = p.split(step.v)
    return MPCSolution(slopes=step.slopes, nodes=nodes, integrals=integrals,
                       cost=p.horizon_cost(p.window_state(X0, prep.t0), step.slopes, prep.t0), accepted=step.ok,
                       status=step.status,
                       solve_s=prep.prepare_s + step.feedback_s, attempts=1, evaluations=1,
                       max_defect=prep.max_defect, feedback_s=step.feedback_s)


def run_mpc(x0: np.ndarray, periods: int = 3, *, orbit: HoverOrbit | None = None, config: MPCConfig | None = None,
            problem: MPCProblem | None = None, rng: np.random.Generator, plant: FlappingWingModel | None = None,
            initial: MPCSolution | None = None) -> MPCRun:
    """Receding-horizon MPC from the period-start state ``x0`` (18,).

    ``plant`` is the model the applied periods are integrated with (default the problem's own
    prediction model): a disturbed plant (``fwuav_drake.disturbances``) flown by the nominal MPC.

    Each period: solve the 2-period problem, apply its first 60 slopes open loop for one period
    from the true state (the core's closed-loop period,
    :func:`fwuav_drake.closed_loop_period.advance_period`, with the slopes as given: the solver's are
    already projected and clipped), warm-start the next solve by shifting the solution one period
    (second half forward, zeros after; nodes likewise). ``rng`` draws the perturbed guesses of the
    retries (:meth:`MPCProblem.solve`); pass ``np.random.default_rng(seed)``.

    With ``mode="rti"`` the first period is solved as above and every later one by the real-time
    iteration (:mod:`expert.mpc_rti`): prepared from the period before (its start state and applied
    slopes), then one QP from the new state (:func:`rti_solution`).

    ``initial``: the first period's solve from ``x0``, made before (a benchmark's), used instead of
    solving it again.
    """
    if problem is None:
        if orbit is None:
            raise ValueError("run_mpc needs an orbit or a problem")
        problem = MPCProblem(orbit, config)
    p = problem
    X = validate_state(np.asarray(x0, dtype=float), name="MPC initial state")[0]
    if int(periods) != periods or periods < 1:
        raise ValueError(f"periods must be a positive integer, got {periods}")
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"run_mpc needs rng, a numpy Generator (np.random.default_rng(seed)), got {type(rng).__name__}")
    as_given = PeriodSettings(steps_per_period=p.K, zero_sum_projection=False, clip=False)
    plant = p.model if plant is None else plant
    guess_s = guess_n = guess_q = None
    rti = RealTimeIteration(p) if p.config.mode == "rti" else None
    prep = None
    states, starts, applied, sols = [X[None]], [X], [], []
    delta = np.zeros(N_CHANNELS)
    for P in range(int(periods)):
        if P == 0 and initial is not None:
            sol = initial
        elif prep is None:
            sol = p.solve(X, guess_slopes=guess_s, guess_nodes=guess_n, guess_integrals=guess_q, t0=P * p.T, rng=rng,
                          first_period=(P == 0))
        else:
            sol = rti_solution(rti, prep, X)
        sols.append(sol)
        u = sol.slopes[:60]
        if rti is not None and P + 1 < periods:  # prepared while period P is flown
            prep = rti.prepare_next(p.initial_guess(X, sol.slopes, sol.nodes, sol.integrals), X, u, P * p.T, prep)
        out = advance_period(plant, X[None], delta[None], period_index=P, settings=as_given,
                             orbit=p.orbit, slopes=u[None], record_every=1)
        delta = out.deviation[0]
        X = out.X[0]
        states.append(out.trajectory.X[0, 1:])
        starts.append(X)
        applied.append(u)
        guess_s, guess_n, guess_q = p.split(p.shift(p.initial_guess(X, sol.slopes, sol.nodes, sol.integrals)))
        if out.status[0] != OK:
            raise RuntimeError(f"the applied simulation diverged in period {P + 1}")
    starts_a = np.asarray(starts)
    X_d = p.orbit.desired_state(np.arange(len(starts)) * p.T, steps_per_period=p.K)  # the position advancing at v
    errs = weighted_error_norm(starts_a, X_d, weights=p.weights)
    return MPCRun(slopes=np.asarray(applied), states=np.concatenate(states), period_start_states=starts_a,
                  period_errors=errs, normalised_errors=normalised_error(starts_a, X_d, p.scales),
                  solutions=tuple(sols))


_PROBLEM_CACHE: dict[str, MPCProblem] = {}


def cached_problem(orbit: HoverOrbit, config: dict[str, Any], model_disturbance: dict[str, Any] | None = None) -> MPCProblem:
    """The :class:`MPCProblem` of ``orbit`` and the settings ``config`` (an :meth:`MPCConfig.to_dict`),
    kept per process: worker functions receive the settings as a dict with every task and reuse
    the problem (reference states, weights) while they stay the same. ``model_disturbance`` (a
    :meth:`fwuav_drake.disturbances.Disturbance.to_dict`) makes the prediction model the disturbed
    plant (an expert that knows the disturbance); None is the paper's nominal model."""
    key = json.dumps([orbit.fingerprint(), config] + ([] if model_disturbance is None else [model_disturbance]),
                     sort_keys=True)
    if key not in _PROBLEM_CACHE:
        _PROBLEM_CACHE.clear()
        model = None
        if model_disturbance is not None:
            from fwuav_drake.disturbances import Disturbance

            model = Disturbance.from_dict(model_disturbance).plant_model(orbit.model())
        _PROBLEM_CACHE[key] = MPCProblem(orbit, MPCConfig(**config), model=model)
    return _PROBLEM_CACHE[key]
