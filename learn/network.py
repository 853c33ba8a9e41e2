"""The cascade-forward policy network of the paper (MATLAB ``cascadeforwardnet([H])``).

Forward map for a batch of normalised 12-dim errors ``x`` (dimensionless, ``e / PV``):

* input scaling (fixed from the initial data set): ``x~ = P (g_x * (x - x_min) - 1)``, i.e.
  ``mapminmax`` onto [-1, 1] followed by a ``processpca`` rotation ``P`` (12 x 12, orthogonal);
* hidden layer: ``h = sigma(W1 x~ + b1)``, leaky ReLU ``sigma(n) = max(0.01 n, n)``;
* output layer (linear) with the direct "cascade" link: ``y~ = Wd x~ + W2 h + b2``;
* output scaling: ``y = y_min + (y~ + 1) / g_y`` (reverse ``mapminmax``), ``y`` in rad/s.

Parameters: ``W1`` (H,12), ``b1`` (H), ``Wd`` (60,12), ``W2`` (60,H), ``b2`` (60), so
``N_theta = 73 H + 780``. The flat vector ``theta`` concatenates them in that order, each
row-major. Everything is ``torch.float64``.

The Jacobians with respect to ``theta`` are analytic (the net has two layers). They are written
in the "structured" coordinates the trainers use: the hidden block ``U = [W1 | b1]`` (H,13) and
the output block ``V = [Wd | W2 | b2]`` (60, 13+H); ``d y~_o / d V[o', q] = delta_oo' phi_q``
with the features ``phi = [x~, h, 1]``, and ``d y~_o / d U[k, m] = W2[o, k] sigma'(a_k) psi_m``
with ``psi = [x~, 1]``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

__all__ = [
    "CascadeForwardNet",
    "Architecture",
    "parameter_count",
    "mapminmax_settings",
    "N_INPUTS",
    "N_OUTPUTS",
    "LEAKY_SLOPE",
]

N_INPUTS = 12
N_OUTPUTS = 60
LEAKY_SLOPE = 0.01
DTYPE = torch.float64


def parameter_count(hidden: int, n_inputs: int = N_INPUTS, n_outputs: int = N_OUTPUTS) -> int:
    """``N_theta`` of the cascade net: ``H n_in + H + n_out n_in + n_out H + n_out`` (73 H + 780)."""
    return hidden * n_inputs + hidden + n_outputs * n_inputs + n_outputs * hidden + n_outputs


@dataclass(frozen=True)
class Architecture:
    """What fixes the shape of a :class:`CascadeForwardNet` (saved with every checkpoint)."""

    hidden: int = 36
    n_inputs: int = N_INPUTS
    n_outputs: int = N_OUTPUTS
    leaky_slope: float = LEAKY_SLOPE
    input_pca: bool = True

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "cascade-forward", "hidden": self.hidden, "n_inputs": self.n_inputs,
                "n_outputs": self.n_outputs, "leaky_slope": self.leaky_slope, "input_pca": self.input_pca}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Architecture":
        if d.get("kind", "cascade-forward") != "cascade-forward":
            raise ValueError(f"unknown network kind {d.get('kind')!r}")
        return cls(hidden=int(d["hidden"]), n_inputs=int(d["n_inputs"]), n_outputs=int(d["n_outputs"]),
                   leaky_slope=float(d["leaky_slope"]), input_pca=bool(d.get("input_pca", True)))


def mapminmax_settings(data: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(min, gain)`` per column for ``mapminmax`` onto [-1, 1]; a constant column gets gain 1
    (it is then mapped to ``-1``, as MATLAB's ``removeconstantrows`` would drop it)."""
    lo = data.min(0).values
    span = data.max(0).values - lo
    gain = torch.where(span > 0, 2.0 / torch.where(span > 0, span, torch.ones_like(span)), torch.ones_like(span))
    return lo, gain


