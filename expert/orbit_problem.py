"""The orbit problem: the batched one-period map, periodicity defects, objectives, and their
derivatives by batched central differences.

An orbit at a mean inertial velocity ``v`` is periodic up to a translation: the periodicity defect
compares ``X(T)`` with ``X0`` shifted by ``v T`` (``T = 1/f`` moves with ``f``); a steady wind ``w``
enters the model (air-relative velocity ``xdot - w``). ``v = 0`` and ``w = 0`` is the hover problem.

Decision variables (the reference's 20 orbit variables; names, scales and conversions in
:mod:`expert.orbit_variables`, bounds in :mod:`expert.orbit_bounds`).

Multiple shooting adds, for each interior node ``k = 1..K-1`` at ``t_k = k T / K``, the 12 node
variables ``(x_k, eta_k, xdot_k, Omega_k)`` with the node attitude ``R_k = R_ref,k exp(hat(eta_k))``.
``R_ref,k`` is fixed for one solve (the initial guess's attitude at ``t_k``), so ``eta`` stays
small, the chart is regular (singular only at ``|eta| = pi``) and no orthogonality constraints are
needed. Defects are measured in the 12-dim error coordinates of ``decisions.md`` divided by the
fixed residual scales :data:`RESIDUAL_SCALES` (the reference orbit's perturbation scales ``PV``):
one unit of scaled residual is one perturbation scale of the tracking problem.

Derivatives. The one-period map has small jumps (a blade station's ``sgn(U1 U3)`` flips at a
stage when parameters move; ``model.md`` section 4): at 100 steps per period they are ~1e-5 rad/s
in ``Omega`` and occur every ~1e-6 rad in a wing angle. Forward differences with small steps are
therefore useless; this module uses central differences with steps well above the jump scale
(:data:`FD_STEPS`, ~1e-4 of each variable's natural size). All ``2 n + 1`` copies of a segment are
stacked into one batch and integrated together by the core's Crouch-Grossman step; copies with a
different frequency (the ``f`` columns) have their own step length, given per copy to the core's step.
Value, Jacobian, objective and its gradient all come from the same batch and are cached per
``x`` (:class:`OrbitProblem.evaluate`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from fwuav_drake.integrators import crouch_grossman_step
from fwuav_drake.kinematics import WingKinematics
from fwuav_drake.model import FlappingWingModel
from fwuav_drake.morphology import Morphology
from fwuav_drake.validation import three_numbers
from fwuav_drake.state import unpack_state
from fwuav_drake.tracking import tracking_error

from .orbit_bounds import SINGULAR_MARGIN, default_bounds, linear_inequalities  # noqa: F401 (re-exported)
from .orbit_variables import (
    F0,
    F_COLUMN,
    FD_STEPS,
    KINEMATIC_COLUMNS,
    KINEMATIC_VARIABLES,
    NODE_FD_STEPS,
    NODE_VARIABLE_NAMES,
    RESIDUAL_NAMES,
    RESIDUAL_SCALES,
    START_COLUMNS,
    VARIABLE_NAMES,
    initial_state_from_variables,
    kinematics_from_variables,
    node_states,
    unscaled_residuals,
    variables_from_orbit,
)

# The variables' names and conversions live in expert.orbit_variables and the bounds in
# expert.orbit_bounds; they stay importable from here, where they were before the split.
__all__ = ["OBJECTIVES", "OrbitProblem", "Evaluation", "aerodynamic_power",
           "VARIABLE_NAMES", "KINEMATIC_VARIABLES", "NODE_VARIABLE_NAMES", "RESIDUAL_NAMES", "RESIDUAL_SCALES",
           "F0", "FD_STEPS", "NODE_FD_STEPS", "SINGULAR_MARGIN", "default_bounds", "linear_inequalities",
           "variables_from_orbit", "kinematics_from_variables", "initial_state_from_variables", "node_states",
           "unscaled_residuals"]  # fmt: skip

OBJECTIVES = ("energy", "power", "none")


# ---------------------------------------------------------------------------------------------
@dataclass
class Evaluation:
    """Value and derivatives of the problem at one ``x`` (all from one batched simulation).

    Attributes:
        x: the full decision vector (20 orbit variables, then the node variables).
        residual: scaled defects (12 K,), segment-major; the last block is the periodicity defect.
        jacobian: d residual / d x (12 K, n).
        objective: objective value; ``objective_gradient`` (n,).
        X_end: (K,18) segment end states; ``X_start`` (K,18) segment start states.
        samples: (K, n_seg + 1, 18) nominal states along each segment.
        wall_s: time spent on this evaluation [s].
    """

    x: np.ndarray
    residual: np.ndarray
    jacobian: np.ndarray | None
    objective: float
    objective_gradient: np.ndarray | None
    X_start: np.ndarray
    X_end: np.ndarray
    samples: np.ndarray
    wall_s: float = 0.0


@dataclass
class OrbitProblem:
    """The periodic-orbit problem for one model variant.

    Args:
        variant: ``"consistent"`` or ``"reference"``.
        abdomen: abdomen mode; for ``"fixed"``/``"absent"`` the abdomen variables have no effect
            and should be held (:meth:`fixed_variables`).
        morphology: overrides the variant's morphology.
        steps_per_period: CG4 steps per period (100, the project default); a multiple of ``nodes``.
        nodes: shooting nodes per period ``K`` (1 = single shooting).
        objective: ``"energy"`` (reference: ``1e3 int|dE/dt| dt + 1e4 int|E| dt``), ``"power"``
            (mean aerodynamic power of the wings [W]) or ``"none"``.
        R_ref: (K,3,3) node reference attitudes (row 0 unused); set by :meth:`initial_guess`.
        fd_steps: central-difference half-steps of the 20 orbit variables (default
            :data:`FD_STEPS`).
        velocity: mean inertial velocity ``v`` [m/s] (3,): the periodicity target is ``X0`` with
            ``x + v T`` (default 0, a hover).
        wind: steady inertial wind ``w`` [m/s] (3,) of the model (default 0, still air).
    """

    variant: str = "consistent"
    abdomen: str = "oscillating"
    morphology: Morphology | None = None
    steps_per_period: int = 100
    nodes: int = 1
    objective: str = "energy"
    R_ref: np.ndarray | None = None
    fd_steps: np.ndarray | None = None
    psi_N: float = 2.0
    velocity: Any = None
    wind: Any = None
    progress: Callable[[Evaluation, int], None] | None = None
    _cache: dict = field(default_factory=dict, repr=False)
    _count: int = field(default=0, repr=False)
    _template: FlappingWingModel | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise ValueError(f"unknown objective {self.objective!r}; expected one of {OBJECTIVES}")
        if self.nodes < 1 or self.steps_per_period % self.nodes:
            raise ValueError(f"steps_per_period {self.steps_per_period} must be a multiple of nodes {self.nodes}")
        self.fd_steps = FD_STEPS.copy() if self.fd_steps is None else np.asarray(self.fd_steps, float)
        self.velocity = three_numbers(self.velocity, "orbit velocity")
        self.wind = three_numbers(self.wind, "wind")
        ref = WingKinematics(f=F0, beta=0, phi_m=1, phi_K=0.5, phi_0=0, theta_m=0.5, theta_C=1, theta_0=0,
                             theta_a=0, psi_m=0, psi_a=0, psi_0=0)  # fmt: skip
        windy = {"wind": self.wind} if np.any(self.wind != 0) else {}
        self._template = FlappingWingModel(kinematics=ref, variant=self.variant, abdomen=self.abdomen,
                                           morphology=self.morphology, **windy)  # fmt: skip
        self.morphology = self._template.morphology
        if self.R_ref is None:
            self.R_ref = np.tile(np.eye(3), (self.nodes, 1, 1))

    # ------------------------------------------------------------------ sizes and names
    @property
    def evaluation_count(self) -> int:
        """Evaluations computed so far (cache hits not counted)."""
        return self._count

    @property
    def n_variables(self) -> int:
        return 20 + 12 * (self.nodes - 1)

    @property
    def n_residuals(self) -> int:
        return 12 * self.nodes

    @property
    def variable_names(self) -> list[str]:
        names = list(VARIABLE_NAMES)
        for k in range(1, self.nodes):
            names += [f"node{k}.{n}" for n in NODE_VARIABLE_NAMES]
        return names

    @property
    def residual_names(self) -> list[str]:
        if self.nodes == 1:
            return [f"periodicity[{n}]" for n in RESIDUAL_NAMES]
        out = []
        for k in range(self.nodes):
            tag = "periodicity" if k == self.nodes - 1 else f"defect{k}->{k + 1}"
            out += [f"{tag}[{n}]" for n in RESIDUAL_NAMES]
        return out

    def bounds(self, f0: float = F0) -> tuple[np.ndarray, np.ndarray]:
        """Bounds on the full decision vector (node variables get wide boxes)."""
        lb, ub = default_bounds(f0)
        nb = np.repeat([1.0, 1.0, 5.0, 100.0], 3)
        lbs = [lb] + [-nb] * (self.nodes - 1)
        ubs = [ub] + [nb] * (self.nodes - 1)
        return np.concatenate(lbs), np.concatenate(ubs)

    def fixed_variables(self) -> list[str]:
        """Variables without effect in this model (held at their guess)."""
        return ["theta_A_m", "theta_A_0", "theta_A_a"] if self.abdomen != "oscillating" else []

    def model(self, z: np.ndarray) -> FlappingWingModel:
        """The model at orbit variables ``z`` (first 20 entries used)."""
        return self._template.replace(kinematics=kinematics_from_variables(np.asarray(z)[:20], self.psi_N))

    # ------------------------------------------------------------------ guesses
    def initial_guess(self, z: np.ndarray) -> np.ndarray:
        """Full decision vector from orbit variables ``z``: nodes from simulating ``z`` one period.

        Also fixes the node reference attitudes ``R_ref`` (node ``eta = 0`` at the guess).
        """
        z = np.asarray(z, dtype=float)[:20]
        if self.nodes == 1:
            return z.copy()
        X0 = initial_state_from_variables(z)
        traj = _simulate_copies(self._template, self.psi_N, z[None, KINEMATIC_COLUMNS], X0[None], np.zeros(1, int),
                                self.steps_per_period, self.steps_per_period)  # fmt: skip
        n_seg = self.steps_per_period // self.nodes
        parts = [z]
        R_ref = np.tile(np.eye(3), (self.nodes, 1, 1))
        for k in range(1, self.nodes):
            s = unpack_state(traj[0, k * n_seg])
            R_ref[k] = s.R
            parts.append(np.concatenate([s.x, np.zeros(3), s.xdot, s.Omega]))
        self.R_ref = R_ref
        self._cache.clear()
        return np.concatenate(parts)

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, x: np.ndarray, *, derivatives: bool = True) -> Evaluation:
        """Residuals, objective and (with ``derivatives``) their Jacobians at ``x``; cached."""
        import time

        x = np.asarray(x, dtype=float).ravel()
        if x.shape != (self.n_variables,):
            raise ValueError(f"decision vector must have {self.n_variables} entries, got {x.shape}")
        if not np.all(np.isfinite(x)):
            bad = [self.variable_names[i] for i in np.flatnonzero(~np.isfinite(x))]
            raise ValueError(f"decision vector is not finite in: {', '.join(bad)}")
        key = x.tobytes()
        hit = self._cache.get(key)
        if hit is not None and (hit.jacobian is not None or not derivatives):
            return hit
        t0 = time.perf_counter()
        ev = self._evaluate(x, derivatives)
        ev.wall_s = time.perf_counter() - t0
        if len(self._cache) > 8:
            self._cache.clear()
        self._cache[key] = ev
        self._count += 1
        if self.progress is not None:
            self.progress(ev, self._count)
        return ev

    def _segment_start_states(self, x: np.ndarray) -> np.ndarray:
        z = x[:20]
        starts = [initial_state_from_variables(z)[None]]
        for k in range(1, self.nodes):
            v = x[20 + 12 * (k - 1) : 20 + 12 * k]
            starts.append(node_states(v[None], self.R_ref[k][None]))
        return np.concatenate(starts, 0)

    def _evaluate(self, x: np.ndarray, derivatives: bool) -> Evaluation:
        K, n = self.nodes, self.n_variables
        n_seg = self.steps_per_period // K
        z = x[:20]
        # Copies: (segment, orbit variables z', start state, column index, sign)
        zs, X0s, segs, cols, signs = [], [], [], [], []
        starts = self._segment_start_states(x)

        def add(seg, zc, Xc, col, sign):
            zs.append(zc)
            X0s.append(Xc)
            segs.append(seg)
            cols.append(col)
            signs.append(sign)

        for k in range(K):
            add(k, z, starts[k], -1, 0)
            if not derivatives:
                continue
            for j in KINEMATIC_COLUMNS:
                for sgn in (1, -1):
                    zc = z.copy()
                    zc[j] += sgn * self.fd_steps[j]
                    add(k, zc, None, j, sgn)
            if k == 0:
                zp = []
                for j in START_COLUMNS:
                    for sgn in (1, -1):
                        zc = z.copy()
                        zc[j] += sgn * self.fd_steps[j]
                        zp.append(zc)
                Xp = initial_state_from_variables(np.array(zp))
                for i, j in enumerate(START_COLUMNS):
                    add(k, zp[2 * i], Xp[2 * i], j, 1)
                    add(k, zp[2 * i + 1], Xp[2 * i + 1], j, -1)
            else:
                base = 20 + 12 * (k - 1)
                V = np.repeat(x[None, base : base + 12], 24, axis=0)
                V[np.arange(24), np.repeat(np.arange(12), 2)] += np.tile([1.0, -1.0], 12) * np.repeat(NODE_FD_STEPS, 2)
                Xp = node_states(V, np.broadcast_to(self.R_ref[k], (24, 3, 3)))
                for i in range(12):
                    add(k, z, Xp[2 * i], base + i, 1)
                    add(k, z, Xp[2 * i + 1], base + i, -1)
        X0s = [starts[sg] if Xc is None else Xc for sg, Xc in zip(segs, X0s)]
        Z = np.array(zs)
        X0 = np.array(X0s)
        seg = np.array(segs)
        traj = _simulate_copies(self._template, self.psi_N, Z[:, KINEMATIC_COLUMNS], X0, seg * n_seg, n_seg,
                                self.steps_per_period)  # fmt: skip
        obj = self._objective_of_copies(Z, traj, seg * n_seg)
        X_end = traj[:, -1]

        # Targets of each segment: next node (or node 0, advanced by v T, for the periodicity defect).
        target_idx = [(k + 1) % K for k in range(K)]
        starts_end = self.translated(starts[:1], z[None])[0]
        residual = np.empty(12 * K)
        J = np.zeros((12 * K, n)) if derivatives else None
        g = np.zeros(n) if derivatives else None
        nominal = {k: i for i, (k, c) in enumerate(zip(segs, cols)) if c == -1}
        for k in range(K):
            tgt = starts_end if k == K - 1 else starts[target_idx[k]]
            rows = slice(12 * k, 12 * k + 12)
            residual[rows] = tracking_error(X_end[nominal[k]], tgt) / RESIDUAL_SCALES
        objective = float(sum(obj[nominal[k]] for k in range(K)))
        if derivatives:
            col_arr, sign_arr = np.array(cols), np.array(signs)
            for k in range(K):
                tgt = starts_end if k == K - 1 else starts[target_idx[k]]
                rows = slice(12 * k, 12 * k + 12)
                mine = seg == k
                for c in np.unique(col_arr[mine & (col_arr >= 0)]):
                    ip = np.flatnonzero(mine & (col_arr == c) & (sign_arr == 1))[0]
                    im = np.flatnonzero(mine & (col_arr == c) & (sign_arr == -1))[0]
                    step = self.fd_steps[c] if c < 20 else NODE_FD_STEPS[(c - 20) % 12]
                    ep = tracking_error(X_end[ip], tgt)
                    em = tracking_error(X_end[im], tgt)
                    J[rows, c] += (ep - em) / (2 * step) / RESIDUAL_SCALES
                    g[c] += (obj[ip] - obj[im]) / (2 * step)
                # Dependence on the target node (no simulation: the error function only).
                J[rows] += self._target_jacobian(x, target_idx[k], X_end[nominal[k]])
        return Evaluation(x=x.copy(), residual=residual, jacobian=J, objective=objective, objective_gradient=g,
                          X_start=starts, X_end=X_end[[nominal[k] for k in range(K)]],
                          samples=traj[[nominal[k] for k in range(K)]])  # fmt: skip

    def _target_jacobian(self, x: np.ndarray, node: int, X_end: np.ndarray) -> np.ndarray:
        """d (scaled error of ``X_end`` against node ``node``'s state) / dx, central differences
        of the (smooth) error function only."""
        J = np.zeros((12, self.n_variables))
        if node == 0:  # the periodicity target X0 + v T also moves with f when v is not 0
            cols = list(START_COLUMNS) + ([F_COLUMN] if self.is_moving else [])
            steps = [1e-6] * len(START_COLUMNS) + ([1e-4] if self.is_moving else [])
        else:
            base = 20 + 12 * (node - 1)
            cols = list(range(base, base + 12))
            steps = [1e-6] * 12
        xs = np.repeat(x[None], 2 * len(cols), axis=0)
        for i, (c, h) in enumerate(zip(cols, steps)):
            xs[2 * i, c] += h
            xs[2 * i + 1, c] -= h
        if node == 0:
            tg = self.translated(initial_state_from_variables(xs[:, :20]), xs[:, :20])
        else:
            base = 20 + 12 * (node - 1)
            tg = node_states(xs[:, base : base + 12], np.broadcast_to(self.R_ref[node], (len(xs), 3, 3)))
        E = tracking_error(np.broadcast_to(X_end, tg.shape), tg) / RESIDUAL_SCALES
        for i, (c, h) in enumerate(zip(cols, steps)):
            J[:, c] = (E[2 * i] - E[2 * i + 1]) / (2 * h)
        return J

    @property
    def is_moving(self) -> bool:
        """Whether the mean velocity is not zero (the periodicity target translates)."""
        return bool(np.any(self.velocity != 0))

    def translated(self, X: np.ndarray, z: np.ndarray) -> np.ndarray:
        """States (B,18) with the position advanced by ``v T`` (``T = 1 / f`` of each row of ``z``)."""
        if not self.is_moving:
            return X
        out = np.array(X, dtype=float)
        out[:, 0:3] += self.velocity[None] / z[:, F_COLUMN][:, None]
        return out

    # ------------------------------------------------------------------ objectives
    def _objective_of_copies(self, Z: np.ndarray, traj: np.ndarray, start_step: np.ndarray) -> np.ndarray:
        """Objective contribution of each copy's segment (trapezoid over its samples)."""
        C, N1 = traj.shape[:2]
        if self.objective == "none":
            return np.zeros(C)
        f = Z[:, F_COLUMN]
        h = 1.0 / (f * self.steps_per_period)
        t = (start_step[:, None] + np.arange(N1)[None, :]) * h[:, None]  # (C, N1)
        kin = kinematics_from_variables(np.repeat(Z, N1, axis=0), self.psi_N)
        model = self._template.replace(kinematics=kin)
        Xf = traj.reshape(C * N1, 18)
        terms = model.terms(t.ravel(), Xf, validate=False)
        s = unpack_state(Xf)
        if self.objective == "energy":
            m, g0 = model.mass, self.morphology.g
            v, a = s.xdot, terms.acceleration[:, 0:3]
            E = 0.5 * m * np.sum(v * v, -1) - m * g0 * s.x[:, 2]
            dE = m * np.sum(v * a, -1) - m * g0 * v[:, 2]
            integrand = (1e3 * np.abs(dE) + 1e4 * np.abs(E)).reshape(C, N1)
            return _trapezoid(integrand, h)
        P = aerodynamic_power(terms, s.xdot, s.Omega)
        integrand = (-P).reshape(C, N1)
        return _trapezoid(integrand, h) * f  # mean power over the period [W]


def aerodynamic_power(terms: Any, xdot: np.ndarray, Omega: np.ndarray) -> np.ndarray:
    """Power [W] of the aerodynamic forces on the vehicle, (B,), from the model's ``DynamicsTerms``.

    ``f_a . xi`` over ``(xdot, Omega, Omega_R, Omega_L)`` plus the wing moments carried by the body
    rotation (the ``-C f_a2`` term of ``model.md`` section 6, ``Omega . (Q_R M_R + Q_L M_L)``). Under
    the consistent variant it equals ``sum dF . U`` over the blade elements, ``-sum (rho/2) c C_D |U|^3 dr``
    (lift is normal to ``U``), so it is never positive.
    """
    fa = terms.f_a
    P = np.sum(fa[:, 0:3] * xdot, -1) + np.sum(fa[:, 3:6] * Omega, -1)
    for i, M in enumerate((terms.M_R, terms.M_L)):
        QM = (terms.Q[i] @ M[..., None])[..., 0]
        P = P + np.sum(QM * Omega, -1) + np.sum(M * terms.W[i], -1)
    return P


def _trapezoid(y: np.ndarray, h: np.ndarray) -> np.ndarray:
    return h * (np.sum(y, -1) - 0.5 * (y[:, 0] + y[:, -1]))


_CHUNK = 1024


def _simulate_copies(template: FlappingWingModel, psi_N: float, kin_vars: np.ndarray, X0: np.ndarray,
                     start_step: np.ndarray, n_steps: int, steps_per_period: int) -> np.ndarray:
    """Integrate copies with their own kinematics (C,15) from ``X0`` (C,18), each starting at step
    ``start_step`` (C,) of its own period grid, for ``n_steps`` CG4 steps of ``1/(f steps_per_period)``.

    All copies run in one batch (chunks of at most ``_CHUNK``): the core's step takes a step length
    per copy, so copies with another frequency need no batch of their own.
    Returns all states (C, n_steps + 1, 18).
    """
    C = X0.shape[0]
    out = np.empty((C, n_steps + 1, 18))
    f_col = KINEMATIC_VARIABLES.index("f")
    with np.errstate(all="ignore"):
        for lo in range(0, C, _CHUNK):
            idx = np.arange(lo, min(lo + _CHUNK, C))
            zk = np.zeros((len(idx), 20))
            zk[:, KINEMATIC_COLUMNS] = kin_vars[idx]
            model = template.replace(kinematics=kinematics_from_variables(zk, psi_N))
            h = 1.0 / (kin_vars[idx, f_col] * steps_per_period)
            X = X0[idx]
            out[idx, 0] = X
            t0 = start_step[idx] * h
            for i in range(n_steps):
                X = crouch_grossman_step(model, t0 + i * h, X, h)
                out[idx, i + 1] = X
    return out
