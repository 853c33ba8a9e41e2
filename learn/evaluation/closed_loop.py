"""Batched closed-loop Monte-Carlo evaluation of a policy (``reference_learning.md`` section 5.2).

Each period ``k`` (time ``t = kT``), every run still alive goes through the core's one closed-loop
period, :func:`fwuav_drake.closed_loop_period.advance_period`:

1. the policy sees the normalised error ``e = tracking_error(X_meas, X_d) / PV`` of the measured
   state (the true state, or ``X (+) noise``) against the orbit's desired state at the period start,
   ``X_d(kT) = orbit.desired_state(kT)``: its phase-0 state, the position advanced by ``v kT`` on a
   moving orbit (a hover's is its phase-0 state at every period), or the measured state itself for a
   policy with ``wants_state = True``;
2. its 60 slopes are post-processed exactly as the Drake ``PeriodicPolicyController`` does
   (:func:`fwuav_drake.slope_policies.postprocess_slopes`: zero-sum projection and the bound
   ``|slope| <= 0.5 f``, both switchable) and integrated over one period with the carried deviation ``Delta``
   (100 Crouch-Grossman steps by default, :func:`fwuav_drake.integrators.integrate`);
3. ``Delta <- Delta + (T/10) sum_s slope_s`` (zero up to round-off with the projection);
4. ``e_i(k+1) = ||X((k+1)T) - X_d((k+1)T)||_W`` is recorded: the translation ``v t`` of a moving
   orbit is removed by the advancing desired state, so ``b``, ``t_T`` and the envelope follow the
   same rule on every orbit of a family.

Whole evaluation sets (chunks, worker processes, resume) are :mod:`.runner`'s; one recorded run is
:mod:`.trajectory`'s.

Divergence: a run whose state becomes non-finite, or whose weighted error exceeds
``divergence_threshold`` (default 1e3, i.e. a thousand perturbation scales: 0.8 m or 14 m/s off
the reference orbit), is marked diverged at that period and no longer integrated. Its error is
recorded at that period when finite, and ``inf`` afterwards, so every row stays in the matrix and
any metric sees it. A policy that returns non-finite slopes is marked the same way with its own
status. Nothing raises mid-run except a policy returning the wrong shape (a programming error).
"""
from __future__ import annotations

import hashlib
import json
import os
import warnings
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from fwuav_drake.closed_loop_period import (
    DIVERGED_NONFINITE,
    DIVERGED_THRESHOLD,
    OK,
    POLICY_NONFINITE,
    STATUS_NAMES,
    PeriodSettings,
    advance_period,
    divergence_status,
)
from fwuav_drake.disturbances import Disturbance
from fwuav_drake.slope_policies import policy_state
from fwuav_drake.fileio import atomic_savez
from fwuav_drake.measurement_noise import MeasurementNoise, run_noise_seed
from fwuav_drake.model import FlappingWingModel
from fwuav_drake.orbit import HoverOrbit
from fwuav_drake.slope_policies import slope_bound as default_slope_bound

from .control import N_CHANNELS

__all__ = [
    "ClosedLoopConfig",
    "BatchResult",
    "evaluate_batch",
    "plant_model",
    "array_sha256",
    "settings_digest",
    "STATUS_NAMES",
    "DEFAULT_DIVERGENCE_THRESHOLD",
    "OK",
    "DIVERGED_THRESHOLD",
    "DIVERGED_NONFINITE",
    "POLICY_NONFINITE",
]

#: Weighted error above which a run counts as diverged and stops being integrated.
DEFAULT_DIVERGENCE_THRESHOLD = 1e3
# Run status codes (OK, DIVERGED_*, POLICY_NONFINITE, STATUS_NAMES): fwuav_drake.closed_loop_period's.


