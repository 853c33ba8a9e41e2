"""The network of an ensemble policy: the mean of member networks (:mod:`learn.ensemble`)."""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from .network import Architecture, CascadeForwardNet

__all__ = ["EnsembleNet", "check_members"]


def check_members(members: Any) -> int:
    """``members`` as an int >= 2, or a ``ValueError`` in one line (1 is a single network: no ensemble)."""
    if isinstance(members, bool) or not isinstance(members, (int, np.integer)) or members < 2:
        raise ValueError(f"an ensemble needs an integer number of members >= 2, got {members!r}")
    return int(members)


class EnsembleNet(nn.Module):
    """The mean of member networks ``(B, n_in) -> (B, 60)`` [rad/s], float64.

    Args:
        members: at least two configured :class:`CascadeForwardNet` with one architecture.
    """

    def __init__(self, members: Sequence[CascadeForwardNet]) -> None:
        super().__init__()
        members = list(members)
        check_members(len(members))
        for m in members:
            if not isinstance(m, CascadeForwardNet):
                raise TypeError(f"ensemble members must be CascadeForwardNet networks, got {type(m).__name__}")
        arch = members[0].architecture
        if any(m.architecture != arch for m in members):
            raise ValueError("ensemble members must share one architecture")
        self.members = nn.ModuleList(members)

    @classmethod
    def empty(cls, architecture: Architecture, n_members: int) -> "EnsembleNet":
        """An ensemble of ``n_members`` unconfigured networks (to load a state dict into)."""
        return cls([CascadeForwardNet(architecture) for _ in range(check_members(n_members))])

    @property
    def architecture(self) -> Architecture:
        """The members' architecture."""
        return self.members[0].architecture

    @property
    def n_members(self) -> int:
        return len(self.members)

    @property
    def hidden(self) -> int:
        return self.architecture.hidden

    @property
    def n_parameters(self) -> int:
        """All members' weights together."""
        return sum(m.n_parameters for m in self.members)

    @property
    def output_gain(self) -> torch.Tensor:
        """The output scaling (``mapminmax`` gain) of the first member: the members are configured on
        one data set, so it is theirs (what ``learn.trainers.normalised_mse`` normalises by)."""
        return self.members[0].output_gain

    @property
    def configured(self) -> torch.Tensor:
        """True when every member's scalings are configured."""
        return torch.tensor(all(bool(m.configured) for m in self.members))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The members' mean output [rad/s] (B,60) for normalised errors (B,n_in)."""
        return torch.stack([m(x) for m in self.members]).mean(0)
