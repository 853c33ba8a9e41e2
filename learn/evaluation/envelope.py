"""The paper's Table 1 over the flight envelope: orbits of a shipped family, the tests run on each,
and the compact data and table of the results (``docs/evaluation.md``, "Envelope evaluation").

* :func:`envelope_orbit`: the orbit flown at a forward speed, through
  :func:`fwuav_drake.orbit.shipped_orbit` (the hover orbit at speed 0).
* :class:`EnvelopeTest` and :func:`envelope_tests`: the tests of every orbit, each one
  :func:`.runner.run_evaluation` call on the same initial conditions: the still-air Table 1, the
  measurement-noise test, steady winds along x and y and a 1-cosine gust (a plant disturbance: the
  orbit and the policy stay nominal, as in the robustness test).
* :func:`save_envelope_data` / :func:`load_envelope_data`: the compact committed data (one
  :class:`.metrics.ErrorStatistics` per row, ``envelope.json`` for the rest) and
  :func:`envelope_report` the markdown table made from them alone, byte for byte.

The stages that run the tests (content-hashed, resumable) are :mod:`learn.pipeline.envelope_study`'s.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from fwuav_drake.disturbances import Disturbance, OneCosineGust
from fwuav_drake.fileio import atomic_write_text, read_json_file, strict_json
from fwuav_drake.measurement_noise import MeasurementNoise
from fwuav_drake.orbit import HoverOrbit, default_orbit, shipped_orbit

from .metrics import ErrorStatistics, summarise_statistics

__all__ = ["ENVELOPE_FORMAT", "DEFAULT_SPEEDS", "EnvelopeTest", "envelope_tests", "envelope_orbit", "EnvelopeRow",
           "save_envelope_data", "load_envelope_data", "envelope_report", "write_envelope_report", "DATA_DIR"]

ENVELOPE_FORMAT = "fwuav-envelope"
#: Forward speeds of the study [m/s]: hover and the issue's 0.5 and 1.0; its 0.25 is no member of the
#: shipped families (steps of 0.1 m/s), so its two neighbours 0.2 and 0.3 are flown instead.
DEFAULT_SPEEDS = (0.0, 0.2, 0.3, 0.5, 1.0)
#: The folder of the compact data inside a report folder.
DATA_DIR = "envelope_data"


def envelope_orbit(variant: str, speed: float) -> HoverOrbit:
    """The orbit of ``variant`` flying forward (``+x``) at ``speed`` [m/s] in still air: the default
    hover orbit at 0, else the shipped forward-family member (``ValueError``, one line, for a speed
    that is not a member)."""
    if not (np.isfinite(speed) and speed >= 0):
        raise ValueError(f"forward speed must be a non-negative number [m/s], got {speed!r}")
    return default_orbit(variant) if speed == 0 else shipped_orbit(variant, velocity=(float(speed), 0.0, 0.0))


@dataclass(frozen=True)
class EnvelopeTest:
    """One test of every orbit: ``periods`` periods from the study's initial conditions with
    ``noise`` on the policy input and ``disturbance`` on the plant (None: nominal)."""

    name: str
    label: str
    periods: int
    noise: MeasurementNoise | None = None
    disturbance: Disturbance | None = None

    def __post_init__(self) -> None:
        if not re.fullmatch(r"[a-z0-9][a-z0-9.-]*", self.name):
            raise ValueError(f"test name {self.name!r} must be lower-case letters, digits, '.' and '-'")
        if isinstance(self.periods, bool) or int(self.periods) != self.periods or self.periods < 1:
            raise ValueError(f"test {self.name!r}: periods must be a positive integer, got {self.periods!r}")

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "label": self.label, "periods": int(self.periods),
                "noise": None if self.noise is None else self.noise.to_dict(),
                "disturbance": None if self.disturbance is None else self.disturbance.to_dict()}


def envelope_tests(*, periods: int = 200, noise_periods: int = 40, wind_periods: int = 100,
                   wind_speeds: Sequence[float] = (0.5,), gust_peak: float = 0.5, noise_scale: float = 1e-3
                   ) -> tuple[EnvelopeTest, ...]:
    """The study's tests: ``table1`` (still air, ``periods``), ``noise`` (radial ``noise_scale``,
    ``noise_periods``: the paper's box plot pools periods 10..40), steady wind at each of
    ``wind_speeds`` along +x and +y, and a 1-cosine gust along +x of peak ``gust_peak`` from 0.5 s to
    1.0 s (``wind_periods`` each; wind and gust act on the plant only)."""
    tests = [EnvelopeTest("table1", "still air (the paper's Table 1)", periods),
             EnvelopeTest("noise", f"measurement noise, radial {noise_scale:g}", noise_periods,
                          noise=MeasurementNoise(kind="radial", scale=noise_scale))]
    for w in wind_speeds:
        for axis, d in (("x", (1.0, 0.0, 0.0)), ("y", (0.0, 1.0, 0.0))):
            tests.append(EnvelopeTest(f"wind-{axis}-{w:g}", f"steady wind {w:g} m/s along +{axis}", wind_periods,
                                      disturbance=Disturbance.steady_wind(w, d)))
    if gust_peak:
        tests.append(EnvelopeTest(f"gust-x-{gust_peak:g}", f"1-cosine gust along +x, peak {gust_peak:g} m/s, 0.5-1.0 s",
                                  wind_periods,
                                  disturbance=Disturbance(gusts=(OneCosineGust(start=0.5, duration=0.5,
                                                                               peak=(gust_peak, 0.0, 0.0)),))))
    names = [t.name for t in tests]
    if len(set(names)) != len(names):
        raise ValueError(f"envelope tests must have distinct names, got {names}")
    return tuple(tests)


@dataclass(frozen=True, eq=False)
class EnvelopeRow:
    """One (orbit, controller, test) cell: its statistics, or why it was not run (``refused``)."""

    speed: float
    controller: str
    test: str
    statistics: ErrorStatistics | None
    frequency: float
    refused: str | None = None


def _row_file(row: EnvelopeRow) -> str:
    slug = re.sub(r"[^a-z0-9.]+", "-", f"v{row.speed:g}-{row.controller}-{row.test}".lower()).strip("-")
    return f"{slug}.npz"


def save_envelope_data(directory: str | os.PathLike[str], *, variant: str, settings: Mapping[str, Any],
                       tests: Sequence[EnvelopeTest], controllers: Sequence[str], rows: Sequence[EnvelopeRow]) -> Path:
    """Write the compact data of a study to ``directory`` (``envelope.json`` and one statistics
    file per row run); returns ``envelope.json``'s path."""
    from learn.report_data import save_error_statistics

    d = Path(directory)
    if d.is_symlink():
        raise ValueError(f"refusing to write envelope data into {d}: it is a symbolic link")
    d.mkdir(parents=True, exist_ok=True)
    entries = []
    for r in rows:
        entry = {"speed": float(r.speed), "controller": r.controller, "test": r.test, "frequency": float(r.frequency),
                 "refused": r.refused, "file": None}
        if r.statistics is not None:
            entry["file"] = _row_file(r)
            save_error_statistics(d / entry["file"], r.statistics)
        entries.append(entry)
    meta = {"format": ENVELOPE_FORMAT, "variant": variant, "settings": dict(settings),
            "tests": [t.to_dict() for t in tests], "controllers": list(controllers), "rows": entries}
    return atomic_write_text(d / "envelope.json", strict_json(meta, indent=1) + "\n")