@dataclass(frozen=True)
class ClosedLoopConfig:
    """Settings of the closed loop (identical for every method evaluated).

    Attributes:
        periods: flapping periods per run (200 in the reference).
        steps_per_period: integration steps per period (multiple of 10).
        zero_sum_projection: subtract each channel's mean slope before applying (``decisions.md``);
            False reproduces the reference's drifting deviation.
        clip: clip applied slopes to ``|slope| <= slope_bound``.
        slope_bound: the bound [rad/s]; None means ``0.5 f`` of the model.
        divergence_threshold: weighted error above which a run is marked diverged; None: only
            non-finite states count as diverged.
        method: ``"cg4"`` (Crouch-Grossman, default) or ``"rk4"``.
        noise: measurement noise on the policy input, or None.
    """

    periods: int = 200
    steps_per_period: int = 100
    zero_sum_projection: bool = True
    clip: bool = True
    slope_bound: float | None = None
    divergence_threshold: float | None = DEFAULT_DIVERGENCE_THRESHOLD
    method: str = "cg4"
    noise: MeasurementNoise | None = None

    def __post_init__(self) -> None:
        if int(self.periods) != self.periods or self.periods < 0:
            raise ValueError(f"periods must be a non-negative integer, got {self.periods}")
        self.period_settings()  # checks the rest

    def period_settings(self) -> PeriodSettings:
        """The settings of one period for :func:`fwuav_drake.closed_loop_period.advance_period`."""
        return PeriodSettings(steps_per_period=self.steps_per_period, zero_sum_projection=self.zero_sum_projection,
                              clip=self.clip, slope_bound=self.slope_bound, method=self.method,
                              divergence_threshold=self.divergence_threshold, noise=self.noise)  # fmt: skip

    def bound_for(self, model: FlappingWingModel) -> float | None:
        """The clipping bound used with ``model`` (None when clipping is off)."""
        return self.period_settings().bound_for(model)

    def controller_settings(self, orbit: HoverOrbit) -> PeriodSettings:
        """:meth:`period_settings` with the slope bound the controller uses: ``slope_bound``, or
        ``0.5 f`` of the orbit it was built on, not of the plant (whose wing-beat frequency a
        disturbance may change; ``fwuav_drake.disturbances``). Equal to the plant's in still air."""
        s = self.period_settings()
        if s.clip and s.slope_bound is None:
            s = replace(s, slope_bound=default_slope_bound(orbit.frequency))
        return s

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["noise"] = None if self.noise is None else self.noise.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ClosedLoopConfig":
        d = dict(d)
        if d.get("noise") is not None:
            d["noise"] = MeasurementNoise(**d["noise"])
        return cls(**d)


@dataclass(frozen=True, eq=False)
class BatchResult:
    """Closed-loop errors of a batch of runs.

    Attributes:
        errors: ``||X(kT) - X_d||_W`` (B, periods+1), k = 0..periods; ``inf`` after divergence.
        status: run status code (B,) (see ``STATUS_NAMES``).
        diverged_period: period index at which the run was marked diverged, -1 if never (B,).
        clipped_periods: number of periods in which at least one slope was clipped (B,).
    """

    errors: np.ndarray
    status: np.ndarray
    diverged_period: np.ndarray
    clipped_periods: np.ndarray


