"""The integral-of-error controller state: a policy input that can cancel a constant
disturbance without a steady error.

A state-feedback policy ``u = f(e)`` meets a constant disturbance (a steady wind, a heavier
thorax) only at a steady error ``e_ss != 0`` with ``f(e_ss)`` the compensating slopes. A policy
that also sees ``z``, the running sum of some error channels over the periods, can hold
``e = 0``: at a steady state ``z`` stops changing only where the summed channels are zero, and the
compensation is carried by ``f(0, z_ss)``.

:class:`ErrorIntegral` says which channels of the normalised 12-dim error
``e = tracking_error / PV`` (``[x, theta, xdot, Omega]``, ``fwuav_drake.tracking``) are summed.
Once per period, at the period start, with the (measured) error ``e_k`` of that period:

    z_k = (1 - leak) z_{k-1} + e_k[channels],   z_{-1} = 0,

and the policy is called on ``[e_k, z_k]`` (B, 12 + n). ``leak = 0`` is the plain sum. The default
channels are the position error: a constant force needs a steady attitude tilt and thrust change,
so summing the attitude error would fight the tilt the compensation needs, while a position
offset is exactly what a steady force leaves behind a state feedback (the same choice as the
position-integral term of the MPC's objective). Yaw (channel 5) is not needed for the force
balance and can be added for a steady yaw moment.

An :class:`ErrorIntegral` is a controller state in the core's sense
(:func:`fwuav_drake.slope_policies.policy_state`: ``size``, ``initial``, ``update``,
``policy_input``): a :class:`learn.learned_policy.LearnedPolicy` with one offers it as its
``controller_state``, and the core's closed-loop period and the Drake ``PeriodicPolicyController``
(``z`` as discrete state) carry it without knowing what it is, through :meth:`ErrorIntegral.update`,
the one implementation. Its checkpoints are of kind ``integral`` (settings in the field
``error_integral``), which this class provides to ``learn.checkpoint_kinds`` through the
``fwuav.policy_kinds`` entry point, so ``learn`` loads them without importing ``lab``. No shipped
policy uses it (``lab/NOTES.md``, "Error integral"); its training options are
``fwuav lab train --error-integral``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Mapping

import numpy as np

__all__ = ["ErrorIntegral", "POSITION_CHANNELS", "N_ERRORS"]

#: Entries of the normalised tracking error (``fwuav_drake.tracking.normalised_error``).
N_ERRORS = 12
#: The position error ``x - x_d`` / PV: entries 0, 1, 2 of the normalised error.
POSITION_CHANNELS = (0, 1, 2)


@dataclass(frozen=True)
class ErrorIntegral:
    """Which normalised-error entries are summed into the controller state ``z``, and how.

    Attributes:
        channels: entries of the 12-dim normalised error summed (distinct, 0..11), in the order
            ``z`` holds them; default the position error (0, 1, 2).
        leak: ``z_k = (1 - leak) z_{k-1} + e_k[channels]``, in ``[0, 1)``; 0 (default) is the plain sum.
    """

    channels: tuple[int, ...] = POSITION_CHANNELS
    leak: float = 0.0
    #: The checkpoint kind (``learn.checkpoint_kinds``) and the checkpoint field of the settings.
    kind: ClassVar[str] = "integral"
    record_key: ClassVar[str] = "error_integral"

    def __post_init__(self) -> None:
        ch = tuple(self.channels)
        if not ch:
            raise ValueError("error integral channels must not be empty")
        if any(isinstance(c, bool) or not isinstance(c, (int, np.integer)) or not 0 <= c < N_ERRORS for c in ch):
            raise ValueError(f"error integral channels must be entries 0..{N_ERRORS - 1} of the normalised error, got {ch}")
        if len(set(ch)) != len(ch):
            raise ValueError(f"error integral channels must be distinct, got {ch}")
        object.__setattr__(self, "channels", tuple(int(c) for c in ch))
        leak = float(self.leak)
        if not (0.0 <= leak < 1.0):
            raise ValueError(f"error integral leak must be in [0, 1), got {self.leak!r}")
        object.__setattr__(self, "leak", leak)

    @property
    def size(self) -> int:
        """``n``, the entries of ``z``."""
        return len(self.channels)

    @property
    def n_inputs(self) -> int:
        """The policy's input width, ``12 + n``."""
        return N_ERRORS + self.size

    def initial(self, batch: int) -> np.ndarray:
        """``z`` before the first period: zeros (batch, n)."""
        return np.zeros((int(batch), self.size))

    def update(self, integral: np.ndarray, errors: np.ndarray) -> np.ndarray:
        """``z_k`` (B, n) from ``z_{k-1}`` (B, n) and the period's normalised errors ``e_k`` (B, 12)."""
        z = np.asarray(integral, dtype=float)
        e = np.asarray(errors, dtype=float)
        if e.ndim != 2 or e.shape[1] != N_ERRORS:
            raise ValueError(f"errors must have shape (B, {N_ERRORS}), got {e.shape}")
        if z.shape != (e.shape[0], self.size):
            raise ValueError(f"the error integral must have shape ({e.shape[0]}, {self.size}), got {z.shape}")
        summed = e[:, list(self.channels)]
        return summed + z if self.leak == 0.0 else summed + (1.0 - self.leak) * z

    def policy_input(self, errors: np.ndarray, integral: np.ndarray) -> np.ndarray:
        """The policy's input ``[e_k, z_k]`` (B, 12 + n)."""
        return np.concatenate([np.asarray(errors, dtype=float), np.asarray(integral, dtype=float)], axis=1)

    def along(self, errors: np.ndarray) -> np.ndarray:
        """``z_0 .. z_{P-1}`` (P, n) of one run whose period-start errors are ``errors`` (P, 12), by
        the same update as the closed loop (for training data recorded along runs)."""
        e = np.asarray(errors, dtype=float)
        if e.ndim != 2 or e.shape[1] != N_ERRORS:
            raise ValueError(f"errors must have shape (P, {N_ERRORS}), got {e.shape}")
        out = np.zeros((e.shape[0], self.size))
        z = self.initial(1)
        for k in range(e.shape[0]):
            z = self.update(z, e[k:k + 1])
            out[k] = z[0]
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"channels": list(self.channels), "leak": self.leak}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "ErrorIntegral":
        if not isinstance(data, Mapping) or set(data) - {"channels", "leak"} or "channels" not in data:
            raise ValueError(f"an error integral is {{'channels': [...], 'leak': x}}, got {data!r}")
        return cls(channels=tuple(data["channels"]), leak=data.get("leak", 0.0))