def _pca_rotation(z: torch.Tensor) -> torch.Tensor:
    """Orthogonal rotation onto the principal directions of the (uncentred) scaled inputs ``z``
    (N,12), in decreasing singular-value order, each row signed so its largest entry is positive.
    ``processpca`` with ``maxfrac = 0`` keeps every component, so this is a pure rotation."""
    _, _, vh = torch.linalg.svd(z, full_matrices=True)
    idx = vh.abs().argmax(1)
    sign = torch.sign(vh[torch.arange(vh.shape[0]), idx])
    sign[sign == 0] = 1.0
    return vh * sign[:, None]


class CascadeForwardNet(nn.Module):
    """Cascade-forward network ``(B,12) -> (B,60)`` in float64, with frozen input/output scalings.

    Call :meth:`configure` once on the initial data set (sets the scalings), then
    :meth:`initialise` (fresh random weights) before each training, as MATLAB's ``init``.
    """

    def __init__(self, architecture: Architecture | None = None, *, hidden: int | None = None) -> None:
        super().__init__()
        if architecture is None:
            architecture = Architecture(hidden=36 if hidden is None else int(hidden))
        elif hidden is not None and hidden != architecture.hidden:
            raise ValueError("give the hidden size through the architecture or hidden, not both")
        if architecture.hidden < 1:
            raise ValueError(f"hidden size must be >= 1, got {architecture.hidden}")
        self.architecture = architecture
        H, ni, no = architecture.hidden, architecture.n_inputs, architecture.n_outputs
        z = lambda *s: torch.zeros(*s, dtype=DTYPE)  # noqa: E731
        self.W1 = nn.Parameter(z(H, ni))
        self.b1 = nn.Parameter(z(H))
        self.Wd = nn.Parameter(z(no, ni))
        self.W2 = nn.Parameter(z(no, H))
        self.b2 = nn.Parameter(z(no))
        self.register_buffer("input_min", z(ni))
        self.register_buffer("input_gain", torch.ones(ni, dtype=DTYPE))
        self.register_buffer("input_rotation", torch.eye(ni, dtype=DTYPE))
        self.register_buffer("output_min", -torch.ones(no, dtype=DTYPE))
        self.register_buffer("output_gain", torch.ones(no, dtype=DTYPE))
        self.register_buffer("configured", torch.zeros((), dtype=torch.bool))

    # ------------------------------------------------------------------ sizes
    @property
    def hidden(self) -> int:
        return self.architecture.hidden

    @property
    def n_parameters(self) -> int:
        return parameter_count(self.hidden, self.architecture.n_inputs, self.architecture.n_outputs)

    @property
    def n_hidden_block(self) -> int:
        """Size of the structured hidden block ``U = [W1 | b1]``: ``H (n_in + 1)``."""
        return self.hidden * (self.architecture.n_inputs + 1)

    @property
    def n_features(self) -> int:
        """``Q = n_in + H + 1``, the length of ``phi = [x~, h, 1]``."""
        return self.architecture.n_inputs + self.hidden + 1

    # ------------------------------------------------------------------ scalings
    def configure(self, inputs: np.ndarray | torch.Tensor, targets: np.ndarray | torch.Tensor) -> "CascadeForwardNet":
        """Fix the input ``mapminmax`` + PCA and the output ``mapminmax`` from a data set
        (inputs (N,12) normalised errors, targets (N,60) slopes [rad/s])."""
        x = _as_tensor(inputs, self.architecture.n_inputs, "inputs")
        y = _as_tensor(targets, self.architecture.n_outputs, "targets")
        if x.shape[0] != y.shape[0] or x.shape[0] < 2:
            raise ValueError(f"configure needs >= 2 matching rows, got {x.shape[0]} inputs and {y.shape[0]} targets")
        with torch.no_grad():
            lo, gain = mapminmax_settings(x)
            self.input_min.copy_(lo)
            self.input_gain.copy_(gain)
            if self.architecture.input_pca:
                self.input_rotation.copy_(_pca_rotation(gain * (x - lo) - 1.0))
            lo, gain = mapminmax_settings(y)
            self.output_min.copy_(lo)
            self.output_gain.copy_(gain)
            self.configured.fill_(True)
        return self

    def scale_inputs(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised errors (B,12) -> internal inputs ``x~`` (B,12)."""
        return (self.input_gain * (x - self.input_min) - 1.0) @ self.input_rotation.T

    def scale_targets(self, y: torch.Tensor) -> torch.Tensor:
        """Physical slopes (B,60) -> internal outputs ``y~`` in [-1, 1] on the configuring set."""
        return self.output_gain * (y - self.output_min) - 1.0

    def unscale_outputs(self, yt: torch.Tensor) -> torch.Tensor:
        """Internal outputs ``y~`` -> physical slopes [rad/s]."""
        return self.output_min + (yt + 1.0) / self.output_gain

    # ------------------------------------------------------------------ weights
    @torch.no_grad()
    def initialise(self, generator: torch.Generator) -> "CascadeForwardNet":
        """Fresh random weights, every weight and bias uniform in [-1, 1]: MATLAB's ``rands``
        fallback of ``initnw`` for layers without a finite active range (leaky ReLU, purelin).
        (A fan-in-scaled start made ``trainbr``'s first evidence update over-regularise: larger
        final errors and stalled ``mu`` on our benchmarks.)"""
        for p in self._ordered():
            u = torch.rand(p.shape, generator=generator, dtype=DTYPE)
            p.copy_(2.0 * u - 1.0)
        return self

    def get_theta(self) -> torch.Tensor:
        """The flat parameter vector ``[W1, b1, Wd, W2, b2]`` (row-major), a detached copy."""
        return torch.cat([p.detach().reshape(-1) for p in self._ordered()])

    @torch.no_grad()
    def set_theta(self, theta: torch.Tensor | np.ndarray) -> "CascadeForwardNet":
        """Load a flat parameter vector (see :meth:`get_theta`)."""
        th = torch.as_tensor(theta, dtype=DTYPE).reshape(-1)
        if th.numel() != self.n_parameters:
            raise ValueError(f"theta must have {self.n_parameters} entries, got {th.numel()}")
        if not torch.all(torch.isfinite(th)):
            raise ValueError("theta contains non-finite values")
        i = 0
        for p in self._ordered():
            p.copy_(th[i:i + p.numel()].view_as(p))
            i += p.numel()
        return self

    def _ordered(self) -> tuple[nn.Parameter, ...]:
        return (self.W1, self.b1, self.Wd, self.W2, self.b2)

    # structured <-> flat ------------------------------------------------
    def structured_from_theta(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Split a flat ``theta`` (or a batch (...,P)) into ``(U, V)``: (...,H,13), (...,60,Q)."""
        H, ni, no = self.hidden, self.architecture.n_inputs, self.architecture.n_outputs
        lead = theta.shape[:-1]
        i = 0
        parts = []
        for shape in ((H, ni), (H,), (no, ni), (no, H), (no,)):
            n = int(np.prod(shape))
            parts.append(theta[..., i:i + n].reshape(*lead, *shape))
            i += n
        W1, b1, Wd, W2, b2 = parts
        U = torch.cat([W1, b1[..., None]], -1)
        V = torch.cat([Wd, W2, b2[..., None]], -1)
        return U, V

    def theta_from_structured(self, U: torch.Tensor, V: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`structured_from_theta`."""
        ni, H = self.architecture.n_inputs, self.hidden
        lead = U.shape[:-2]
        flat = lambda a: a.reshape(*lead, -1)  # noqa: E731
        return torch.cat([flat(U[..., :ni]), U[..., ni], flat(V[..., :ni]), flat(V[..., ni:ni + H]), V[..., -1]], -1)

    # ------------------------------------------------------------------ forward
    def hidden_terms(self, xt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """For internal inputs ``x~`` (B,12): ``(h, sigma'(a), phi, psi)`` with
        ``phi = [x~, h, 1]`` (B,Q) and ``psi = [x~, 1]`` (B,13)."""
        a = xt @ self.W1.T + self.b1
        slope = torch.where(a >= 0, torch.ones_like(a), torch.full_like(a, self.architecture.leaky_slope))
        h = a * slope
        one = torch.ones(xt.shape[0], 1, dtype=DTYPE)
        return h, slope, torch.cat([xt, h, one], 1), torch.cat([xt, one], 1)

    def forward_internal(self, xt: torch.Tensor) -> torch.Tensor:
        """Internal outputs ``y~`` (B,60) from internal inputs ``x~`` (B,12)."""
        h = torch.nn.functional.leaky_relu(xt @ self.W1.T + self.b1, self.architecture.leaky_slope)
        return xt @ self.Wd.T + h @ self.W2.T + self.b2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Physical slopes [rad/s] (B,60) from normalised errors (B,12)."""
        return self.unscale_outputs(self.forward_internal(self.scale_inputs(x)))

    # ------------------------------------------------------------------ Jacobians
    @torch.no_grad()
    def jacobian(self, x: torch.Tensor, *, physical: bool = True) -> torch.Tensor:
        """``d f(x_n; theta) / d theta`` for a batch (B,12): (B, 60, N_theta), flat ``theta`` order.

        ``physical=True`` differentiates the physical outputs [rad/s]; False the internal ``y~``.
        Memory is ``B * 60 * N_theta`` doubles: use it for small batches (e.g. ``f(0, theta)``).
        """
        xt = self.scale_inputs(torch.as_tensor(x, dtype=DTYPE).reshape(-1, self.architecture.n_inputs))
        _, slope, phi, psi = self.hidden_terms(xt)
        no = self.architecture.n_outputs
        eye = torch.eye(no, dtype=DTYPE)
        # dV[n, o, o', q] = delta_oo' phi_nq ; dU[n, o, k, m] = W2[o,k] slope_nk psi_nm
        dV = eye[None, :, :, None] * phi[:, None, None, :]
        dU = self.W2.detach()[None, :, :, None] * (slope[:, :, None] * psi[:, None, :])[:, None]
        J = self.theta_from_structured(dU, dV)  # (B, 60, P)
        if physical:
            J = J / self.output_gain[None, :, None]
        return J

    @torch.no_grad()
    def vjp(self, x: torch.Tensor, v: torch.Tensor, *, physical: bool = True) -> torch.Tensor:
        """Per-sample ``J_n^T v_n`` for inputs (B,12) and cotangents (B,60): (B, N_theta).

        Never forms the (B,60,N_theta) Jacobian; used for the Fisher matrix."""
        xt = self.scale_inputs(torch.as_tensor(x, dtype=DTYPE))
        v = torch.as_tensor(v, dtype=DTYPE)
        if physical:
            v = v / self.output_gain
        _, slope, phi, psi = self.hidden_terms(xt)
        dV = v[:, :, None] * phi[:, None, :]
        dU = ((v @ self.W2.detach()) * slope)[:, :, None] * psi[:, None, :]
        return self.theta_from_structured(dU, dV)


def _as_tensor(a: np.ndarray | torch.Tensor, width: int, name: str) -> torch.Tensor:
    t = torch.as_tensor(np.array(a, dtype=float) if not isinstance(a, torch.Tensor) else a, dtype=DTYPE)
    if t.ndim != 2 or t.shape[1] != width:
        raise ValueError(f"{name} must have shape (N, {width}), got {tuple(t.shape)}")
    if not torch.all(torch.isfinite(t)):
        raise ValueError(f"{name} contain non-finite values")
    return t