def evaluate_batch(
    policy: Callable[[np.ndarray], np.ndarray],
    orbit: HoverOrbit,
    X0: np.ndarray,
    config: ClosedLoopConfig = ClosedLoopConfig(),
    *,
    model: FlappingWingModel | None = None,
    run_index: np.ndarray | None = None,
    noise_seed: int | None = None,
    on_period: Callable[[int], None] | None = None,
    checkpoint: str | os.PathLike[str] | None = None,
    checkpoint_every: int = 10,
) -> BatchResult:
    """Close the loop with ``policy`` from every state of ``X0`` (B,18) for ``config.periods`` periods.

    Args:
        policy: (b,12) normalised errors -> (b,60) slopes [rad/s]; called once per period with the
            rows still alive (a policy with a ``controller_state`` gets ``[e, z]``, its state ``z``
            carried per run, :func:`fwuav_drake.slope_policies.policy_state`).
        orbit: the reference orbit (``X_d(kT)`` = :meth:`~fwuav_drake.orbit.HoverOrbit.desired_state`,
            its phase-0 state with the position advanced at its velocity; ``PV`` = its scales).
        X0: initial states (B,18).
        config: closed-loop settings.
        model: the plant (default ``orbit.model()``; a disturbed plant from
            :meth:`fwuav_drake.disturbances.Disturbance.plant_model`); the slope bound stays the orbit's.
        run_index: global index of each run (B,), which seeds its measurement noise.
        noise_seed: base seed of the measurement noise (needed when ``config.noise`` is set).
        on_period: called with the number of periods done after each period (progress reporting).
        checkpoint: file for the loop state (states, deviations, errors, status) every
            ``checkpoint_every`` periods, written atomically; when it exists, the batch resumes from it
            and gives the errors of an uninterrupted run bit for bit (the noise depends only on the
            run index and the period). It is checked against ``X0``, ``run_index``, ``config``,
            ``noise_seed``, the orbit and the model; the caller keeps the policy the same
            (:func:`run_evaluation` does, through its parts manifest). It is left in place after the last period: the caller deletes it once the
            result is saved.
        checkpoint_every: periods between two checkpoint writes.
    """
    model = orbit.model() if model is None else model  # the plant; the policy and the orbit stay nominal
    X = np.array(X0, dtype=float, copy=True)
    if X.ndim != 2 or X.shape[1] != 18:
        raise ValueError(f"initial states must have shape (B, 18), got {X.shape}")
    B, P = X.shape[0], int(config.periods)
    Xd, pv = np.asarray(orbit.X0), np.asarray(orbit.scales)
    run_index = np.arange(B) if run_index is None else np.asarray(run_index)
    run_seeds = None
    if config.noise is not None:
        if noise_seed is None:
            raise ValueError("measurement noise needs a noise_seed")
        run_seeds = [run_noise_seed(noise_seed, i) for i in run_index]
    settings = config.controller_settings(orbit)

    errors = np.full((B, P + 1), np.inf)
    diverged_period = np.full(B, -1, dtype=np.int32)
    clipped = np.zeros(B, dtype=np.int32)
    delta = np.zeros((B, N_CHANNELS))
    spec = policy_state(policy)  # its controller state z is carried like delta (none: None)
    z_state = None if spec is None else spec.initial(B)
    errors[:, 0], status = divergence_status(X, Xd, pv, config.divergence_threshold)
    diverged_period[status != OK] = 0
    start = 0
    if checkpoint is not None:
        if int(checkpoint_every) != checkpoint_every or checkpoint_every <= 0:
            raise ValueError(f"checkpoint_every must be a positive integer, got {checkpoint_every}")
        batch_id = {"X0": array_sha256(X0), "run_index": run_index.tolist(), "config": config.to_dict()}
        fingerprint = settings_digest(batch_id | {"noise_seed": noise_seed, "orbit": orbit.fingerprint(), "model": model.describe()})
        # checkpoints of the first version (2026-12-12, before 17:00 UTC) hashed the batch only
        state = _read_batch_checkpoint(Path(checkpoint), (fingerprint, settings_digest(batch_id)), B, P)
        if state is not None:
            start = state.pop("periods_done")
            X, delta, errors = state["X"], state["delta"], state["errors"]
            status, diverged_period, clipped = state["status"], state["diverged_period"], state["clipped"]
            if spec is not None:
                if state.get("controller_state") is None or state["controller_state"].shape != z_state.shape:
                    raise ValueError(f"evaluation checkpoint {checkpoint} holds no controller state of this policy's "
                                     "size: it was made for another policy; remove it to start the batch over")
                z_state = state["controller_state"]
    with np.errstate(all="ignore"):
        for k in range(start, P):
            alive = np.flatnonzero(status == OK)
            if alive.size == 0:
                break
            seeds = None if run_seeds is None else [run_seeds[i] for i in alive]
            out = advance_period(model, X[alive], delta[alive], period_index=k, settings=settings, orbit=orbit,
                                 policy=policy, noise_seeds=seeds,
                                 state=None if z_state is None else z_state[alive])  # fmt: skip
            status[alive] = out.status
            ended = out.status != OK
            diverged_period[alive[ended]] = np.where(out.status[ended] == POLICY_NONFINITE, k, k + 1)
            if not np.any(out.integrated):
                break
            X[alive], delta[alive] = out.X, out.deviation
            if z_state is not None:
                z_state[alive] = out.state
            clipped[alive] += out.clipped
            errors[alive, k + 1] = out.error
            if checkpoint is not None and (k + 1) % checkpoint_every == 0 and k + 1 < P:
                more = {} if z_state is None else {"controller_state": z_state}
                atomic_savez(Path(checkpoint), fingerprint=np.array(fingerprint), periods_done=np.array(k + 1),
                             X=X, delta=delta, errors=errors, status=status, diverged_period=diverged_period,
                             clipped=clipped, **more)  # fmt: skip
            if on_period is not None:
                on_period(k + 1)
    return BatchResult(errors=errors, status=status, diverged_period=diverged_period, clipped_periods=clipped)


