"""The committed envelope policies (conditioned BC and DAgger) in wind, a gust and a command step, flown
with the offset-free expert's estimator and orbit schedule (learn/scheduled_policy.py), beside the
offset-free expert's rows (docs/data/offset_free_wind/present.json; docs/evaluation.md).

Each row: one policy, one scenario (the expert table's, ``examples/offset_free_wind_table.py``), one
schedule mode, from the first ``--ics`` kept conditions of the consistent variant's evaluation set
for ``--periods`` periods (:func:`learn.scheduled_policy.run_scheduled_policy`, divergence above the
evaluation's threshold). Results go to ``--out`` (JSON) after every run and are reused when the
script is started again under the same settings and checkpoints (resumable). ``--table`` prints the
Markdown table of a results file with the expert's rows beside; "diverged" is the evaluation's rule
(a non-finite state or a weighted error above 1e3), "held" counts the runs that end within 10 mm of
their place (a run can be lost, a metre away, without passing the threshold in 20 periods).

    nice python examples/conditioned_policy_wind_table.py --out runs.json [--ics 5 --periods 20]
    python examples/conditioned_policy_wind_table.py --out runs.json --table
"""
from __future__ import annotations

import argparse
import hashlib
import runpy
import sys
import time
from pathlib import Path

import numpy as np

from expert.orbit_schedule import NewtonSchedule
from fwuav_drake.fileio import atomic_write_json, read_json_file
from fwuav_drake.orbit import default_orbit, shipped_orbit
from fwuav_drake.periodic_orbit import orbit_heading
from learn.checkpoints import load_policy
from learn.evaluation.closed_loop import DEFAULT_DIVERGENCE_THRESHOLD
from learn.evaluation.initial_conditions import evaluation_initial_conditions
from learn.scheduled_policy import policy_offset_free_config, run_scheduled_policy

ROOT = Path(__file__).resolve().parents[1]
EXPERT_TABLE = ROOT / "examples" / "offset_free_wind_table.py"
EXPERT_RUNS = ROOT / "docs" / "data" / "offset_free_wind" / "present.json"
POLICIES = {"dagger": ROOT / "data/policies/consistent/envelope/train-dagger/policy.pt",
            "bc": ROOT / "data/policies/consistent/envelope/train-bc/policy.pt"}
#: Schedule modes: the orbit turned into the air by at most 15 deg per period, or the heading kept;
#: "converged start" (steady winds only): turning as the first, but started as the told-the-wind binding
#: is, with the estimate at the plant's wind, on the heading into the air and from the first kept
#: conditions of the wind orbit's own evaluation set.
MODES = {"turn 15 deg/period": dict(max_turn_deg=15.0), "heading kept": dict(max_turn_deg=0.0),
         "converged start": dict(max_turn_deg=15.0)}
CONVERGED = "converged start"
SPEEDS = (0.1, 0.2, 0.3, 0.5)
VARIANT = "consistent"


def scenarios(periods: int, T: float) -> list[tuple[str, object, np.ndarray]]:
    """The expert table's scenarios at ``SPEEDS``, the gust and the command step (one home of them)."""
    every = runpy.run_path(str(EXPERT_TABLE))["scenarios"](VARIANT, periods, T)
    keep = [f"wind {s:g} m/s" for s in SPEEDS]
    return [s for s in every if any(s[0].startswith(k + " ") for k in keep) or not s[0].startswith("wind")]


def settings_record() -> dict:
    return {"modes": {m: repr(policy_offset_free_config(**kw)) for m, kw in MODES.items()},
            "policies": {n: hashlib.sha256(p.read_bytes()).hexdigest() for n, p in POLICIES.items()}}


