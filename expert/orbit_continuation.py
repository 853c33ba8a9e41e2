"""Families of orbits by continuation in the mean velocity: each orbit starts from its neighbour.

One member is one damped Gauss-Newton solve (:func:`expert.orbit_newton.newton_solve`, single
shooting, the finder's box and linear inequalities) of the orbit problem at the member's velocity
(:class:`expert.orbit_problem.OrbitProblem` ``velocity=``), started from the secant predictor
through the two members before it (the neighbour itself for the first step). A step that does not
converge is halved, down to ``min_step``; at the smallest steps Newton is tried again on 10-node
multiple shooting (its central differences cross fewer jumps of the map per segment), then with
all 20 variables free; the family ends where even that fails. Its end record names what binds there (the variables at a bound and the active linear
inequalities, at the last member and at the failed attempt) and re-tries the failed speed with
those bounds widened, to say whether the bounds or the model end the family.

A member is the periodic orbit nearest its neighbour (minimum-norm Newton steps in the variables
scaled by their natural sizes), not the energy- or power-optimal one at that speed.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from fwuav_drake.orbit import HoverOrbit
from fwuav_drake.validation import three_numbers

from .orbit_bounds import AMPLITUDE_LIMITS_DEG, default_bounds, linear_inequalities
from .orbit_newton import NEWTON_FREE_VARIABLES, NewtonResult, newton_solve
from .orbit_problem import OrbitProblem
from .orbit_variables import VARIABLE_NAMES, initial_state_from_variables, kinematics_from_variables
from .orbit_variables import variables_from_orbit

__all__ = ["FamilyMember", "FamilyEnd", "OrbitFamily", "solve_member", "continue_family", "member_record",
           "secant_guess", "family_content", "family_with_member", "solve_step",
           "CONTINUATION_TOLERANCE"]

#: Newton's target on the max |scaled residual| of a member: far below the 1e-9 weighted closure
#: every shipped member must meet.
CONTINUATION_TOLERANCE = 1e-11


@dataclass
class FamilyMember:
    """One converged orbit of a family and how it was found."""

    orbit: HoverOrbit
    speed: float
    newton: NewtonResult
    cpu_s: float
    at_bounds: list[str]
    active_inequalities: list[str]


@dataclass
class FamilyEnd:
    """Why a family stopped before its last requested speed (``None`` fields when it did not)."""

    speed_failed: float
    residual: float
    at_bounds_last: list[str]
    at_bounds_failed: list[str]
    inequalities_failed: list[str]
    widened: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"speed_failed_m_s": self.speed_failed, "max_scaled_residual": self.residual,
                "at_bounds_last_member": self.at_bounds_last, "at_bounds_failed_attempt": self.at_bounds_failed,
                "active_inequalities_failed_attempt": self.inequalities_failed, "widened_bounds": self.widened}


@dataclass
class OrbitFamily:
    """Members in order of speed along ``direction`` and, if it ended early, its end record."""

    variant: str
    direction: np.ndarray
    members: list[FamilyMember]
    end: FamilyEnd | None
    requested: float = 0.0


def _binding(z: np.ndarray, lower: np.ndarray, upper: np.ndarray, b: np.ndarray) -> tuple[list[str], list[str]]:
    at = [VARIABLE_NAMES[i] + ("=lower" if z[i] <= lower[i] + 1e-9 else "=upper")
          for i in range(20) if z[i] <= lower[i] + 1e-9 or z[i] >= upper[i] - 1e-9]
    A, _, names = linear_inequalities()
    act = [names[i] for i in np.flatnonzero(A @ z - b > -1e-9)]
    return at, act


def solve_member(start: HoverOrbit, z_guess: np.ndarray, velocity: Any, *, wind: Any = None,
                 bounds: tuple[np.ndarray, np.ndarray] | None = None, inequality_b: np.ndarray | None = None,
                 tol: float = CONTINUATION_TOLERANCE, max_iterations: int = 30,
                 free: Sequence[str] | None = NEWTON_FREE_VARIABLES, nodes: int = 1,
                 log: Callable[[str], None] | None = None) -> tuple[NewtonResult, OrbitProblem]:
    """Newton on the orbit problem of ``start``'s variant/morphology at ``velocity`` (and ``wind``)
    from the 20 variables ``z_guess`` (``nodes`` shooting nodes; the result's ``x[:20]`` are the
    orbit variables); ``bounds`` default to the finder's box, ``inequality_b`` to the finder's limits."""
    problem = OrbitProblem(variant=start.variant, abdomen=start.abdomen, morphology=start.morphology, nodes=nodes,
                           objective="none", psi_N=float(start.kinematics.psi_N), velocity=velocity, wind=wind)
    lower, upper = default_bounds() if bounds is None else bounds
    A, b, _ = linear_inequalities()
    b = b if inequality_b is None else inequality_b
    for held in problem.fixed_variables():
        i = VARIABLE_NAMES.index(held)
        lower, upper = lower.copy(), upper.copy()
        lower[i] = upper[i] = z_guess[i]
    guess = problem.initial_guess(np.clip(z_guess, lower, upper))
    lo, up = problem.bounds()
    lo[:20], up[:20] = lower, upper
    res = newton_solve(problem, guess, lower=lo, upper=up, free=free, tol=tol, max_iterations=max_iterations,
                       inequalities=(A, b), log=log)
    if nodes > 1:  # the member is its orbit variables: judged by their single-shooting closure
        single = OrbitProblem(variant=start.variant, abdomen=start.abdomen, morphology=start.morphology, nodes=1,
                              objective="none", psi_N=float(start.kinematics.psi_N), velocity=velocity, wind=wind)
        r = float(np.max(np.abs(single.evaluate(res.x[:20], derivatives=False).residual)))
        res.x, res.converged = res.x[:20].copy(), bool(res.converged and r <= 100 * tol)
        res.history.append(r)
        res.message += f"; {nodes} nodes, single-shooting max|r| {r:.1e}"
    return res, problem


def solve_step(start: HoverOrbit, guess: np.ndarray, velocity: Any, *, wind: Any = None,
               fallbacks: bool = True) -> NewtonResult:
    """One member from its predicted variables ``guess``: single-shooting Newton, then (with
    ``fallbacks``, the continuation's last resorts at its smallest steps) 10-node multiple shooting,
    then all 20 variables free."""
    res, _ = solve_member(start, guess, velocity, wind=wind)
    if not res.converged and fallbacks:
        res, _ = solve_member(start, guess, velocity, wind=wind, nodes=10)
        if not res.converged:
            res, _ = solve_member(start, guess, velocity, wind=wind, free=None)
    return res


def _orbit_from(start: HoverOrbit, z: np.ndarray, velocity: np.ndarray, wind: np.ndarray,
                info: dict[str, Any]) -> HoverOrbit:
    return HoverOrbit(variant=start.variant, kinematics=kinematics_from_variables(z, float(start.kinematics.psi_N)),
                      X0=initial_state_from_variables(z), morphology=start.morphology, abdomen=start.abdomen,
                      steps_per_period=start.steps_per_period, info=info, velocity=velocity, wind=wind)


def secant_guess(previous: Sequence[tuple[float, np.ndarray]], speed: float) -> np.ndarray:
    """The predictor of the member at ``speed`` from the ``(speed, z)`` of the members before it: the
    line through the last two (the last one alone when it is the only one)."""
    s1, z1 = previous[-1]
    if len(previous) == 1:
        return np.array(z1, dtype=float)
    s0, z0 = previous[-2]
    return z1 + (z1 - z0) * (speed - s1) / (s1 - s0)


def continue_family(start: HoverOrbit, direction: Any, speeds: Sequence[float], *, wind: Any = None,
                    origin: Any = None, max_step: float = 0.1, min_step: float = 0.0125, widen_fraction: float = 0.25,
                    log: Callable[[str], None] | None = None) -> OrbitFamily:
    """Continue ``start`` (an orbit at speed ``speeds[0]`` along ``direction``) through ``speeds``.

    Args:
        start: the first member (e.g. the shipped hover orbit, speed 0).
        direction: unit 3-vector of the mean velocity (e.g. ``(1, 0, 0)`` forward, ``(0, 0, -1)``
            climb: the inertial z axis points down).
        speeds: increasing speeds [m/s] to reach, ``speeds[0]`` the start's; consecutive ones more than
            ``max_step`` apart are bridged by intermediate members (kept in the family).
        wind: steady wind of every member (default still air).
        origin: the velocity at speed 0 [m/s] (default 0): member velocities are ``origin + s direction``.
        min_step: the smallest step tried before the family is declared ended.
        widen_fraction: at the end, the bounds active there are widened by this fraction of their
            range (an active amplitude inequality by ``widen_fraction`` of its limit) and the failed
            speed tried once more.
    """
    d = three_numbers(direction, "family direction")
    if not np.isclose(np.linalg.norm(d), 1.0):
        raise ValueError(f"family direction must be a unit vector, got {d.tolist()}")
    w = three_numbers(wind, "wind")
    o = three_numbers(origin, "family origin velocity")
    say = log or (lambda s: None)
    lower, upper = default_bounds()
    _, b, _ = linear_inequalities()
    z = variables_from_orbit(start.kinematics, start.X0)
    members = [FamilyMember(orbit=start, speed=float(speeds[0]), newton=None, cpu_s=0.0,  # type: ignore[arg-type]
                            at_bounds=_binding(z, lower, upper, b)[0], active_inequalities=_binding(z, lower, upper, b)[1])]
    zs, s_now, end = [(float(speeds[0]), z)], float(speeds[0]), None
    for target in speeds[1:]:
        step = min(max_step, target - s_now)
        while s_now < target - 1e-12:
            s_try = min(s_now + step, target)
            guess = secant_guess(zs, s_try)
            s1 = zs[-1][0]
            t0 = time.process_time()
            res = solve_step(start, guess, o + s_try * d, wind=w, fallbacks=s_try - s_now <= 2 * min_step + 1e-12)
            cpu = time.process_time() - t0
            if not res.converged:
                at_f, ineq_f = _binding(res.x, lower, upper, b)
                say(f"speed {s_try:.4f}: {res.message} ({cpu:.1f} s CPU); bounds {at_f}, inequalities {ineq_f}")
                if (s_try - s_now) / 2 >= min_step - 1e-12:
                    step = (s_try - s_now) / 2
                    continue
                end = FamilyEnd(speed_failed=s_try, residual=float(res.history[-1]), at_bounds_last=members[-1].at_bounds,
                                at_bounds_failed=at_f, inequalities_failed=ineq_f)
                end.widened = _widened_retry(start, guess, o + s_try * d, w, res, widen_fraction, say)
                return OrbitFamily(variant=start.variant, direction=d, members=members, end=end, requested=float(speeds[-1]))
            at, ineq = _binding(res.x, lower, upper, b)
            orbit = _orbit_from(start, res.x, o + s_try * d, w, {"provenance": (
                f"continuation from the {start.variant} orbit at {s1:.4f} m/s along {d.tolist()} (expert.orbit_continuation)")})
            members.append(FamilyMember(orbit=orbit, speed=s_try, newton=res, cpu_s=cpu, at_bounds=at,
                                        active_inequalities=ineq))
            say(f"speed {s_try:.4f}: converged in {res.iterations} iterations, max|r| {res.history[-1]:.1e}, "
                f"{cpu:.2f} s CPU; f {res.x[17]:.3f} Hz; at bounds {at}; inequalities {ineq}")
            zs.append((s_try, res.x))
            s_now = s_try
            step = min(max_step, 2 * step)
    return OrbitFamily(variant=start.variant, direction=d, members=members, end=end, requested=float(speeds[-1]))


def _widened_retry(start: HoverOrbit, guess: np.ndarray, velocity: np.ndarray, wind: np.ndarray, failed: NewtonResult,
                   fraction: float, say: Callable[[str], None]) -> dict[str, Any]:
    """Try the failed speed again with the bounds and inequalities active at the failed attempt widened."""
    lower, upper = default_bounds()
    A, b, names = linear_inequalities()
    at, ineq = _binding(failed.x, lower, upper, b)
    lo, up, bw = lower.copy(), upper.copy(), b.copy()
    for item in at:
        name, side = item.split("=")
        i = VARIABLE_NAMES.index(name)
        span = fraction * (upper[i] - lower[i])
        if side == "lower":
            lo[i] -= span
        else:
            up[i] += span
    for item in ineq:
        bw[names.index(item)] *= 1.0 + fraction
    if not at and not ineq:
        return {"widened": [], "converged": None,
                "note": "nothing was at a bound or limit at the failed attempt: widening has nothing to move"}
    res, _ = solve_member(start, guess, velocity, wind=wind, bounds=(lo, up), inequality_b=bw)
    out = {"widened": at + ineq, "fraction_of_range": fraction, "converged": bool(res.converged),
           "max_scaled_residual": float(res.history[-1])}
    say(f"widened {at + ineq} by {fraction:g}: {res.message}")
    return out


def member_record(member: FamilyMember) -> dict[str, Any]:
    """What a family file keeps of a member beside its orbit: closure, Floquet multipliers, mean
    aerodynamic power, body pitch, the solve's CPU time and what binds."""
    orbit = member.orbit
    fl = floquet_record(orbit)
    z = variables_from_orbit(orbit.kinematics, orbit.X0)
    power = OrbitProblem(variant=orbit.variant, abdomen=orbit.abdomen, morphology=orbit.morphology, nodes=1,
                         objective="power", psi_N=float(orbit.kinematics.psi_N), velocity=orbit.velocity,
                         wind=orbit.wind).evaluate(z, derivatives=False)
    return {
        "speed_m_s": member.speed,
        "closure_weighted": orbit.closure(100),
        "max_scaled_residual": float(np.max(np.abs(power.residual))),
        "mean_aerodynamic_power_W": float(power.objective),
        "body_pitch_deg": float(np.degrees(z[VARIABLE_NAMES.index("theta_B0")])),
        "floquet": fl,
        "cpu_s": round(member.cpu_s, 3),
        "newton_iterations": None if member.newton is None else member.newton.iterations,
        "at_bounds": member.at_bounds,
        "active_inequalities": member.active_inequalities,
        "amplitude_limits_deg": {f"|{o}| + {a}": lim for a, o, lim in AMPLITUDE_LIMITS_DEG},
    }


def floquet_record(orbit: HoverOrbit) -> dict[str, Any]:
    """What a family file keeps of an orbit's Floquet analysis (:mod:`expert.floquet`, no matrix)."""
    from .floquet import floquet_analysis

    fl = floquet_analysis(orbit).to_dict()
    fl.pop("monodromy")
    return fl


def family_with_floquet(data: dict[str, Any], say: Callable[[str], None] = lambda s: None) -> dict[str, Any]:
    """A (hash-checked) family file's content with every member's ``record["floquet"]`` recomputed by
    :func:`floquet_record`; the orbits and every other record entry untouched, the hashes renewed."""
    from fwuav_drake.orbit import orbit_from_dict
    from fwuav_drake.orbit_families import content_hash

    members = []
    for i, m in enumerate(data["members"]):
        record = dict(m["record"])
        record["floquet"] = floquet_record(orbit_from_dict(m["orbit"], f"member {i}"))
        say(f"member {i} ({record['speed_m_s']:g} m/s): spectral radius {m['record']['floquet']['spectral_radius']:.6g} "
            f"-> {record['floquet']['spectral_radius']:.6g}")
        entry = {"orbit": m["orbit"], "record": record}
        entry["sha256"] = content_hash(entry)
        members.append(entry)
    return _with_members(data, members)


def family_with_member(data: dict[str, Any], speed: float, *, min_step: float = 0.0125,
                       say: Callable[[str], None] = lambda s: None) -> dict[str, Any]:
    """A (hash-checked) family file's content with a member at ``speed`` [m/s] inserted between two
    members, continued as the family was: the secant predictor through the two members below it,
    :func:`solve_step` (its fallbacks only for a step of at most ``2 min_step``, as in
    :func:`continue_family`), the record of :func:`member_record`. Every other member and the end
    record are kept as they are; the file's hash is renewed. ``ValueError`` (one line) for a speed
    outside the family, already a member's, or a member that does not converge or close to 1e-9."""
    from fwuav_drake.orbit import orbit_from_dict
    from fwuav_drake.orbit_families import SPEED_TOLERANCE, content_hash

    speed = float(speed)
    speeds = [m["record"]["speed_m_s"] for m in data["members"]]
    if not (np.isfinite(speed) and speeds[0] < speed < speeds[-1]):
        raise ValueError(f"speed {speed:g} m/s is not between the family's first and last members "
                         f"({speeds[0]:g}, {speeds[-1]:g} m/s): a member is inserted, not appended")
    if np.min(np.abs(np.subtract(speeds, speed))) <= SPEED_TOLERANCE:
        raise ValueError(f"speed {speed:g} m/s is already a member of the family")
    k = int(np.searchsorted(speeds, speed))
    below = [(speeds[i], orbit_from_dict(data["members"][i]["orbit"], f"member {i}")) for i in range(max(0, k - 2), k)]
    neighbour = below[-1][1]
    d, w = three_numbers(data["direction"], "family direction"), three_numbers(data["wind"], "family wind")
    guess = secant_guess([(s, variables_from_orbit(o.kinematics, o.X0)) for s, o in below], speed)
    t0 = time.process_time()
    res = solve_step(neighbour, guess, speed * d, wind=w, fallbacks=speed - below[-1][0] <= 2 * min_step + 1e-12)
    cpu = time.process_time() - t0
    if not res.converged:
        raise ValueError(f"the member at {speed:g} m/s did not converge from its neighbour at {below[-1][0]:g} m/s: "
                         f"{res.message}")
    lower, upper = default_bounds()
    _, b, _ = linear_inequalities()
    at, ineq = _binding(res.x, lower, upper, b)
    orbit = _orbit_from(neighbour, res.x, speed * d, w, {"provenance": (
        f"continuation from the {neighbour.variant} orbit at {below[-1][0]:.4f} m/s along {d.tolist()} "
        "(expert.orbit_continuation; inserted between members)")})
    entry = {"orbit": orbit.to_dict(), "record": member_record(FamilyMember(
        orbit=orbit, speed=speed, newton=res, cpu_s=cpu, at_bounds=at, active_inequalities=ineq))}
    if not entry["record"]["closure_weighted"] <= 1e-9:
        raise ValueError(f"the member at {speed:g} m/s closes only to {entry['record']['closure_weighted']:.1e} "
                         "(weighted, 100 CG4 steps): above 1e-9")
    entry["sha256"] = content_hash(entry)
    say(f"speed {speed:.4f}: converged in {res.iterations} iterations, max|r| {res.history[-1]:.1e}, {cpu:.2f} s CPU; "
        f"closure {entry['record']['closure_weighted']:.1e}; at bounds {at}; inequalities {ineq}")
    return _with_members(data, [*data["members"][:k], entry, *data["members"][k:]])


def _with_members(data: dict[str, Any], members: list[dict[str, Any]]) -> dict[str, Any]:
    """A family file's content with ``members`` in place of its own, the file's hash renewed."""
    from fwuav_drake.orbit_families import content_hash

    body = {k: (members if k == "members" else v) for k, v in data.items() if k != "sha256"}
    body["sha256"] = content_hash(body)
    return body


def family_content(family: OrbitFamily, name: str) -> dict[str, Any]:
    """The family file's content (:mod:`fwuav_drake.orbit_families`), hashes included."""
    from fwuav_drake.orbit_families import FAMILY_FORMAT, content_hash

    members = []
    for m in family.members:
        entry = {"orbit": m.orbit.to_dict(), "record": member_record(m)}
        entry["sha256"] = content_hash(entry)
        members.append(entry)
    end = None
    if family.end is not None:
        end = family.end.to_dict()
        end["summary"] = end_summary(end, members[-1]["record"])
    body = {"format": FAMILY_FORMAT, "format_version": 1, "name": name, "variant": family.variant,
            "direction": family.direction.tolist(), "wind": [0.0, 0.0, 0.0],
            "method": "continuation by damped Gauss-Newton (expert.orbit_continuation), secant predictor, steps <= 0.1 m/s",
            "members": members, "end": end}
    body["sha256"] = content_hash(body)
    return body


def end_summary(end: dict[str, Any], last: dict[str, Any]) -> str:
    """One sentence on where and why a family ends: the last member and what binds there, the failed
    speed, and whether widening the bounds active there moved the end."""
    binds = last["at_bounds"] + last["active_inequalities"]
    wid = end["widened_bounds"]
    if wid.get("converged") is None:
        moved = "nothing was at a bound at the failed attempt (not a bound: the solver or the model)"
    else:
        moved = (f"with the bounds active at the failed attempt ({', '.join(wid['widened'])}) widened by "
                 f"{wid['fraction_of_range']:g} of their range (limits by {wid['fraction_of_range']:g} of themselves) "
                 f"it {'converges: the bounds end the family' if wid['converged'] else 'still fails'}")
    return (f"last member {last['speed_m_s']:.4g} m/s, at {', '.join(binds) if binds else 'no bound'}; Newton fails at "
            f"{end['speed_failed_m_s']:.4g} m/s (max |scaled residual| {end['max_scaled_residual']:.1e}); {moved}")
