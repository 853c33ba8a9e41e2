"""``fwuav orbit solve|pick|family|show|floquet``: find, pick, continue, plot and analyse periodic orbits."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fwuav_drake.fileio import strict_json
from fwuav_drake.validation import float_flag, int_flag, seed_flag, vector3_flag

POSITIVE = float_flag(minimum=0.0, min_exclusive=True)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("orbit", help="find, plot and analyse hover orbits",
                       description="Periodic hover orbits: solve with MathematicalProgram (SNOPT/IPOPT) or "
                                   "Gauss-Newton, plot one period, Floquet multipliers.")  # fmt: skip
    osub = p.add_subparsers(dest="orbit_command", metavar="ACTION")
    osub.required = True

    s = osub.add_parser("solve", help="solve for a periodic orbit and write an orbit file")
    s.add_argument("--variant", choices=("reference", "consistent"), default=None,
                   help="model variant (default: the initial orbit's)")
    s.add_argument("--init", default=None,
                   help="initial-guess orbit file (default: the shipped verbatim reference orbit "
                        "fwuav_drake/data/orbits/reference.json, the guess every shipped orbit was solved from)")
    s.add_argument("--out", required=True, help="orbit file to write (JSON); written only on success")
    s.add_argument("--solver", choices=("snopt", "ipopt", "newton"), default="snopt")
    s.add_argument("--formulation", choices=("single", "multiple"), default="multiple")
    s.add_argument("--nodes", type=int_flag(minimum=1), default=10, help="shooting nodes per period for --formulation multiple")
    s.add_argument("--objective", choices=("energy", "power", "none"), default=None,
                   help="energy: the reference's 1e3 int|dE/dt| + 1e4 int|E| (default for a hover); power: mean "
                        "aerodynamic power of the wings (default when --velocity or --wind is given)")  # fmt: skip
    s.add_argument("--velocity", type=vector3_flag(), default=None, metavar="VX,VY,VZ",
                   help="mean inertial velocity [m/s]: x(T) = x(0) + v T (default 0, a hover; e3 points down)")
    s.add_argument("--wind", type=vector3_flag(), default=None, metavar="WX,WY,WZ",
                   help="steady inertial wind [m/s] the orbit is periodic in (default still air)")
    s.add_argument("--steps-per-period", type=int_flag(minimum=1, maximum=100_000), default=100)
    s.add_argument("--tolerance", type=POSITIVE, default=1e-8, help="max |scaled residual| (default 1e-8)")
    s.add_argument("--max-iterations", type=int_flag(minimum=1), default=60, help="major iteration limit")
    s.add_argument("--optimality-tolerance", type=POSITIVE, default=1e-3)
    s.add_argument("--feasibility-tolerance", type=POSITIVE, default=1e-5,
                   help="SNOPT 'Major feasibility tolerance' / IPOPT constr_viol_tol (default 1e-5, above the map's noise)")
    s.add_argument("--stall-window", type=int_flag(minimum=0), default=20,
                   help="stall rule: evaluations without near-feasible improvement before stopping (0: off; default 20)")
    s.add_argument("--stall-tolerance", type=POSITIVE, default=1e-4, help="stall rule's relative improvement (default 1e-4)")
    s.add_argument("--no-warm-start", action="store_true", help="skip the Gauss-Newton warm start")
    s.add_argument("--no-polish", action="store_true", help="skip the Gauss-Newton polish after the optimiser")
    s.add_argument("--perturb", type=float_flag(minimum=0.0, maximum=1.0), default=0.0,
                   help="move every free variable of the guess by this fraction of its range (random sign)")
    s.add_argument("--seed", type=seed_flag(), default=0, help="seed of --perturb")
    s.add_argument("--solver-option", action="append", default=[], metavar="NAME=VALUE",
                   help="extra solver option by the solver's own name, e.g. 'Major feasibility tolerance=1e-10'")
    s.add_argument("--floquet", action="store_true", help="also compute and store the Floquet multipliers")
    s.add_argument("-v", "--verbose", type=int_flag(minimum=0, maximum=2), default=1, help="0 silent, 1 progress lines, 2 solver output")
    s.set_defaults(func=run_solve)

    sh = osub.add_parser("show", help="plot the wing angles and body motion over one period (PNG)")
    sh.add_argument("path", help="orbit file")
    sh.add_argument("--out", default=None, help="PNG path (default: next to the orbit file)")
    sh.set_defaults(func=run_show)

    pk = osub.add_parser("pick", help="write the shipped orbit flying at a velocity in a wind (shipped families)")
    pk.add_argument("name", help="shipped orbit or variant: consistent, reference (= reference-cg4), reference-cg4")
    pk.add_argument("--velocity", type=vector3_flag(), required=True, metavar="VX,VY,VZ", help="mean inertial velocity [m/s]")
    pk.add_argument("--wind", type=vector3_flag(), default=None, metavar="WX,WY,WZ", help="steady wind [m/s] (default 0)")
    pk.add_argument("--out", required=True, help="orbit file to write (JSON)")
    pk.set_defaults(func=run_pick)

    fa = osub.add_parser("family", help="continue an orbit in speed and write a family file (docs/orbits.md)")
    fa.add_argument("name", help="shipped orbit or variant to start from (its hover orbit)")
    fa.add_argument("--direction", choices=("forward", "climb", "descent"), required=True)
    how = fa.add_mutually_exclusive_group(required=True)
    how.add_argument("--max-speed", type=float_flag(minimum=0.0, maximum=5.0, min_exclusive=True),
                     help="last speed [m/s]; members every 0.1 m/s (and smaller steps where needed)")
    how.add_argument("--insert", type=float_flag(minimum=0.0, maximum=5.0, min_exclusive=True), metavar="SPEED",
                     help="add one member at SPEED [m/s] to the shipped family, continued from the members below "
                          "it; every other member kept as it is")
    fa.add_argument("--out", required=True, help="family file to write (JSON)")
    fa.set_defaults(func=run_family)

    fl = osub.add_parser("floquet", help="Floquet multipliers of the one-period map")
    fl.add_argument("path", help="orbit file, or an orbit family file (every member's multipliers re-recorded)")
    fl.add_argument("--steps-per-period", type=int_flag(minimum=1, maximum=100_000), default=100)
    fl.add_argument("--write", action="store_true", help="store the multipliers in the orbit (or family) file")
    fl.set_defaults(func=run_floquet)


def _parse_value(text: str):
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def run_solve(args: argparse.Namespace) -> int:
    import numpy as np

    from expert.orbit_bounds import default_bounds
    from expert.orbit_finder import OrbitSolveError, OrbitSolveOptions, solve_orbit
    from expert.orbit_variables import VARIABLE_NAMES, variables_from_orbit

    from fwuav_drake.orbit import load_orbit, save_orbit, shipped_orbit

    if args.formulation == "multiple" and args.steps_per_period % args.nodes:
        raise ValueError(f"--nodes {args.nodes} must divide --steps-per-period {args.steps_per_period}")
    init = load_orbit(args.init) if args.init else shipped_orbit("reference-verbatim")
    extra = {}
    for item in args.solver_option:
        if "=" not in item:
            raise ValueError(f"--solver-option needs NAME=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        extra[k.strip()] = _parse_value(v.strip())
    moving = args.velocity is not None or args.wind is not None
    objective = args.objective or ("power" if moving else "energy")
    opts = OrbitSolveOptions(solver=args.solver, formulation=args.formulation, nodes=args.nodes,
                             objective=objective, steps_per_period=args.steps_per_period,
                             tolerance=args.tolerance, max_iterations=args.max_iterations,
                             optimality_tolerance=args.optimality_tolerance,
                             feasibility_tolerance=args.feasibility_tolerance,
                             stall_window=args.stall_window or None, stall_tolerance=args.stall_tolerance,
                             warm_start=not args.no_warm_start,
                             polish=not args.no_polish, solver_options=extra, verbose=args.verbose)  # fmt: skip
    guess = None
    if args.perturb > 0:
        from expert.orbit_bounds import perturbed_guess

        guess = perturbed_guess(variables_from_orbit(init.kinematics, init.X0), args.perturb,
                                np.random.default_rng(args.seed), *default_bounds())  # fmt: skip
    try:
        sol = solve_orbit(init, variant=args.variant, options=opts, guess=guess, velocity=args.velocity,
                          wind=args.wind)
    except OrbitSolveError as err:
        s = err.solution
        print(strict_json({"success": False, "status": s.status, "violated": s.violated,
                          "max_scaled_residual": float(np.max(np.abs(s.residual_scaled))),
                          "out": None}), flush=True)  # fmt: skip
        print(f"fwuav orbit solve: error: {err}", file=sys.stderr)
        return 3
    orbit = _with_info(sol.orbit, command="fwuav " + " ".join(sys.argv[1:]))
    if args.floquet:
        from expert.floquet import floquet_analysis

        orbit = _with_info(orbit, floquet=floquet_analysis(orbit).to_dict())
    out = save_orbit(orbit, args.out)
    z0 = variables_from_orbit(init.kinematics, init.X0)
    print(strict_json({"success": True, "out": str(out), "variant": sol.variant, "status": sol.status,
                      "objective": sol.objective, "wall_s": round(sol.wall_s, 2), "iterations": sol.iterations,
                      "max_scaled_residual": float(np.max(np.abs(sol.residual_scaled))),
                      "residuals": {k: v for k, v in sol.residuals.items() if k != "error_coordinates"},
                      "change_from_init": dict(zip(VARIABLE_NAMES, (sol.z - z0).tolist()))}))  # fmt: skip
    return 0


def _with_info(orbit, **info):
    from fwuav_drake.orbit import HoverOrbit

    merged = dict(orbit.info)
    merged.update(info)
    return HoverOrbit(variant=orbit.variant, kinematics=orbit.kinematics, X0=orbit.X0, morphology=orbit.morphology,
                      abdomen=orbit.abdomen, scales=orbit.scales, steps_per_period=orbit.steps_per_period,
                      info=merged, velocity=orbit.velocity, wind=orbit.wind)  # fmt: skip


def run_pick(args: argparse.Namespace) -> int:
    from fwuav_drake.orbit import save_orbit, shipped_orbit

    orbit = shipped_orbit(args.name, velocity=args.velocity, wind=args.wind)
    out = save_orbit(orbit, args.out)
    print(strict_json({"out": str(out), "variant": orbit.variant, "velocity": orbit.velocity.tolist(),
                       "wind": orbit.wind.tolist(), "frequency_hz": orbit.frequency,
                       "family": orbit.info.get("family"), "heading_deg": orbit.info.get("heading_deg", 0.0)}))
    return 0


def run_family(args: argparse.Namespace) -> int:
    import json

    import numpy as np

    from expert.orbit_continuation import continue_family, family_content

    from fwuav_drake.fileio import atomic_write_text
    from fwuav_drake.orbit import shipped_orbit, start_orbit_name
    from fwuav_drake.orbit_families import FAMILY_DIRECTIONS

    start = start_orbit_name(args.name)
    if args.insert is not None:
        return _run_family_insert(args, start)
    speeds = np.round(np.arange(0.0, args.max_speed + 1e-9, 0.1), 10)
    if speeds[-1] < args.max_speed - 1e-9:
        speeds = np.append(speeds, args.max_speed)
    family = continue_family(shipped_orbit(start), FAMILY_DIRECTIONS[args.direction], speeds,
                             log=lambda s: print(s, file=sys.stderr, flush=True))
    content = family_content(family, f"{start}_{args.direction}")
    out = atomic_write_text(args.out, json.dumps(content, indent=0))
    print(strict_json({"out": str(out), "members": len(content["members"]),
                       "speeds": [m["record"]["speed_m_s"] for m in content["members"]],
                       "end": content["end"] and content["end"]["summary"]}))
    return 0


def _run_family_insert(args: argparse.Namespace, start: str) -> int:
    """``fwuav orbit family NAME --direction D --insert SPEED --out FILE``: the shipped family with one
    member more (:func:`expert.orbit_continuation.family_with_member`)."""
    import json

    from expert.orbit_continuation import family_with_member

    from fwuav_drake.fileio import atomic_write_text
    from fwuav_drake.orbit_families import family_path, load_family

    content = family_with_member(load_family(family_path(start, args.direction)), args.insert,
                                 say=lambda s: print(s, file=sys.stderr, flush=True))
    out = atomic_write_text(args.out, json.dumps(content, indent=0))
    print(strict_json({"out": str(out), "members": len(content["members"]),
                       "speeds": [m["record"]["speed_m_s"] for m in content["members"]]}))
    return 0


def run_show(args: argparse.Namespace) -> int:
    from expert.orbit_plot import plot_orbit

    from fwuav_drake.orbit import load_orbit

    orbit = load_orbit(args.path)
    out = Path(args.out) if args.out else Path(args.path).with_suffix(".png")
    plot_orbit(orbit, out)
    print(strict_json({"png": str(out), "variant": orbit.variant, "frequency_hz": orbit.frequency}))
    return 0


def run_floquet(args: argparse.Namespace) -> int:
    from expert.floquet import floquet_analysis

    from fwuav_drake.fileio import read_json_file
    from fwuav_drake.orbit import load_orbit, save_orbit
    from fwuav_drake.orbit_families import FAMILY_FORMAT

    content = read_json_file(Path(args.path), "orbit or orbit family file")
    if isinstance(content, dict) and content.get("format") == FAMILY_FORMAT:
        return _run_family_floquet(args)
    orbit = load_orbit(args.path)
    res = floquet_analysis(orbit, steps_per_period=args.steps_per_period)
    d = res.to_dict()
    if args.write:
        save_orbit(_with_info(orbit, floquet=d), args.path)
    print(strict_json(d))
    return 0


def _run_family_floquet(args: argparse.Namespace) -> int:
    """``fwuav orbit floquet FAMILY.json [--write]``: every member's Floquet record recomputed (the
    family command's own record), the orbits untouched, the hashes renewed."""
    import json

    from expert.orbit_continuation import family_with_floquet

    from fwuav_drake.fileio import atomic_write_text
    from fwuav_drake.orbit_families import load_family

    if args.steps_per_period != 100:
        raise ValueError("a family file records the multipliers at 100 steps per period (--steps-per-period 100)")
    content = family_with_floquet(load_family(args.path), say=lambda s: print(s, file=sys.stderr, flush=True))
    if args.write:
        atomic_write_text(args.path, json.dumps(content, indent=0))
    print(strict_json({"path": str(args.path), "written": bool(args.write),
                       "spectral_radius": [m["record"]["floquet"]["spectral_radius"] for m in content["members"]]}))
    return 0