def plant_model(orbit: HoverOrbit, model: FlappingWingModel | None, disturbance: Disturbance | None) -> FlappingWingModel:
    """The plant of an evaluation: ``model`` (default ``orbit.model()``) with ``disturbance`` applied."""
    if disturbance is not None and not isinstance(disturbance, Disturbance):
        raise TypeError(f"disturbance must be a fwuav_drake.disturbances.Disturbance, got {type(disturbance).__name__}")
    model = orbit.model() if model is None else model
    return model if disturbance is None else disturbance.plant_model(model)


_CHECKPOINT_FIELDS = ("X", "delta", "errors", "status", "diverged_period", "clipped")


def array_sha256(a: np.ndarray) -> str:
    """SHA-256 of an array's float64 bytes (identifies initial states in checkpoints and manifests)."""
    return hashlib.sha256(np.ascontiguousarray(a, dtype=float).tobytes()).hexdigest()


def _read_batch_checkpoint(path: Path, accepted: tuple[str, ...], B: int, P: int) -> dict[str, Any] | None:
    """The loop state saved in ``path``, or None when there is none (or it is torn: the batch starts
    over, with a warning). A readable checkpoint whose fingerprint is not in ``accepted`` (made for
    another batch) is an error."""
    if not path.exists():
        return None
    try:
        with np.load(path) as z:
            state = {k: z[k].copy() for k in _CHECKPOINT_FIELDS}
            state["controller_state"] = z["controller_state"].copy() if "controller_state" in z.files else None
            stored, done = str(z["fingerprint"]), int(z["periods_done"])
    except Exception as exc:  # an interrupted write (atomic writes make this unlikely)
        warnings.warn(f"unreadable evaluation checkpoint {path} ({exc}); the batch starts over")
        return None
    if stored not in accepted:
        raise ValueError(f"evaluation checkpoint {path} was made for other initial states, run indices, "
                         f"closed-loop settings, noise seed, orbit or model; remove it (or, under "
                         f"run_evaluation, its parts folder {path.parent}) to start that batch over")
    if not (0 < done <= P) or state["X"].shape != (B, 18) or state["errors"].shape != (B, P + 1):
        raise ValueError(f"evaluation checkpoint {path} is inconsistent: {done} periods done of {P}, "
                         f"states {state['X'].shape} for a batch of {B}")
    state["periods_done"] = done
    return state


def settings_digest(obj: Any) -> str:
    """A 16-hex-digit digest of JSON-ready settings (checkpoint fingerprints, resume checks)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]
