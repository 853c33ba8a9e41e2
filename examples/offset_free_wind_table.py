"""The offset-free MPC expert against the nominal one in wind, gusts and a command step (docs/expert.md).

Each row: one variant, one scenario, one expert mode, run from a fixed subset of the evaluation set
(the first ``--ics`` kept conditions of :func:`learn.evaluation.initial_conditions.evaluation_initial_conditions`
about the variant's hover orbit) for ``--periods`` periods with :func:`expert.offset_free.run_offset_free`.
Results are written to ``--out`` (JSON) after every run and reused when the script is started again
(resumable; the file records the expert's settings and a run is reused only under the same ones);
``--scenarios`` and ``--modes`` pick rows by name (substrings, comma-separated) to run the important
ones first. ``--table`` prints the Markdown table from one or more such files, each file's rows under
its ``--label`` (e.g. the expert before a change beside the present one).

    nice python examples/offset_free_wind_table.py --out results.json [--ics 2 --periods 10]
    python examples/offset_free_wind_table.py --out old.json,results.json --table
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from expert.mpc import MPCConfig
from expert.offset_free import OffsetFreeConfig, run_offset_free
from fwuav_drake.disturbances import Disturbance, OneCosineGust
from fwuav_drake.fileio import read_json_file, atomic_write_json
from fwuav_drake.orbit import default_orbit
from learn.evaluation.closed_loop import DEFAULT_DIVERGENCE_THRESHOLD
from learn.evaluation.initial_conditions import evaluation_initial_conditions

DIRECTIONS = {"+x": (1.0, 0.0, 0.0), "+y": (0.0, 1.0, 0.0)}
MODES = {"nominal": OffsetFreeConfig(estimate=False, fallback_solver=None, lateral_gate=False, replan_segment=0),
         "offset-free": OffsetFreeConfig(estimate=True, schedule="newton", schedule_step=0.5)}


def scenarios(variant: str, periods: int, T: float) -> list[tuple[str, Disturbance, np.ndarray]]:
    """(name, plant disturbance, commanded velocities (periods, 3)) of one variant."""
    hold = np.zeros((periods, 3))
    out = []
    speeds = ([0.5, 1.0] if variant == "consistent" else [0.5]) + [0.1, 0.2, 0.3, 0.7] + ([1.5] if variant == "consistent" else [1.0])
    for speed in speeds:
        for axis, d in DIRECTIONS.items():
            out.append((f"wind {speed:g} m/s {axis}", Disturbance.steady_wind(speed, d), hold))
    gust = OneCosineGust(start=T, duration=3 * T, peak=(0.5, 0.0, 0.0))
    out.append(("1-cos gust 0.5 m/s +x (3 periods from T)", Disturbance(gusts=(gust,)), hold))
    step = hold.copy()
    third = periods // 3
    step[third:2 * third, 0] = 0.5
    out.append((f"command hover -> 0.5 m/s +x (periods {third + 1}-{2 * third}) -> hover", Disturbance(), step))
    first = 4 if variant == "consistent" else 2
    order = list(range(first)) + [len(out) - 2, len(out) - 1]  # 0.5 (and 1.0) m/s, the gust and the step first
    return [out[i] for i in order] + [r for i, r in enumerate(out) if i not in order]


def settings_record() -> dict:
    """The settings a run depends on (besides its key): a file made under others is not reused. The MPC's
    are its manifest record (``MPCConfig.to_dict``: options that are off are not written, so a new
    option off by default does not orphan the runs made before it)."""
    return {mode: repr(of) for mode, of in MODES.items()} | {"mpc": MPCConfig(attempts=1).to_dict()}


def _picked(name: str, wanted: list[str] | None) -> bool:
    return wanted is None or any(w in name for w in wanted)


def run_rows(out: Path, n_ics: int, periods: int, variants: list[str], *, label: str,
             scenario_names: list[str] | None = None, mode_names: list[str] | None = None) -> None:
    results = read_json_file(out, "results") if out.exists() else {"label": label, "settings": settings_record(), "runs": {}}
    if results.get("settings") != json.loads(json.dumps(settings_record())):
        raise ValueError(f"results file {out} was made with other expert settings; give a new --out")
    for variant in variants:
        orbit = default_orbit(variant)
        ics = evaluation_initial_conditions(orbit).kept_only().X0[:n_ics]
        for name, dist, cmd in scenarios(variant, periods, orbit.period):
            if not _picked(name, scenario_names):
                continue
            for mode, of in MODES.items():
                if not _picked(mode, mode_names):
                    continue
                for i, x0 in enumerate(ics):
                    key = f"{variant}|{name}|{mode}|{i}|{periods}"
                    if key in results["runs"]:
                        continue
                    tic = time.time()
                    error = None
                    try:
                        run = run_offset_free(x0, cmd, start=variant, disturbance=dist, config=MPCConfig(attempts=1),
                                              offset_free=of, rng=np.random.default_rng(i),
                                              divergence_threshold=DEFAULT_DIVERGENCE_THRESHOLD)
                    except RuntimeError as err:  # a scheduled orbit not found: counted as diverged
                        error, run = str(err), None
                    row = {"variant": variant, "scenario": name, "mode": mode, "ic": i, "periods": periods,
                           "wall_s": time.time() - tic, "error": error}
                    if run is not None:
                        row.update(diverged=run.diverged, period_errors=run.period_errors.tolist(),
                                   position_errors_m=run.position_errors.tolist(),
                                   wind_estimates=run.wind_estimates.tolist(),
                                   accepted=[bool(s.accepted) for s in run.solutions],
                                   solvers=[s.status.split()[0] for s in run.solutions],
                                   replanned=list(run.replanned_periods))
                    else:
                        row.update(diverged=True)
                    results["runs"][key] = row
                    atomic_write_json(out, results)
                    print(key, "diverged" if row["diverged"] else f"final {row['period_errors'][-1]:.3g}",
                          f"{row['wall_s']:.0f} s", flush=True)


def table(outs: list[Path]) -> str:
    """The Markdown table of the result files ``outs``: per variant and scenario, each file's rows (its
    label) per mode; a scenario one file has and another lacks is marked "to run" there."""
    files = [read_json_file(out, "results") for out in outs]
    groups: dict[tuple, dict] = {}
    for f in files:
        for r in f["runs"].values():
            groups.setdefault((r["variant"], r["scenario"]), {}).setdefault((f.get("label", ""), r["mode"]), []).append(r)
    lines = ["| variant | scenario | expert | mode | runs | diverged | max pos. error [mm] | final pos. error [mm] | "
             "final weighted error (median, max) |", "|---|---|---|---|---|---|---|---|---|"]
    for (variant, scenario), modes in groups.items():
        for label, mode in [(f.get("label", ""), m) for f in files for m in MODES]:
            rs = modes.get((label, mode), [])
            if not rs:
                lines.append(f"| {variant} | {scenario} | {label} | {mode} | to run | | | | |")
                continue
            # diverged: a non-finite state or an error above the evaluation's threshold (rows run
            # before the threshold was passed to the run are judged on their recorded errors)
            ok = [r for r in rs if not r["diverged"] and max(r["period_errors"]) <= DEFAULT_DIVERGENCE_THRESHOLD]
            div = len(rs) - len(ok)
            if ok:
                pmax = max(max(r["position_errors_m"]) for r in ok) * 1e3
                pfin = max(r["position_errors_m"][-1] for r in ok) * 1e3
                fin = [r["period_errors"][-1] for r in ok]
                cells = f"{pmax:.1f} | {pfin:.1f} | {np.median(fin):.3g}, {max(fin):.3g}"
            else:
                cells = "- | - | -"
            lines.append(f"| {variant} | {scenario} | {label} | {mode} | {len(rs)} | {div} | {cells} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="results JSON (with --table: one or more, comma-separated)")
    ap.add_argument("--ics", type=int, default=2, help="subset size: the first N kept evaluation conditions (seed 1)")
    ap.add_argument("--periods", type=int, default=10)
    ap.add_argument("--variants", default="consistent,reference")
    ap.add_argument("--scenarios", default=None, help="run only scenarios whose name contains one of these (comma-separated)")
    ap.add_argument("--modes", default=None, help="run only these modes (comma-separated substrings of nominal, offset-free)")
    ap.add_argument("--label", default="present", help="the expert's label in the table (a new file only)")
    ap.add_argument("--table", action="store_true")
    a = ap.parse_args(argv)
    outs = [Path(p) for p in a.out.split(",")]
    if a.table:
        try:
            print(table(outs))
        except (OSError, ValueError, KeyError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        return 0
    if len(outs) != 1:
        print(f"error: give one --out file to run into, got {len(outs)}", file=sys.stderr)
        return 2
    if a.ics < 1 or a.periods < 3:
        print(f"error: --ics must be >= 1 and --periods >= 3, got {a.ics} and {a.periods}", file=sys.stderr)
        return 2
    bad = [v for v in a.variants.split(",") if v not in ("consistent", "reference")]
    if bad:
        print(f"error: unknown variant(s) {bad}; expected consistent, reference", file=sys.stderr)
        return 2
    try:
        run_rows(outs[0], a.ics, a.periods, a.variants.split(","), label=a.label,
                 scenario_names=None if a.scenarios is None else a.scenarios.split(","),
                 mode_names=None if a.modes is None else a.modes.split(","))
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
