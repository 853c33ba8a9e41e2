"""The envelope study (``fwuav evaluate envelope``): every test of :func:`learn.evaluation.envelope.envelope_tests`
for every controller on every orbit of the forward family, one stage each in the pipeline's
:class:`~.stage_cache.StageCache`, then the compact data and ``report.md``.

Work directory layout (``<workdir>``, every path inside it relative)::

    <variant>/v<speed>/<controller>/<test>/stage.json   a finished cell: its key and result's SHA-256
    <variant>/v<speed>/<controller>/<test>/result.npz   its evaluation result (parts/ while it runs)

A cell's key hashes the orbit's fingerprint, the controller's identity (a checkpoint's SHA-256; the
LQR's design weights), the test (noise, disturbance, periods), the initial conditions (count, seed,
run indices) and the divergence threshold, so a changed input reruns exactly the cells it touches,
and an interrupted cell resumes from its finished chunks. A finished cell is reused only after its
result matches the SHA-256 in its ``stage.json``.

Controllers: ``zero``, ``lqr`` (:func:`expert.period_map_lqr.period_map_lqr`, designed per orbit)
or ``NAME=PATH.pt``, a checkpoint loaded with ``learn.checkpoints.load_any_policy(PATH,
orbit=orbit)``: a policy bound to another orbit is refused there, and the cell records that
refusal (one line) instead of a result.
"""
from __future__ import annotations

import hashlib
import re
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .stage_cache import StageCache, digest, file_digest

__all__ = ["EnvelopeStudySettings", "parse_controller", "run_envelope_study"]


@dataclass(frozen=True)
class EnvelopeStudySettings:
    """What an envelope study runs (``learn.evaluation.envelope``).

    Attributes:
        variant: model variant.
        speeds: forward speeds [m/s] (members of the shipped forward family; 0 is hover).
        n_ics: kept initial conditions per orbit, spread evenly over the set (None: all of them).
        periods, noise_periods, wind_periods: periods of the still-air, noise and wind/gust tests.
        wind_speeds: steady-wind speeds [m/s], each along +x and +y; gust_peak: the gust's peak [m/s].
        ic_seed: the evaluation set's stream seed; noise_seed: the noise test's.
        divergence_threshold: the evaluator's divergence threshold.
    """

    variant: str
    speeds: tuple[float, ...] = (0.0, 0.2, 0.3, 0.5, 1.0)
    n_ics: int | None = 500
    periods: int = 200
    noise_periods: int = 40
    wind_periods: int = 100
    wind_speeds: tuple[float, ...] = (0.5,)
    gust_peak: float = 0.5
    ic_seed: int = 1
    noise_seed: int = 0
    divergence_threshold: float = 1e3
    tests: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if not self.speeds or any(not (np.isfinite(v) and v >= 0) for v in self.speeds):
            raise ValueError(f"speeds must be non-negative numbers [m/s], got {self.speeds!r}")
        if len(set(self.speeds)) != len(self.speeds):
            raise ValueError(f"speeds must be distinct, got {self.speeds!r}")
        if self.n_ics is not None and (isinstance(self.n_ics, bool) or int(self.n_ics) != self.n_ics or self.n_ics < 1):
            raise ValueError(f"n_ics must be a positive integer or None (all), got {self.n_ics!r}")
        self.envelope_tests()  # checks periods, speeds and the test names

    def envelope_tests(self):
        from learn.evaluation.envelope import envelope_tests

        tests = envelope_tests(periods=self.periods, noise_periods=self.noise_periods, wind_periods=self.wind_periods,
                               wind_speeds=self.wind_speeds, gust_peak=self.gust_peak)
        if self.tests is None:
            return tests
        unknown = sorted(set(self.tests) - {t.name for t in tests})
        if unknown:
            raise ValueError(f"unknown envelope tests {unknown}; the study's tests: {[t.name for t in tests]}")
        return tuple(t for t in tests if t.name in self.tests)


@dataclass(frozen=True)
class _Controller:
    name: str
    spec: str  # "zero", "lqr" or a checkpoint path
    identity: dict[str, Any] = field(default_factory=dict)


