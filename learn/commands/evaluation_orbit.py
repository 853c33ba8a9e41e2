"""The orbit an ``fwuav evaluate`` command flies (``--velocity``, ``--orbit``, a checkpoint's orbit or
the variant's default) and how the result names it; shared by ``evaluate policy``, ``ics``, ``report``,
``proxy`` and ``robustness``."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from fwuav_drake.orbit import shipped_orbit_name

__all__ = ["command_orbit", "orbit_label"]


def command_orbit(args: argparse.Namespace, checkpoints: Any = ()) -> Any:
    """The orbit of an ``evaluate`` command: ``--velocity`` (the member of ``--variant``'s shipped
    families flying at it, :func:`fwuav_drake.orbit.shipped_orbit`), or ``--orbit``; else the shipped orbit the given policy
    ``checkpoints`` (``.pt`` paths; other policy specifications are skipped) were trained on, never
    another orbit of their variant (:func:`learn.checkpoints.policy_orbit`); else the default orbit
    of ``--variant`` (consistent)."""
    from fwuav_drake.orbit import default_orbit, load_orbit, shipped_orbit
    from learn.checkpoints import policy_orbit

    velocity = getattr(args, "velocity", None)
    if velocity is not None:
        if args.orbit:
            raise ValueError("give either --orbit or --velocity (a member of a shipped family), not both")
        return shipped_orbit(args.variant or "consistent", velocity=velocity)
    if args.orbit:
        return load_orbit(args.orbit)
    pts = [Path(c) for c in checkpoints if Path(c).suffix == ".pt" and Path(c).exists()]
    if pts:
        return policy_orbit(pts, variant=args.variant)
    return default_orbit(args.variant or "consistent")


def orbit_label(args: argparse.Namespace, orbit: Any) -> str:
    """How the command named its orbit: the ``--orbit`` file, a family member by ``--variant`` and
    ``--velocity`` (``shipped:consistent velocity 0.5,0,0``), or the shipped orbit's name."""
    if args.orbit:
        return str(args.orbit)
    if getattr(args, "velocity", None) is not None:
        return f"shipped:{args.variant or 'consistent'} velocity {','.join(f'{v:g}' for v in args.velocity)}"
    return f"shipped:{shipped_orbit_name(orbit.fingerprint())}"