def run_rows(out: Path, n_ics: int, periods: int) -> None:
    results = read_json_file(out, "results") if out.exists() else {"settings": settings_record(), "runs": {}}
    if results.get("settings") != settings_record():
        raise ValueError(f"results file {out} was made with other settings or checkpoints; give a new --out")
    orbit = default_orbit(VARIANT)
    ics = evaluation_initial_conditions(orbit).kept_only().X0[:n_ics]
    newton = NewtonSchedule(VARIANT, forward_only=True)  # orbits solved once, shared by the runs
    for name, path in POLICIES.items():
        policy = load_policy(path)
        for scenario, dist, cmd in scenarios(periods, orbit.period):
            for mode, kw in MODES.items():
                start = dict(initial_estimate=None, initial_heading=0.0)
                starts = ics
                if mode == CONVERGED:
                    if dist.time_varying or not np.any(np.asarray(dist.wind) != 0) or np.any(cmd != 0):
                        continue
                    held = shipped_orbit(VARIANT, velocity=(0, 0, 0), wind=tuple(dist.wind))
                    start = dict(initial_estimate=np.asarray(dist.wind, float), initial_heading=orbit_heading(held))
                    starts = evaluation_initial_conditions(held).kept_only().X0[:n_ics]
                for i, x0 in enumerate(starts):
                    key = f"{name}|{scenario}|{mode}|{i}|{periods}"
                    if key in results["runs"]:
                        continue
                    tic = time.time()
                    run = run_scheduled_policy(policy, x0, cmd, start=VARIANT, disturbance=dist, newton=newton,
                                               offset_free=policy_offset_free_config(**kw),
                                               divergence_threshold=DEFAULT_DIVERGENCE_THRESHOLD, **start)
                    results["runs"][key] = {
                        "policy": name, "scenario": scenario, "mode": mode, "ic": i, "periods": periods,
                        "wall_s": time.time() - tic, "diverged": run.diverged,
                        "period_errors": run.period_errors.tolist(), "position_errors_m": run.position_errors.tolist(),
                        "wind_estimates": run.wind_estimates.tolist()}
                    atomic_write_json(out, results)
                    print(key, "diverged" if run.diverged else f"final {run.period_errors[-1]:.3g}", flush=True)


#: A run that did not diverge is "held" when it ends within this of its place [m].
HELD_M = 0.01


def _cells(rs: list[dict]) -> str:
    ok = [r for r in rs if not r["diverged"] and max(r["period_errors"]) <= DEFAULT_DIVERGENCE_THRESHOLD]
    held = sum(r["position_errors_m"][-1] < HELD_M for r in ok)
    if not ok:
        return f"{len(rs)} | {len(rs)} | 0 | - | - | -"
    pmax = max(max(r["position_errors_m"]) for r in ok) * 1e3
    pfin = max(r["position_errors_m"][-1] for r in ok) * 1e3
    fin = [r["period_errors"][-1] for r in ok]
    return f"{len(rs)} | {len(rs) - len(ok)} | {held} | {pmax:.1f} | {pfin:.1f} | {np.median(fin):.3g}, {max(fin):.3g}"


def table(out: Path, expert: Path = EXPERT_RUNS) -> str:
    """The Markdown table of the policy runs in ``out``, each scenario with the offset-free expert's
    rows of ``expert`` (its own subset and periods: the scenario's name says the step's periods)."""
    runs = read_json_file(out, "results")["runs"].values()
    ex = [r for r in read_json_file(expert, "results")["runs"].values()
          if r["variant"] == VARIANT and r["mode"] == "offset-free"]
    lines = ["| scenario | controller | schedule | runs | diverged | held (< 10 mm at the end) | max pos. error [mm] | "
             "final pos. error [mm] | final weighted error (median, max) |", "|---|---|---|---|---|---|---|---|---|"]
    groups: dict[str, dict] = {}
    for r in runs:
        groups.setdefault(r["scenario"], {}).setdefault((r["policy"], r["mode"]), []).append(r)
    for scenario, rows in groups.items():
        kind = scenario.split(" (")[0]
        er = [r for r in ex if r["scenario"].split(" (")[0] == kind]
        if er:
            lines.append(f"| {scenario} | offset-free MPC expert ({er[0]['periods']} periods) | heading kept | {_cells(er)} |")
        for (policy, mode), rs in rows.items():
            lines.append(f"| {scenario} | envelope {policy} ({rs[0]['periods']} periods) | {mode} | {_cells(rs)} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path, help="results JSON")
    ap.add_argument("--ics", type=int, default=5, help="the first N kept evaluation conditions")
    ap.add_argument("--periods", type=int, default=20)
    ap.add_argument("--table", action="store_true")
    a = ap.parse_args(argv)
    try:
        if a.table:
            print(table(a.out))
            return 0
        if a.ics < 1 or a.periods < 3:
            raise ValueError(f"--ics must be >= 1 and --periods >= 3, got {a.ics} and {a.periods}")
        run_rows(a.out, a.ics, a.periods)
    except (OSError, ValueError, KeyError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