def load_envelope_data(directory: str | os.PathLike[str]) -> dict[str, Any]:
    """The data written by :func:`save_envelope_data`: its ``envelope.json`` with each row's
    ``statistics`` (:class:`ErrorStatistics` or None). ``ValueError`` (one line) for another file,
    a row file that is not a plain file name in the folder, or a corrupt one."""
    from learn.report_data import load_error_statistics

    d = Path(directory)
    meta = read_json_file(d / "envelope.json", "envelope data")
    if not isinstance(meta, dict) or meta.get("format") != ENVELOPE_FORMAT:
        raise ValueError(f"{d / 'envelope.json'} is not envelope data (expected \"format\": {ENVELOPE_FORMAT!r})")
    thr = meta["settings"].get("divergence_threshold")
    for r in meta["rows"]:
        r["statistics"] = None if r["file"] is None else load_error_statistics(d, r["file"], thr)
    return meta


def _g(v: Any, spec: str = ".3g") -> str:
    if v is None:
        return "-"
    return "inf" if v == float("inf") else format(v, spec)


TABLE_COLUMNS = ("Orbit [m/s]", "f [Hz]", "Controller", "Runs x periods", "Diverged", "b", "b (non-diverged runs)",
                 "t_T [periods]", "e0", "gamma [1/period]", "Median final error", "Worst final error")