def parse_controller(text: str) -> _Controller:
    """``zero``, ``lqr`` or ``NAME=PATH.pt`` (``ValueError``, one line, for anything else or a
    missing checkpoint), with its identity for the stage keys (a checkpoint's SHA-256)."""
    from expert.period_map_lqr import DEFAULT_SLOPE_EFFORT

    if text == "zero":
        return _Controller("zero", "zero", {"spec": "zero"})
    if text == "lqr":
        return _Controller("lqr", "lqr", {"spec": "period-map-lqr", "state_weight": 1.0,
                                          "slope_effort": DEFAULT_SLOPE_EFFORT, "zero_sum": True})
    name, sep, path = text.partition("=")
    if not sep or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", name) or not path.endswith(".pt"):
        raise ValueError(f"a controller is 'zero', 'lqr' or NAME=PATH.pt (NAME of letters, digits, '.', '_', '-'), "
                         f"got {text!r}")
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"controller {name}: policy checkpoint {p} not found")
    # the file's content and name identify it: the keys hold no machine path
    return _Controller(name, path, {"checkpoint": p.name, "sha256": file_digest(p)})


def _orbit_key(orbit: Any) -> str:
    return digest(orbit.fingerprint())


def run_envelope_study(settings: EnvelopeStudySettings, controllers: list[str], *, workdir: str | Path,
                       out: str | Path, workers: int = 1, progress: bool = False,
                       log: Callable[[str], None] = lambda m: None) -> dict[str, Any]:
    """Run (or reuse) every cell and write ``out/envelope_data/`` and ``out/report.md``; returns
    ``{"report": path, "cells_run": n, "cells_reused": n, "cells_refused": n}``."""
    from fwuav_drake.orbit import shipped_orbit_name
    from learn.evaluation import ClosedLoopConfig, EvaluationResult, evaluation_initial_conditions, run_evaluation
    from learn.evaluation.envelope import (DATA_DIR, EnvelopeRow, envelope_orbit, save_envelope_data,
                                           write_envelope_report)
    from learn.evaluation.metrics import error_statistics

    ctrls = [parse_controller(c) for c in controllers]
    names = [c.name for c in ctrls]
    if not ctrls or len(set(names)) != len(names):
        raise ValueError(f"give at least one controller, each name once, got {names}")
    tests = settings.envelope_tests()
    orbits = {v: envelope_orbit(settings.variant, v) for v in settings.speeds}  # every speed checked first
    workdir = Path(workdir)
    warnings: list[str] = []
    cache = StageCache(log=log, warn=lambda m: (warnings.append(m), log(f"warning: {m}")), root=workdir)
    rows: list[EnvelopeRow] = []
    counts = {"run": 0, "reused": 0, "refused": 0}
    n_kept = None
    thr = settings.divergence_threshold
    total, i = len(orbits) * len(ctrls) * len(tests), 0
    for speed, orbit in orbits.items():
        kept = evaluation_initial_conditions(orbit, seed=settings.ic_seed).kept_only()
        n_kept = len(kept) if n_kept is None else n_kept
        ics = kept if settings.n_ics is None else kept.subsample(settings.n_ics)
        ics_id = {"n_ics": len(ics), "ic_seed": settings.ic_seed,
                  "run_index_sha256": hashlib.sha256(np.asarray(ics.run_index, np.int64).tobytes()).hexdigest()}
        for ctrl in ctrls:
            refused, loaded = _checkpoint_on(ctrl, orbit)
            policy: list[Any] = [] if loaded is None else [loaded]  # zero and LQR built once, when a cell runs

            def get_policy(ctrl=ctrl, orbit=orbit, policy=policy) -> Any:
                if not policy:
                    policy.append(_build(ctrl, orbit))
                return policy[0]

            for t in tests:
                i += 1
                if refused is not None:
                    rows.append(EnvelopeRow(speed, ctrl.name, t.name, None, orbit.frequency, refused=refused))
                    counts["refused"] += 1
                    continue
                cell = f"v{speed:g}/{ctrl.name}/{t.name}"
                key_settings = {"orbit": _orbit_key(orbit), "controller": ctrl.identity, "test": t.to_dict(),
                                "initial_conditions": ics_id, "divergence_threshold": thr,
                                "noise_seed": settings.noise_seed if t.noise is not None else None}
                config = ClosedLoopConfig(periods=t.periods, noise=t.noise, divergence_threshold=thr)

                def run(d: Path, t=t, config=config, get_policy=get_policy, orbit=orbit, ics=ics,
                        ctrl=ctrl) -> dict[str, Any]:
                    c0, w0 = time.process_time(), time.perf_counter()
                    res = run_evaluation(get_policy(), orbit, ics, config, policy_id=ctrl.identity,
                                         disturbance=t.disturbance, workers=workers, parts_dir=d / "parts",
                                         rng=np.random.default_rng(settings.noise_seed) if t.noise is not None else None,
                                         progress=progress)  # fmt: skip
                    res.metadata["orbit_path"] = f"shipped:{shipped_orbit_name(orbit.fingerprint()) or 'family'}"
                    res.save(d / "result.npz")
                    shutil.rmtree(d / "parts", ignore_errors=True)
                    return {"cpu_s": time.process_time() - c0, "wall_s": time.perf_counter() - w0,
                            "n_runs": len(ics), "periods": t.periods}

                cache.run(variant=settings.variant, name=cell, counter=f"{i}/{total}",
                                record_dir=workdir / settings.variant / cell,
                                key=StageCache.key(cell, settings.variant, key_settings, {}),
                                settings=key_settings, outputs=("result.npz",), fn=run)
                counts["run" if cache.records[-1].status == "run" else "reused"] += 1
                res = EvaluationResult.load(workdir / settings.variant / cell / "result.npz")
                rows.append(EnvelopeRow(speed, ctrl.name, t.name, error_statistics(res.errors, divergence_threshold=thr),
                                        orbit.frequency))
    study = asdict(settings) | {"n_kept": n_kept, "n_ics": settings.n_ics or n_kept,
                                "controller_notes": {c.name: _note(c) for c in ctrls}}
    out = Path(out)
    save_envelope_data(out / DATA_DIR, variant=settings.variant, settings=study, tests=tests, controllers=names,
                       rows=rows)
    report = write_envelope_report(out)
    return {"report": report.as_posix(), "cells_run": counts["run"], "cells_reused": counts["reused"],
            "cells_refused": counts["refused"], "warnings": warnings}


