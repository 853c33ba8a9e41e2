"""The linearised period map of an orbit, for Drake: ``period_map_jacobians`` (the one home of the
period-map Jacobian) and ``period_map_system``, a discrete ``AffineSystem`` with ``dt = T``.

Coordinates: the orbit's own, the normalised error ``e = tracking_error(X, X_d) / PV`` at a
period start (12), both at the start and at the end of the period, and the 60 slopes ``u`` of
the period [rad/s] (raw: no zero-sum projection or clipping). The start state of ``e`` is the
exact inverse chart :func:`fwuav_drake.tracking.state_from_normalised_error`, so that
``e(X(e)) = e``: the Jacobian ``A = d e_end / d e_start`` is then a map of the 12-space into
itself, whose eigenvalues are the orbit's Floquet multipliers. (A start state built by
``perturb_states(X0, e PV)`` is not that chart: its ``e_Omega`` picks up ``dtheta x Omega0``,
``max |D_in - I| = 0.17`` on the consistent orbit, and the eigenvalues of ``D_out`` alone are
not the multipliers.)

The derivatives are exact (to round-off): one period of the plant and its schedule, scalar
converted to ``AutoDiffXd`` (:mod:`fwuav_drake.systems`), seeded with the 72 inputs. The map has
small jumps where a blade station's lift switches sign (``model.md`` section 4); the derivative
is that of the smooth piece the orbit lies on.

One period with 72 derivatives takes about 10 s, so results are kept in memory for the process,
keyed by a SHA-256 of what determines them (the orbit's fingerprint, ``model.describe()``, the
step count) and re-verified (a SHA-256 of the stored arrays) before each reuse; the arrays are
read-only. A model whose wind is a callable without ``to_dict`` has no content description and is
never cached. ``cache=False`` recomputes.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydrake.autodiffutils import AutoDiffXd, ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.systems.analysis import Simulator_
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import AffineSystem

from ..slope_policies import N_SLOPES
from ..tracking import normalised_error, state_from_normalised_error
from .plant import FlappingWingPlant
from .schedule import WingDeviationSchedule

__all__ = ["PeriodMapJacobians", "period_map_jacobians", "period_map_system", "period_map_diagram",
           "DifferencedPeriodMap", "differenced_period_map"]

_E = 12


@dataclass(frozen=True)
class PeriodMapJacobians:
    """``e_end ~ residual + A e_start + B u`` over one period of an orbit (module docstring).

    Attributes:
        A: (12,12) in normalised errors; its eigenvalues are the Floquet multipliers.
        B: (12,60) normalised error per rad/s of each raw slope (segment-major).
        residual: (12,) the normalised error after one period from the orbit's ``X0`` with zero
            slopes (the orbit's closure at this step count).
        period: T [s]; steps_per_period: the plant's steps per period.
    """

    A: np.ndarray
    B: np.ndarray
    residual: np.ndarray
    period: float
    steps_per_period: int

    @property
    def multipliers(self) -> np.ndarray:
        """Eigenvalues of ``A``, by decreasing modulus."""
        w = np.linalg.eigvals(self.A)
        return w[np.argsort(-np.abs(w), kind="stable")]


def period_map_diagram(model: Any, steps_per_period: int) -> tuple[Any, Any]:
    """The open-loop period of ``model``: plant and schedule, the schedule's ``slopes`` exported as
    the diagram's input 0; ``(diagram, plant)``."""
    builder = DiagramBuilder()
    plant = builder.AddNamedSystem("plant", FlappingWingPlant(model, steps_per_period=steps_per_period))
    schedule = builder.AddNamedSystem("schedule", WingDeviationSchedule(period=model.period,
                                                                        steps_per_period=steps_per_period))
    builder.Connect(schedule.wing_deviation_output, plant.wing_deviation_input)
    builder.ExportInput(schedule.slopes_input, "slopes")
    builder.ExportOutput(plant.state_output, "state")
    return builder.Build(), plant


#: Computed Jacobians of this process: key -> (Jacobians, SHA-256 of their arrays).
_COMPUTED: dict[str, tuple[PeriodMapJacobians, str]] = {}


def _inputs_key(orbit: Any, model: Any, K: int) -> str | None:
    """SHA-256 of what determines the Jacobians, or None when the model cannot be described."""
    description = model.describe()
    if description.get("wind") == "callable":
        return None
    text = json.dumps({"orbit": orbit.fingerprint(), "model": description, "steps_per_period": K}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _arrays_digest(J: PeriodMapJacobians) -> str:
    h = hashlib.sha256()
    for a in (J.A, J.B, J.residual, np.array([J.period, J.steps_per_period], dtype=float)):
        h.update(np.ascontiguousarray(a, dtype=float).tobytes())
    return h.hexdigest()


def period_map_jacobians(orbit: Any, *, model: Any = None, steps_per_period: int | None = None,
                         cache: bool = True) -> PeriodMapJacobians:
    """The Jacobians of ``orbit``'s period map in its own coordinates, by ``AutoDiffXd`` through
    one period of the Drake plant (``model``: the orbit's by default; ``steps_per_period``: the
    orbit's by default). About 10 s for the 72 derivatives of a 100-step period; a repeated call
    with the same orbit, model and step count reuses the verified result (module docstring) unless
    ``cache=False``."""
    model = orbit.model() if model is None else model
    K = int(steps_per_period or orbit.steps_per_period)
    key = _inputs_key(orbit, model, K) if cache else None
    if key is not None and key in _COMPUTED:
        J, digest = _COMPUTED[key]
        if _arrays_digest(J) == digest:
            return J
        del _COMPUTED[key]  # changed in memory (it cannot be by the read-only arrays): recompute
    J = _compute_jacobians(orbit, model, K)
    if key is not None:
        _COMPUTED[key] = (J, _arrays_digest(J))
    return J


def _compute_jacobians(orbit: Any, model: Any, K: int) -> PeriodMapJacobians:
    """:func:`period_map_jacobians` without the cache."""
    diagram, plant = period_map_diagram(model, K)
    ad = diagram.ToAutoDiffXd()
    ad_plant = ad.GetSubsystemByName("plant")
    z = InitializeAutoDiff(np.zeros(_E + N_SLOPES))[:, 0]
    simulator = Simulator_[AutoDiffXd](ad)
    context = simulator.get_mutable_context()
    ad.get_input_port(0).FixValue(context, z[_E:])
    with np.errstate(divide="ignore", invalid="ignore"):  # sqrt(0)'s derivative in an unused branch
        X0 = state_from_normalised_error(orbit.X0, z[:_E], orbit.scales)
        ad_plant.GetMyMutableContextFromRoot(context).SetDiscreteState(plant.state_index, X0)
        simulator.Initialize()
        simulator.AdvanceTo(K * plant.time_step)
        X_end = ad_plant.GetMyContextFromRoot(context).get_discrete_state(plant.state_index).CopyToVector()
        e = normalised_error(X_end, _end_reference(orbit), orbit.scales)
    D = ExtractGradient(e)
    if not np.all(np.isfinite(D)):
        raise RuntimeError("the period map's derivatives are not finite (the period diverged)")
    A, B, r = np.array(D[:, :_E]), np.array(D[:, _E:]), np.array(ExtractValue(e)[:, 0], dtype=float)
    for a in (A, B, r):
        a.setflags(write=False)
    return PeriodMapJacobians(A=A, B=B, residual=r, period=model.period, steps_per_period=K)


def _end_reference(orbit: Any) -> np.ndarray:
    """The desired state one period on: ``X0`` with its position advanced by ``v T``."""
    return np.asarray(orbit.desired_state(orbit.period), dtype=float)


@dataclass(frozen=True)
class DifferencedPeriodMap:
    """Richardson-extrapolated central differences of a period map in the orbit's own coordinates
    (:func:`differenced_period_map`): an estimate independent of :func:`period_map_jacobians`.

    Attributes:
        A: (12,12) ``(4 D(h/2) - D(h)) / 3`` from central differences ``D`` at steps ``h``.
        A_check: (12,12) the same extrapolation at 4x smaller steps (``h/4``, ``h/8``).
        rel_step: ``h`` in normalised units (a fraction of each coordinate's ``PV``).
    """

    A: np.ndarray
    A_check: np.ndarray
    rel_step: float


def differenced_period_map(orbit: Any, period_map: Any, *, rel_step: float = 4e-3) -> DifferencedPeriodMap:
    """The Jacobian of ``period_map`` (states (n,18) at a period start ``t = 0`` -> states (n,18)
    one period later) at ``orbit.X0``, in the orbit's own coordinates (the normalised error at the
    start, through the exact inverse chart, and at the end against the desired state one period on),
    by Richardson-extrapolated central differences at two pairs of steps (all 96 starts in one call
    of ``period_map``). The open-loop map's exact Jacobian is :func:`period_map_jacobians`; this is
    its independent check, and the one home of the Jacobian of any other period map (a closed loop:
    a policy deciding each period's slopes from its start state)."""
    h = float(rel_step)
    if not (np.isfinite(h) and 0.0 < h < 0.5):
        raise ValueError(f"rel_step must be in (0, 0.5) (a fraction of PV), got {rel_step!r}")
    steps = h * np.array([1.0, 0.5, 0.25, 0.125])
    E = np.concatenate([s * sign * np.eye(_E) for s in steps for sign in (1.0, -1.0)])  # (96, 12)
    X = np.array([state_from_normalised_error(orbit.X0, e, orbit.scales) for e in E])
    end = normalised_error(np.asarray(period_map(X), dtype=float), _end_reference(orbit), orbit.scales)
    end = end.reshape(len(steps), 2, _E, _E)  # step, sign, column, row
    D = [(end[i, 0] - end[i, 1]).T / (2.0 * s) for i, s in enumerate(steps)]
    return DifferencedPeriodMap(A=(4.0 * D[1] - D[0]) / 3.0, A_check=(4.0 * D[3] - D[2]) / 3.0, rel_step=h)


def period_map_system(orbit: Any, *, model: Any = None, steps_per_period: int | None = None,
                      jacobians: PeriodMapJacobians | None = None) -> AffineSystem:
    """``orbit``'s linearised period map as a discrete Drake ``AffineSystem`` with ``dt = T``:
    state the normalised error at a period start (12), input the period's 60 raw slopes [rad/s],
    ``e[p+1] = A e[p] + B u[p] + residual``, output the state. ``DiscreteTimeLinearQuadraticRegulator``
    takes its ``A()``, ``B()``. ``jacobians``: reuse a :func:`period_map_jacobians` result."""
    J = jacobians if jacobians is not None else period_map_jacobians(orbit, model=model, steps_per_period=steps_per_period)
    return AffineSystem(A=J.A, B=J.B, f0=J.residual, C=np.eye(_E), D=np.zeros((_E, N_SLOPES)), y0=np.zeros(_E),
                        time_period=J.period)