LEGEND = (
    "Runs: initial conditions drawn about each orbit's phase-0 state by the paper's rule (the same base draws "
    "and scales, kept where `||X0 - X_d||_W < 1`), the same subset on every orbit. Errors `||X(kT) - X_d(kT)||_W` "
    "against the orbit's desired state, whose position advances at the orbit's velocity (translation removed). "
    "Diverged: runs with a non-finite error or one above the divergence threshold at any period. `b`: the "
    "paper's ultimate bound over all runs (none once one run diverged, or when it would reach 1); `b (non-diverged "
    "runs)`: the same rule over the runs that did not diverge. `t_T`: the first period after which every run stays "
    "below `b`. `e0`, `gamma`: the envelope `e0 exp(-gamma k)` of the worst case. Final errors at the last period, "
    "a diverged run counting as inf in the median. Wind and gust act on the plant only: the orbit and the policy "
    "stay the still-air ones.")


def envelope_report(meta: Mapping[str, Any]) -> str:
    """The markdown report of loaded envelope data (:func:`load_envelope_data`): one table per test."""
    s = meta["settings"]
    lines = [f"# Envelope evaluation: {meta['variant']} variant", "",
             f"Forward orbits of the shipped family at {', '.join(f'{v:g}' for v in s['speeds'])} m/s "
             f"(0: the hover orbit); {s['n_ics']} of the {s['n_kept']} kept initial conditions per orbit "
             f"(spread evenly over the set, seed {s['ic_seed']}); controllers: {', '.join(meta['controllers'])}.",
             "", LEGEND, ""]
    notes = s.get("controller_notes", {})
    if notes:
        lines += [f"- `{name}`: {text}" for name, text in notes.items()] + [""]
    for t in meta["tests"]:
        lines += [f"## {t['label']}", "", "| " + " | ".join(TABLE_COLUMNS) + " |",
                  "|" + "---|" * len(TABLE_COLUMNS)]
        for r in (r for r in meta["rows"] if r["test"] == t["name"]):
            head = f"| {r['speed']:g} | {r['frequency']:.4g} | {r['controller']} |"
            if r["statistics"] is None:
                lines.append(head + " not run (below) |" + " |" * (len(TABLE_COLUMNS) - 4))
                continue
            st = r["statistics"]
            m = summarise_statistics(st, frequency=r["frequency"])
            n_bad = int(np.sum(~st.kept))
            kept = m["without_diverged"]
            b_kept = _g(kept["bound"]) + (f" ({kept['n_runs']} runs)" if n_bad else "")
            env = m["envelope"]
            lines.append(head + " " + " | ".join([
                f"{st.n_runs} x {st.periods}", f"{n_bad}", _g(m["bound"]), b_kept, _g(m["t_T_periods"], "d"),
                _g(env.get("e0")), _g(env.get("gamma_per_period")), _g(m["final_error"]["median"]),
                _g(m["worst_case_final"])]) + " |")
        lines.append("")
    refused: dict[tuple[str, str], list[str]] = {}
    for r in meta["rows"]:
        if r["statistics"] is None:
            speeds = refused.setdefault((r["controller"], r["refused"]), [])
            if f"{r['speed']:g}" not in speeds:
                speeds.append(f"{r['speed']:g}")
    if refused:
        lines += ["## Not run", ""]
        lines += [f"- `{name}` at {', '.join(v)} m/s: {why}" for (name, why), v in refused.items()] + [""]
    return "\n".join(lines)


def write_envelope_report(directory: str | os.PathLike[str]) -> Path:
    """(Re)write ``report.md`` next to the data folder ``directory/envelope_data`` from the data alone."""
    d = Path(directory)
    return atomic_write_text(d / "report.md", envelope_report(load_envelope_data(d / DATA_DIR)))