def _note(ctrl: _Controller) -> str:
    if ctrl.spec == "zero":
        return "the nominal kinematics (zero slopes)"
    if ctrl.spec == "lqr":
        return ("Drake's `DiscreteTimeLinearQuadraticRegulator` on each orbit's `period_map_system`, designed per "
                f"orbit on the zero-sum slopes, Q = I, R = {ctrl.identity['slope_effort']:g} I "
                "(`expert.period_map_lqr`)")
    shown = ctrl.spec if not Path(ctrl.spec).is_absolute() else Path(ctrl.spec).name
    return f"checkpoint `{shown}` (SHA-256 {ctrl.identity['sha256'][:12]}...)"


def _checkpoint_on(ctrl: _Controller, orbit: Any) -> tuple[str | None, Any]:
    """``(refusal, policy)`` of a checkpoint on ``orbit``: why it cannot fly it (its loader's one line)
    and None, or None and the policy loaded bound to it; ``(None, None)`` for zero and LQR."""
    if ctrl.spec in ("zero", "lqr"):
        return None, None
    from learn.checkpoints import load_any_policy

    try:
        return None, load_any_policy(Path(ctrl.spec), orbit=orbit)
    except ValueError as err:
        return str(err).splitlines()[0].replace(str(Path(ctrl.spec)), Path(ctrl.spec).name), None


def _build(ctrl: _Controller, orbit: Any) -> Any:
    """The zero policy or the orbit's LQR (checkpoints are loaded by :func:`_checkpoint_on`)."""
    if ctrl.spec == "zero":
        from learn.evaluation import ZeroPolicy

        return ZeroPolicy()
    from expert.period_map_lqr import period_map_lqr

    return period_map_lqr(orbit, slope_effort=ctrl.identity["slope_effort"])
