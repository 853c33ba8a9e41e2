"""The plant-disturbance flags of ``fwuav evaluate policy`` (and the ``--disturbance-set`` of
``fwuav evaluate robustness``): one :class:`fwuav_drake.disturbances.Disturbance` from the command line.

Units: m/s, s, Hz; the inertial frame is x forward, y right, z down. Negative values are written
as they are (``--wind -0.1,0,0``); an axis name with a sign after ``=`` (``--wind-direction=-x``).
Air speeds are at most ``MAX_AIR_SPEED`` (100 m/s) and turbulence at most ``MAX_SINES`` sines.
Malformed values are refused
by ``argparse`` (one line, exit status 2); values that parse but are wrong (a NaN, a non-positive
scale) by the ``Disturbance`` itself, before any work starts.
"""
from __future__ import annotations

import argparse
from typing import Any

from fwuav_drake.disturbances import MAX_SINES
from fwuav_drake.validation import int_flag, seed_flag

__all__ = ["add_disturbance_args", "disturbance_from_args", "vector_flag"]

_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}
_BODY_CHOICES = ("thorax", "abdomen", "wing", "all")


def _numbers(text: str, n: int, what: str) -> tuple[float, ...]:
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(parts) != n or len(values) != n:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return values


def vector_flag(what: str = "VX,VY,VZ (three numbers, m/s)"):
    """An ``argparse`` type: three comma-separated numbers."""
    def parse(text: str) -> tuple[float, ...]:
        return _numbers(text, 3, what)

    parse.__name__ = "a 3-vector"
    return parse


def _direction(text: str) -> tuple[float, ...]:
    t = text.strip().lower()
    sign = -1.0 if t.startswith("-") else 1.0
    if t.lstrip("+-") in _AXES:
        return tuple(sign * v for v in _AXES[t.lstrip("+-")])
    return _numbers(text, 3, "x, y, z (optionally signed: -x) or DX,DY,DZ")


def _gust(text: str) -> tuple[float, ...]:
    return _numbers(text, 5, "START,DURATION,VX,VY,VZ (s, s, m/s)")


def _body_scale(text: str) -> tuple[str, float]:
    body, sep, value = text.rpartition("=")
    body = body if sep else "all"
    if body not in _BODY_CHOICES:
        raise argparse.ArgumentTypeError(f"expected [BODY=]FACTOR with BODY one of {', '.join(_BODY_CHOICES)}, got {text!r}")
    try:
        return body, float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected [BODY=]FACTOR with a number FACTOR, got {text!r}") from None


def _band(text: str) -> tuple[float, ...]:
    return _numbers(text, 2, "F_MIN,F_MAX (Hz)")


def add_disturbance_args(q: argparse.ArgumentParser) -> None:
    """Add the disturbance flags to ``q`` (defaults: the nominal plant)."""
    g = q.add_argument_group("plant disturbance (the policy and the orbit stay nominal; docs/evaluation.md)")
    g.add_argument("--wind", type=vector_flag(), default=None, metavar="VX,VY,VZ",
                   help="steady inertial wind [m/s] (x forward, y right, z down)")
    g.add_argument("--wind-speed", type=float, default=None, metavar="M_S",
                   help="steady wind speed [m/s], along --wind-direction (instead of --wind)")
    g.add_argument("--wind-direction", type=_direction, default=None, metavar="DIR",
                   help="direction of --wind-speed: x, y, z, -x, ... (write --wind-direction=-x) or DX,DY,DZ (normalised)")
    g.add_argument("--gust", dest="gusts", type=_gust, action="append", default=[], metavar="START,DURATION,VX,VY,VZ",
                   help="a 1-cosine gust: start [s], duration [s], peak air velocity [m/s] (repeat to add gusts)")
    g.add_argument("--turbulence", type=vector_flag("RX,RY,RZ (rms air speed per axis, m/s)"), default=None,
                   metavar="RX,RY,RZ", help="sum-of-sines turbulence with this rms air speed per axis [m/s]")
    g.add_argument("--turbulence-band", type=_band, default=None, metavar="F_MIN,F_MAX",
                   help="turbulence frequency band [Hz] (default 0.2,5; with --turbulence)")
    g.add_argument("--turbulence-sines", type=int_flag(minimum=1, maximum=MAX_SINES), default=None, metavar="N",
                   help=f"turbulence sines (default 20, at most {MAX_SINES})")
    g.add_argument("--turbulence-seed", type=seed_flag(), default=None, metavar="SEED",
                   help="seed of the turbulence phases (default 0)")
    g.add_argument("--mass-scale", dest="mass_scales", type=_body_scale, action="append", default=[],
                   metavar="[BODY=]FACTOR",
                   help="scale a body's mass (and its inertia with it: a denser body); BODY thorax, abdomen, wing "
                        "or all (the default); repeat for several bodies")
    g.add_argument("--inertia-scale", dest="inertia_scales", type=_body_scale, action="append", default=[],
                   metavar="[BODY=]FACTOR", help="scale a body's inertia about its own centre of mass (BODY as above)")
    g.add_argument("--wing-scale", type=float, default=1.0, metavar="FACTOR",
                   help="scale both wings geometrically (span, chord, centroid; area by FACTOR^2) at fixed wing mass")
    g.add_argument("--frequency-scale", type=float, default=1.0, metavar="FACTOR",
                   help="the wings beat at FACTOR times the nominal frequency (the controller stays in step "
                        "with the wing beat; its slope bound stays nominal)")
    g.add_argument("--disturbance-set", default=None, metavar="FILE|NAME",
                   help="take the disturbance from this set (a shipped name: default, quick; or a JSON file) ...")
    g.add_argument("--condition", default=None, metavar="NAME", help="... its condition NAME (with --disturbance-set)")


