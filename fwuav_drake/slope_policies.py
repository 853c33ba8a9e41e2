"""Wing-deviation policies and the shared post-processing of their 60 slopes.

A *policy* is any callable mapping a batch of normalised 12-dim errors ``(B, 12)`` (the input of
``decisions.md``, "Errors, scales, norms") to a batch of slopes ``(B, 60)`` [rad/s],
segment-major (entry ``6 s + j`` is the slope of channel ``j`` on segment ``s``). A policy that
sets the attribute ``wants_state = True`` receives the measured 18-vector states ``(B, 18)``
instead (the MPC expert does). An optional ``name`` attribute is used in messages.

Post-processing (pure functions, batched over any leading axes, used by the Drake controller and
by the batched evaluators alike):

* :func:`project_zero_sum`: per channel, subtract the mean slope over the 10 segments, so the
  deviation returns to zero at every period end.
* :func:`clip_slopes`: clip every slope to ``|slope| <= bound``.
* :func:`postprocess_slopes`: both, switchable. With both on it returns the Euclidean projection
  onto the *intersection* of the zero-sum set and the box (one shift per channel, then clip, the
  shift chosen so the clipped slopes still sum to zero). When the mean-subtracted slopes are
  inside the bound this is exactly "subtract the mean, then clip (a no-op)".
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np

from .integrators import N_SEGMENTS

__all__ = [
    "policy_state",
    "N_CHANNELS",
    "N_SLOPES",
    "SlopePolicy",
    "ZeroPolicy",
    "ConstantSchedulePolicy",
    "slope_bound",
    "project_zero_sum",
    "clip_slopes",
    "postprocess_slopes",
    "policy_name",
    "load_slope_policy",
]

#: Deviation channels and slopes per period (``model.md`` section 8).
N_CHANNELS = 6
N_SLOPES = N_SEGMENTS * N_CHANNELS

SlopePolicy = Callable[[np.ndarray], np.ndarray]


def slope_bound(frequency: float) -> float:
    """The slope bound ``0.5 f`` [rad/s] of ``decisions.md`` for a flapping frequency [Hz]."""
    f = float(frequency)
    if not (np.isfinite(f) and f > 0):
        raise ValueError(f"flapping frequency must be positive and finite, got {frequency!r}")
    return 0.5 * f


def _as_slopes(slopes: np.ndarray) -> np.ndarray:
    s = np.asarray(slopes, dtype=float)
    if s.shape[-1:] != (N_SLOPES,):
        raise ValueError(f"slopes must have {N_SLOPES} entries in the last axis, got shape {s.shape}")
    return s


def project_zero_sum(slopes: np.ndarray) -> np.ndarray:
    """Per channel, subtract the mean slope over the segments: (..., 60) -> (..., 60)."""
    s = _as_slopes(slopes)
    seg = s.reshape(s.shape[:-1] + (N_SEGMENTS, N_CHANNELS))
    return (seg - seg.mean(axis=-2, keepdims=True)).reshape(s.shape)


def clip_slopes(slopes: np.ndarray, bound: float) -> np.ndarray:
    """Clip every slope to ``[-bound, bound]`` [rad/s]."""
    b = _check_bound(bound)
    return np.clip(_as_slopes(slopes), -b, b)


def _check_bound(bound: float) -> float:
    b = float(bound)
    if not (np.isfinite(b) and b > 0):
        raise ValueError(f"slope bound must be positive and finite, got {bound!r}")
    return b


def _project_box_zero_sum(seg: np.ndarray, b: float) -> np.ndarray:
    """Euclidean projection of ``seg`` (..., n, C) onto ``{|u| <= b, sum_n u = 0}`` per channel.

    The solution is ``clip(s - lam, -b, b)`` with ``lam`` the root of the non-increasing,
    piecewise-linear ``g(lam) = sum clip(s - lam)``; its kinks are ``s +- b``, so the root is found
    exactly by evaluating ``g`` at the sorted kinks and interpolating linearly in the bracket.
    """
    x = np.moveaxis(seg, -2, -1)  # (..., C, n)
    kinks = np.sort(np.concatenate([x - b, x + b], -1), -1)  # (..., C, 2n)
    g = np.clip(x[..., None, :] - kinks[..., :, None], -b, b).sum(-1)  # (..., C, 2n), non-increasing
    # g(kinks[0]) = n b >= 0 and g(kinks[-1]) = -n b <= 0: the root is bracketed.
    idx = np.clip(np.sum(g > 0, axis=-1), 1, kinks.shape[-1] - 1)  # first kink with g <= 0
    lo = np.take_along_axis(kinks, idx[..., None] - 1, -1)[..., 0]
    hi = np.take_along_axis(kinks, idx[..., None], -1)[..., 0]
    g_lo = np.take_along_axis(g, idx[..., None] - 1, -1)[..., 0]
    g_hi = np.take_along_axis(g, idx[..., None], -1)[..., 0]
    denom = g_lo - g_hi
    safe = np.where(denom > 0, denom, 1.0)
    lam = np.where(denom > 0, lo + g_lo * (hi - lo) / safe, lo)
    u = np.clip(x - lam[..., None], -b, b)
    return np.moveaxis(u, -1, -2)


def postprocess_slopes(
    slopes: np.ndarray,
    *,
    bound: float | None,
    zero_sum_projection: bool = True,
    clip: bool = True,
) -> np.ndarray:
    """The slopes a policy's raw output ``slopes`` (..., 60) [rad/s] turns into when applied.

    Args:
        slopes: raw policy output, segment-major, any leading axes.
        bound: slope bound [rad/s] (``slope_bound(f)``); needed when ``clip`` is on.
        zero_sum_projection: make each channel's slopes sum to zero over the period.
        clip: enforce ``|slope| <= bound``.

    With both switches off the input is returned unchanged (as a float array).
    Non-finite slopes are an error (they would be silently spread by the projection).
    """
    s = _as_slopes(slopes)
    if not np.all(np.isfinite(s)):
        raise ValueError("slopes contain non-finite values")
    if clip:
        b = _check_bound(0.0 if bound is None else bound)
    if zero_sum_projection and clip:
        seg = s.reshape(s.shape[:-1] + (N_SEGMENTS, N_CHANNELS))
        mean = seg.mean(axis=-2, keepdims=True)
        centred = seg - mean
        inside = np.all(np.abs(centred) <= b, axis=(-2, -1))
        if np.all(inside):
            return centred.reshape(s.shape)
        return np.where(inside[..., None, None], centred, _project_box_zero_sum(seg, b)).reshape(s.shape)
    if zero_sum_projection:
        return project_zero_sum(s)
    if clip:
        return np.clip(s, -b, b)
    return s.copy()


def policy_state(policy: Any) -> Any:
    """The controller state of a stateful policy, or None for a state-feedback one.

    A policy opts in by an attribute ``controller_state``: an object with ``size`` (n, entries of
    the state), ``initial(B)`` (the state before the first period, (B, n)), ``update(state,
    errors)`` (the state after this period's normalised errors (B, 12), called once per period at
    its start, before the decision) and ``policy_input(errors, state)`` (what the policy is called
    on). The core carries the state like ``Delta`` and knows nothing else of it. A policy that
    wants the states (``wants_state``) and a controller state at once is refused (``TypeError``)."""
    spec = getattr(policy, "controller_state", None)
    if spec is None:
        return None
    missing = [m for m in ("size", "initial", "update", "policy_input") if not hasattr(spec, m)]
    if missing:
        raise TypeError(f"a policy's controller_state needs {', '.join(missing)} ({type(spec).__name__} has not)")
    if getattr(policy, "wants_state", False):
        raise TypeError("a policy cannot want the state (wants_state) and carry a controller state at once")
    return spec


def policy_name(policy: Any) -> str:
    """A readable name of a policy for messages: its ``name`` attribute, else its type/function."""
    name = getattr(policy, "name", None)
    if isinstance(name, str) and name:
        return name
    if hasattr(policy, "__name__"):
        return str(policy.__name__)
    return type(policy).__name__


class ZeroPolicy:
    """The nominal kinematics: zero slopes whatever the input."""

    name = "zero"
    wants_state = False
    #: The output does not depend on the input (a scalar-converted controller calls it on values).
    input_independent = True

    def __call__(self, errors: np.ndarray) -> np.ndarray:
        e = np.asarray(errors, dtype=float)
        return np.zeros((e.shape[0], N_SLOPES))

    def __repr__(self) -> str:
        return "ZeroPolicy()"


class ConstantSchedulePolicy:
    """The same 60 slopes [rad/s] every period, whatever the input (an open-loop schedule).

    Args:
        slopes: (60,) segment-major slopes [rad/s].
        name: label used in messages.
    """

    wants_state = False
    input_independent = True

    def __init__(self, slopes: np.ndarray, *, name: str = "constant-schedule") -> None:
        s = np.array(slopes, dtype=float)
        if s.shape != (N_SLOPES,) or not np.all(np.isfinite(s)):
            raise ValueError(f"constant schedule needs {N_SLOPES} finite slopes, got shape {s.shape}")
        s.setflags(write=False)
        self.slopes = s
        self.name = name

    def __call__(self, errors: np.ndarray) -> np.ndarray:
        e = np.asarray(errors, dtype=float)
        return np.broadcast_to(self.slopes, (e.shape[0], N_SLOPES)).copy()

    def __repr__(self) -> str:
        return f"ConstantSchedulePolicy(name={self.name!r})"


def load_slope_policy(spec: str | Path) -> SlopePolicy:
    """A fixed (not learned) policy from a command-line style specification.

    * ``"zero"``: :class:`ZeroPolicy`.
    * ``PATH.npy`` or ``PATH.json`` holding 60 numbers: a :class:`ConstantSchedulePolicy`.

    A learned checkpoint (``PATH.pt``) belongs to the learning layer: load it with
    ``learn.checkpoints.load_policy`` (or ``learn.checkpoints.load_any_policy`` for any of these
    specifications), which also checks its orbit and model variant.
    """
    text = str(spec)
    if text == "zero":
        return ZeroPolicy()
    p = Path(text)
    if p.suffix == ".pt":
        raise ValueError(f"{p} is a learned-policy checkpoint: load it with learn.checkpoints.load_policy")
    if not p.exists():
        raise FileNotFoundError(f"policy file not found: {p} (use 'zero' or a .pt/.npy/.json file)")
    if p.suffix in (".npy", ".json"):
        if p.suffix == ".npy":
            data = np.load(p)
        else:
            import json

            try:
                data = json.loads(p.read_text())
            except json.JSONDecodeError as err:
                raise ValueError(f"policy file {p} is not valid JSON: {err}") from None
            if isinstance(data, dict):
                data = data.get("slopes")
        arr = np.asarray(data, dtype=float).reshape(-1)
        if arr.shape != (N_SLOPES,):
            raise ValueError(f"policy file {p} must hold {N_SLOPES} slopes, got {arr.size} numbers")
        return ConstantSchedulePolicy(arr, name=f"constant-schedule:{p.name}")
    raise ValueError(f"unknown policy file type {p.suffix!r} for {p}: expected .pt, .npy or .json")