def _single_flags_given(args: argparse.Namespace) -> bool:
    return (args.wind is not None or args.wind_speed is not None or args.wind_direction is not None or bool(args.gusts)
            or args.turbulence is not None or args.turbulence_band is not None or args.turbulence_sines is not None
            or args.turbulence_seed is not None or bool(args.mass_scales) or bool(args.inertia_scales)
            or args.wing_scale != 1.0 or args.frequency_scale != 1.0)


def disturbance_from_args(args: argparse.Namespace) -> Any:
    """The :class:`~fwuav_drake.disturbances.Disturbance` the flags describe (``ValueError`` naming
    the flag for a wrong combination or value)."""
    from fwuav_drake.disturbances import Disturbance, OneCosineGust, PlantPerturbation, SineTurbulence

    if args.disturbance_set is not None or args.condition is not None:
        if args.disturbance_set is None or args.condition is None:
            raise ValueError("--disturbance-set and --condition go together (a set and the name of one of its conditions)")
        if _single_flags_given(args):
            raise ValueError("--disturbance-set/--condition cannot be combined with the other disturbance flags")
        from learn.evaluation.disturbance_sets import load_disturbance_set

        conditions = {c.name: c for c in load_disturbance_set(args.disturbance_set)}
        if args.condition not in conditions:
            raise ValueError(f"--condition {args.condition!r} is not in {args.disturbance_set!r}; its conditions: "
                             f"{list(conditions)}")
        return conditions[args.condition].disturbance
    if args.wind is not None and (args.wind_speed is not None or args.wind_direction is not None):
        raise ValueError("give either --wind VX,VY,VZ or --wind-speed with --wind-direction, not both")
    if (args.wind_speed is None) != (args.wind_direction is None):
        raise ValueError("--wind-speed and --wind-direction go together")
    factors: dict[str, float] = {}
    for flag, kind, items in (("--mass-scale", "mass", args.mass_scales), ("--inertia-scale", "inertia", args.inertia_scales)):
        for body, k in items:
            for b in (("thorax", "abdomen", "wing") if body == "all" else (body,)):
                key = f"{b}_{kind}"
                if key in factors:
                    raise ValueError(f"{flag} sets the {b} {kind} twice")
                factors[key] = k
    try:
        parameters = PlantPerturbation(wing_size=args.wing_scale, frequency=args.frequency_scale, **factors)
    except ValueError as err:
        raise ValueError(f"plant parameters: {err}") from None
    gusts = tuple(OneCosineGust(start=g[0], duration=g[1], peak=g[2:]) for g in args.gusts)
    turbulence = None
    extras = {"--turbulence-band": args.turbulence_band, "--turbulence-sines": args.turbulence_sines,
              "--turbulence-seed": args.turbulence_seed}
    if args.turbulence is None:
        given = [k for k, v in extras.items() if v is not None]
        if given:
            raise ValueError(f"{', '.join(given)} need --turbulence RX,RY,RZ")
    else:
        kw: dict[str, Any] = {}
        if args.turbulence_band is not None:
            kw.update(f_min=args.turbulence_band[0], f_max=args.turbulence_band[1])
        if args.turbulence_sines is not None:
            kw["n_sines"] = args.turbulence_sines
        if args.turbulence_seed is not None:
            kw["seed"] = args.turbulence_seed
        turbulence = SineTurbulence(rms=args.turbulence, **kw)
    if args.wind_speed is not None:
        return Disturbance.steady_wind(args.wind_speed, args.wind_direction, gusts=gusts, turbulence=turbulence,
                                       parameters=parameters)
    return Disturbance(wind=args.wind or (0.0, 0.0, 0.0), gusts=gusts, turbulence=turbulence, parameters=parameters)
