"""The one-command pipeline: orbit -> expert data -> BC, DAgger, DART, COIL -> evaluation -> report.

A thin orchestrator over the library: the orbit comes from :mod:`fwuav_drake.orbit` (or
:func:`expert.orbit_finder.solve_orbit` on request), the data from :mod:`expert.mpc_dataset` /
:mod:`learn.demonstrations`, training from :mod:`learn.algorithms`, the Monte Carlo from
:mod:`learn.evaluation` and the figures and Table 1 from :func:`learn.report.build_report`.
Nothing here re-implements any of them.

Work directory layout (``<workdir>``)::

    pipeline.json                    the configuration of the last run (``fwuav report`` reads it)
    <variant>/<stage>/stage.json     a finished stage: its key (config hash), outputs, digests, wall time
    <variant>/<stage>/pending.json   a stage that was started and not finished (partial work inside)
    <variant>/orbit/orbit.json
    <variant>/data/demonstrations.npz, data.json
    <variant>/train-<method>/policy.pt        (DAgger/DART: progress/ holds finished iterations)
    <variant>/eval-<method>/eval.npz          (parts/ holds finished chunks while it runs)
    <variant>/noise-<method>/noise.npz
    report/<variant>/report.md, results.json, performance.png, noise_boxplot.png, closed_loop.png

Resuming. A stage's key is the SHA-256 of its own settings and of the output digests of the
stages it reads. A stage whose ``stage.json`` holds the same key and whose outputs exist is
skipped; otherwise it runs (after clearing partial work made under another key). Outputs are
written atomically by the library functions and ``stage.json`` last, so Ctrl-C or SIGTERM at any
moment keeps every finished stage, and the DAgger/DART iterations and evaluation chunks already
finished inside the interrupted stage.

Expert data. The committed data set ``data/expert/<variant>/`` is used when complete. When it is
not: the full pipeline resumes generating it (:func:`expert.mpc_dataset.generate_dataset` with the
arguments recorded in its manifest); ``--quick`` uses the expert pairs finished so far (with a loud
warning in the output and the report) plus zero pairs in the paper's ratio (300 per 1287), or, if
fewer than ``min_partial_pairs`` usable pairs exist, a small data set labelled by the stand-in LQR
expert (:func:`learn.experts.lqr_expert`), said explicitly in the report.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Mapping, TextIO

import numpy as np

from fwuav_drake.fileio import atomic_write_json, atomic_write_text
from .checkpoints import load_policy, save_policy

__all__ = ["PipelineConfig", "Pipeline", "run_pipeline", "regenerate_report", "METHODS", "PRESETS",
           "prepare_demonstrations", "standin_demonstrations", "REPO_DATA"]

#: Methods in the report's order: (report name, key of ``learn.algorithms.ALGORITHMS``).
METHODS: tuple[tuple[str, str], ...] = (("BC", "bc"), ("DAgger", "dagger"), ("DART", "dart"), ("COIL", "coil"))

#: The committed expert data sets (``data/expert/<variant>``) of a source checkout.
REPO_DATA = Path(__file__).resolve().parents[1] / "data" / "expert"

#: Pipeline format (``stage.json``, ``pipeline.json``).
PIPELINE_FORMAT = "fwuav-pipeline"


@dataclass(frozen=True)
class PipelineConfig:
    """Everything that decides the pipeline's results (JSON-ready; the stage keys hash parts of it).

    Attributes:
        variants: model variants to run, each with its own orbit, data and policies.
        mode: ``"full"``, ``"quick"`` or ``"tiny"`` (the preset the budgets came from; the budgets
            below are what counts).
        seed: seed of every random choice (training, roll-outs, noise, stand-in labels).
        workers: processes for the evaluation and for MPC labels (1: in-process).
        solve_orbit: re-solve the orbit (``expert.orbit_finder``, Newton, single shooting, from the
            shipped reference orbit) instead of using the shipped one.
        data_source: ``"auto"`` (the committed data set, see the module docstring) or ``"lqr"``
            (always the stand-in LQR-labelled set).
        data_dir: the expert data-set directory per variant; None: ``data/expert/<variant>``.
        allow_partial_data: use the finished part of an incomplete data set (quick); False
            resumes its generation instead (full).
        min_partial_pairs: fewest usable expert pairs of a partial set before the LQR stand-in is used.
        standin_ics, standin_periods: initial conditions (the data-set rule of
            :func:`expert.mpc_dataset.sample_initial_conditions`) and periods per run of the stand-in set.
        expert: the DAgger/DART expert: ``"mpc"`` (:class:`expert.expert_policy.ExpertPolicy`), ``"lqr"``
            (the stand-in) or ``"auto"``: the kind that labelled the training data (the stand-in
            when the data are stand-in labels, else the MPC), so one teacher labels all of a set.
        mpc_steps_per_period, mpc_iterations: reduced MPC settings (None: the MPC's defaults).
        epochs: trainer epochs per fit (trainbr).
        coil_iterations: COIL outer iterations.
        dagger_iterations, dart_iterations: DAgger/DART iterations (None: the class defaults).
        rollout_directions: DAgger/DART initial directions (None: class defaults 10 / 15).
        rollout_periods: DAgger/DART roll-out periods (None: class default 5).
        eval_ics: evaluation runs (None: all 12291 kept initial conditions), spread over the set.
        eval_periods: periods per evaluation run (200).
        noise_ics, noise_periods: the same for the measurement-noise test (radial, 1e-3).
        trajectory: draw the COIL closed-loop figure (20 periods of evaluation run 12000).
        orthogonality_periods: open-loop periods of the CG4-against-RK4 orthogonality figure (1000).
        methods: subset of ``("bc", "dagger", "dart", "coil")``.
    """

    variants: tuple[str, ...] = ("consistent",)
    mode: str = "full"
    seed: int = 0
    workers: int = 1
    solve_orbit: bool = False
    data_source: str = "auto"
    data_dir: str | None = None
    allow_partial_data: bool = False
    min_partial_pairs: int = 10
    standin_ics: int = 560
    standin_periods: int = 3
    expert: str = "mpc"
    mpc_steps_per_period: int | None = None
    mpc_iterations: int | None = None
    epochs: int = 25
    coil_iterations: int = 5
    dagger_iterations: int | None = None
    dart_iterations: int | None = None
    rollout_directions: int | None = None
    rollout_periods: int | None = None
    eval_ics: int | None = None
    eval_periods: int = 200
    noise_ics: int | None = None
    noise_periods: int = 200
    trajectory: bool = True
    orthogonality_periods: int = 1000
    methods: tuple[str, ...] = ("bc", "dagger", "dart", "coil")

    def __post_init__(self) -> None:
        object.__setattr__(self, "variants", tuple(self.variants))
        object.__setattr__(self, "methods", tuple(self.methods))
        for v in self.variants:
            if v not in ("consistent", "reference"):
                raise ValueError(f"unknown variant {v!r} (expected 'consistent' or 'reference')")
        if not self.variants:
            raise ValueError("no variant to run")
        known = {k for _, k in METHODS}
        bad = [m for m in self.methods if m not in known]
        if bad or not self.methods:
            raise ValueError(f"unknown or missing methods {bad} (expected a subset of {sorted(known)})")
        if self.data_source not in ("auto", "lqr"):
            raise ValueError(f"data_source must be 'auto' or 'lqr', got {self.data_source!r}")
        if self.expert not in ("mpc", "lqr", "auto"):
            raise ValueError(f"expert must be 'mpc', 'lqr' or 'auto', got {self.expert!r}")
        for name in ("workers", "epochs", "coil_iterations", "eval_periods", "noise_periods", "standin_ics",
                     "standin_periods", "min_partial_pairs", "orthogonality_periods"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")
        for name in ("dagger_iterations", "dart_iterations", "rollout_directions", "rollout_periods", "eval_ics",
                     "noise_ics", "mpc_steps_per_period", "mpc_iterations"):
            v = getattr(self, name)
            if v is not None and int(v) < 1:
                raise ValueError(f"{name} must be a positive integer or unset, got {v}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["variants"], d["methods"] = list(self.variants), list(self.methods)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "PipelineConfig":
        known = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in known})


#: Budgets of the three modes (CLI flags override single entries).
PRESETS: dict[str, dict[str, Any]] = {
    # the paper's budgets: every class default, the committed data set (generation resumed), the MPC expert;
    # the noise test runs 40 periods (its box plot pools periods 10..40), a fifth of a full evaluation
    "full": dict(mode="full", allow_partial_data=False, expert="mpc", epochs=25, coil_iterations=5,
                 eval_ics=None, eval_periods=200, noise_ics=None, noise_periods=40),
    # a few minutes per variant: partial data, a reduced MPC for a handful of DAgger/DART labels,
    # a few hundred evaluation runs of 40 periods
    "quick": dict(mode="quick", allow_partial_data=True, expert="auto", mpc_steps_per_period=20, mpc_iterations=5,
                  epochs=25, coil_iterations=3, dagger_iterations=2, dart_iterations=1, rollout_directions=1,
                  rollout_periods=2, eval_ics=300, eval_periods=40, noise_ics=100, noise_periods=20,
                  standin_ics=60, orthogonality_periods=100),
    # the test's reduced end-to-end run: the stand-in expert everywhere, a few pairs, ICs and periods
    "tiny": dict(mode="tiny", allow_partial_data=True, data_source="lqr", expert="lqr", epochs=3, coil_iterations=1,
                 dagger_iterations=1, dart_iterations=1, rollout_directions=1, rollout_periods=1, eval_ics=6,
                 eval_periods=4, noise_ics=4, noise_periods=3, standin_ics=6, standin_periods=2, trajectory=False,
                 orthogonality_periods=2),
}


# ------------------------------------------------------------------------------ helpers ----
def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _json_ready(obj: Any) -> Any:
    from learn.evaluation import json_ready

    return json_ready(obj)


def _data_dir(config: PipelineConfig, variant: str) -> Path:
    if config.data_dir is None:
        return REPO_DATA / variant
    p = Path(config.data_dir)
    # one directory per variant when several run: DIR/<variant> if it exists, else DIR itself
    return p / variant if (p / variant / "manifest.json").exists() else p


def _zero_pairs_for(n_expert: int) -> int:
    """Zero pairs in the paper's ratio (300 per 1287 expert pairs), at least one."""
    return max(1, int(round(n_expert * 300 / 1287)))


def standin_demonstrations(orbit: Any, *, n_ics: int, periods: int, seed: int) -> tuple[Any, dict[str, Any]]:
    """A small data set labelled by the stand-in LQR expert (adapter; the MPC data set is the real one).

    The initial conditions follow the expert data-set rule (:func:`expert.mpc_dataset.sample_initial_conditions`);
    each runs ``periods`` periods under the LQR feedback through :func:`learn.rollout.rollout`,
    and a pair (normalised error at the period start, applied slopes) is kept when the error
    norm fell over the period (the data-set rule); zero pairs are appended in the paper's ratio.
    """
    from expert.mpc_dataset import sample_initial_conditions
    from learn.demonstrations import Demonstrations
    from learn.experts import lqr_expert
    from learn.rollout import rollout

    expert = lqr_expert(orbit)
    X0 = sample_initial_conditions(orbit, n_ics, seed)
    ro = rollout(model=orbit.model(), orbit=orbit, controller=lambda X, e, p: expert(e), X0=X0, periods=periods)
    norms = np.linalg.norm(np.nan_to_num(ro.errors, nan=np.inf), axis=2)  # (B, P+1)
    keep = ro.alive[:, :-1] & ro.alive[:, 1:] & (norms[:, 1:] < norms[:, :-1])
    x, y = ro.errors[:, :-1][keep], ro.applied[keep]
    meta = {"variant": orbit.variant, "orbit": orbit.fingerprint(), "scales": orbit.scales.tolist(),
            "source": f"stand-in LQR expert ({expert.name}), {n_ics} ICs x {periods} periods, seed {seed}"}
    demos = Demonstrations(inputs=x, targets=y, metadata=meta)
    nz = _zero_pairs_for(len(x))
    return demos.with_zero_pairs(nz), {"n_expert_pairs": int(len(x)), "n_zero_pairs": nz}


def _usable(inputs: np.ndarray, min_pairs: int) -> bool:
    """Enough pairs to train on, and some with ``||x|| > 1`` (COIL's Fisher set)."""
    return len(inputs) >= min_pairs and bool(np.any(np.linalg.norm(inputs, axis=1) > 1.0))


def prepare_demonstrations(orbit: Any, config: PipelineConfig, *, data_dir: Path | None = None,
                           progress: bool = True, log: Callable[[str], None] = print) -> tuple[Any, dict[str, Any]]:
    """The training set of one variant and a JSON record of where it came from (``source``,
    ``warnings``, pair counts). See the module docstring for the rules."""
    from learn.demonstrations import load_training_set

    variant = orbit.variant
    data_dir = _data_dir(config, variant) if data_dir is None else Path(data_dir)
    info: dict[str, Any] = {"data_dir": str(data_dir), "warnings": []}
    standin = lambda: standin_demonstrations(orbit, n_ics=config.standin_ics, periods=config.standin_periods,  # noqa: E731
                                             seed=config.seed)
    if config.data_source == "lqr":
        demos, counts = standin()
        info.update(counts, source="lqr-standin")
        info["warnings"].append(f"the training data were labelled by the stand-in LQR expert (learn.experts.lqr_expert), "
                                f"NOT the MPC expert: {counts['n_expert_pairs']} expert pairs + {counts['n_zero_pairs']} zero pairs")
        return demos, info
    from expert.mpc_dataset import generate_dataset, load_dataset
    from expert.mpc import MPCConfig

    if not (data_dir / "manifest.json").exists():
        if not config.allow_partial_data:
            raise FileNotFoundError(f"no expert data set in {data_dir}; generate it with 'fwuav expert dataset "
                                    f"--variant {variant} --n-ics 2000 --seed 0 --target-pairs 1287 --out {data_dir}'")
        ds = None
    else:
        ds = load_dataset(data_dir, orbit=orbit, variant=variant)  # verifies every shard and the orbit
    if ds is not None and not ds.manifest.get("complete", False) and not config.allow_partial_data:
        m = ds.manifest
        mpc = dict(m["mpc"])
        if mpc.get("weights") is not None:
            mpc["weights"] = tuple(mpc["weights"])
        log(f"expert data set {data_dir} is incomplete ({ds.n_pairs} expert pairs of {m.get('target_pairs')}); "
            f"resuming its generation (slow: about 100 s per initial condition per core)")
        generate_dataset(orbit=orbit, n_ics=int(m["n_ics"]), seed=int(m["seed"]), out=data_dir,
                         config=MPCConfig(**mpc), periods=int(m["periods"]), target_pairs=m.get("target_pairs"),
                         n_zero=int(m.get("n_zero_pairs", 300)), workers=config.workers, progress=progress)
        ds = load_dataset(data_dir, orbit=orbit, variant=variant)
        if not ds.manifest.get("complete", False):
            raise RuntimeError(f"expert data set {data_dir} is still incomplete after generation: {ds.manifest.get('note')}")
    if ds is not None and ds.manifest.get("complete", False):
        demos = load_training_set(data_dir)
        info.update(source="committed-complete", n_expert_pairs=int(np.sum(~ds.is_zero)),
                    n_zero_pairs=int(np.sum(ds.is_zero)))
        return demos, info
    # quick/tiny with an incomplete (or absent) data set
    m = ds.manifest if ds is not None else {}
    n_full = int(m.get("target_pairs") or 1287) + int(m.get("n_zero_pairs", 300))
    n_have = 0 if ds is None else int(np.sum(~ds.is_zero))
    incomplete = f"data set incomplete: {n_have} pairs of {n_full}"
    if ds is not None and _usable(ds.inputs[~ds.is_zero], config.min_partial_pairs):
        demos = load_training_set(data_dir)
        nz = _zero_pairs_for(demos.n_expert)
        demos = demos.with_zero_pairs(nz)
        info.update(source="committed-partial", n_expert_pairs=n_have, n_zero_pairs=nz, n_full=n_full)
        info["warnings"].append(f"{incomplete} ({data_dir} is still being generated); trained on the {n_have} finished "
                                f"MPC expert pairs plus {nz} zero pairs in the paper's ratio (300 per 1287); with so few pairs the "
                                f"policies are not expected to stabilise: this report checks the chain, it is not a result")
        return demos, info
    demos, counts = standin()
    info.update(counts, source="lqr-standin", n_full=n_full, n_committed_pairs=n_have)
    info["warnings"].append(f"{incomplete} ({data_dir}; fewer than {config.min_partial_pairs} usable pairs): the quick "
                            f"training data were labelled by the stand-in LQR expert (learn.experts.lqr_expert), NOT the "
                            f"MPC expert: {counts['n_expert_pairs']} expert pairs + {counts['n_zero_pairs']} zero pairs")
    return demos, info


# ----------------------------------------------------------------------------- pipeline ----
@dataclass
class StageRecord:
    """What happened to one stage in this invocation."""

    name: str
    variant: str | None
    status: str  # "run" | "skipped" | "missing"
    wall_s: float
    outputs: dict[str, str] = field(default_factory=dict)


class Pipeline:
    """Runs (or resumes) the pipeline of ``config`` in ``workdir``; see the module docstring."""

    def __init__(self, config: PipelineConfig, workdir: str | os.PathLike[str], *, progress: bool = True,
                 stream: TextIO | None = None) -> None:
        self.config = config
        self.workdir = Path(workdir)
        self.progress = progress
        self.stream = stream if stream is not None else sys.stderr
        self.records: list[StageRecord] = []
        self.warnings: list[str] = []
        self._n_stages = len(config.variants) * (4 + 3 * len(config.methods))
        self._orbits: dict[str, Any] = {}
        self._data_sources: dict[str, str | None] = {}

    # -------------------------------------------------------------------------- plumbing ----
    def log(self, msg: str) -> None:
        print(f"[pipeline] {msg}", file=self.stream, flush=True)

    def _stage_dir(self, variant: str, name: str) -> Path:
        return self.workdir / variant / name

    def _finished(self, variant: str, name: str) -> dict[str, Any] | None:
        p = self._stage_dir(variant, name) / "stage.json"
        if not p.exists():
            return None
        try:
            rec = json.loads(p.read_text())
        except json.JSONDecodeError:
            return None
        if not all((p.parent / f).exists() for f in rec.get("outputs", {})):
            return None
        return rec

    def _stage(self, variant: str, name: str, settings: dict[str, Any], inputs: Mapping[str, dict[str, Any]],
               outputs: tuple[str, ...], fn: Callable[[Path], dict[str, Any] | None]) -> dict[str, Any]:
        """Run ``fn(stage_dir)`` unless a finished stage with the same key exists; returns its record.

        ``inputs`` are the records of the stages read; their output digests enter the key."""
        key_obj = {"stage": name, "variant": variant, "settings": settings,
                   "inputs": {k: v["digests"] for k, v in sorted(inputs.items())}}
        key = _digest(key_obj)
        d = self._stage_dir(variant, name)
        i = len(self.records) + 1
        old = self._finished(variant, name)
        if old is not None and old.get("key") == key:
            self.log(f"({i}/{self._n_stages}) {variant}/{name}: up to date, skipped")
            self.records.append(StageRecord(name, variant, "skipped", 0.0, {f: str(d / f) for f in outputs}))
            return old
        pending = d / "pending.json"
        if d.exists():
            try:
                same = pending.exists() and json.loads(pending.read_text()).get("key") == key
            except (json.JSONDecodeError, AttributeError):
                same = False
            if old is not None or not same:
                shutil.rmtree(d)  # results or partial work of other settings
        d.mkdir(parents=True, exist_ok=True)
        if not pending.exists():
            atomic_write_json(pending, {"key": key, "started_utc": _utc()})
        self.log(f"({i}/{self._n_stages}) {variant}/{name}: running")
        tic = time.perf_counter()
        info = fn(d) or {}
        wall = time.perf_counter() - tic
        missing = [f for f in outputs if not (d / f).exists()]
        if missing:
            raise RuntimeError(f"stage {variant}/{name} finished without writing {missing}")
        rec = {"format": PIPELINE_FORMAT, "stage": name, "variant": variant, "key": key, "settings": settings,
               "outputs": {f: _file_digest(d / f) for f in outputs}, "wall_s": wall, "finished_utc": _utc(),
               "info": _json_ready(info)}
        rec["digests"] = rec["outputs"]
        atomic_write_json(d / "stage.json", rec)
        pending.unlink(missing_ok=True)
        self.log(f"({i}/{self._n_stages}) {variant}/{name}: done in {wall:.1f} s")
        self.records.append(StageRecord(name, variant, "run", wall, {f: str(d / f) for f in outputs}))
        return rec

    # ---------------------------------------------------------------------------- stages ----
    def _orbit_stage(self, variant: str) -> dict[str, Any]:
        from fwuav_drake.orbit import default_orbit, packaged_orbit_path, save_orbit

        c = self.config
        settings = {"solve_orbit": c.solve_orbit, "packaged": None}
        src = packaged_orbit_path("reference" if c.solve_orbit else variant)
        settings["packaged"] = _file_digest(src) if src.exists() else None

        def run(d: Path) -> dict[str, Any]:
            if not c.solve_orbit:
                orbit = default_orbit(variant)
                save_orbit(orbit, d / "orbit.json")
                return {"source": f"shipped orbit fwuav_drake/data/orbits/{variant}.json"}
            from expert.orbit_finder import OrbitSolveOptions, solve_orbit

            sol = solve_orbit(default_orbit("reference"), variant=variant,
                              options=OrbitSolveOptions(solver="newton", formulation="single"))
            if not sol.success:
                raise RuntimeError(f"the {variant} orbit solve failed: {sol.status}")
            save_orbit(sol.orbit, d / "orbit.json")
            return {"source": "re-solved (Newton, single shooting, from the shipped reference orbit)", "status": sol.status}

        return self._stage(variant, "orbit", settings, {}, ("orbit.json",), run)

    def _orthogonality_stage(self, variant: str, orbit_rec: dict[str, Any]) -> dict[str, Any]:
        """The CG4-against-RK4 orthogonality comparison on the variant's orbit (open loop, from its ``X0``)."""
        from fwuav_drake.orthogonality import compare_orthogonality, save_histories

        c = self.config
        settings = {"periods": c.orthogonality_periods, "steps_per_period": 100, "samples_per_period": 10}

        def run(d: Path) -> dict[str, Any]:
            orbit = self._orbit(variant)
            hist, summary = compare_orthogonality(orbit, **settings)
            save_histories(hist, d / "orthogonality.npz", period=orbit.period,
                           steps_per_period=settings["steps_per_period"], samples_per_period=settings["samples_per_period"])
            atomic_write_json(d / "orthogonality.json", _json_ready(summary))
            cg4, rk4 = summary["methods"]["cg4"]["nominal"], summary["methods"]["rk4"]["nominal"]
            return {"cg4_max": cg4["max_error"], "rk4_final": rk4["final_error"],
                    "diverged_in_period": cg4["diverged_in_period"]}

        return self._stage(variant, "orthogonality", settings, {"orbit": orbit_rec},
                           ("orthogonality.npz", "orthogonality.json"), run)

    def _orbit(self, variant: str) -> Any:
        from fwuav_drake.orbit import load_orbit

        if variant not in self._orbits:
            self._orbits[variant] = load_orbit(self.workdir / variant / "orbit" / "orbit.json")
        return self._orbits[variant]

    def _data_stage(self, variant: str, orbit_rec: dict[str, Any]) -> dict[str, Any]:
        from learn.demonstrations import save_demonstrations

        c = self.config
        data_dir = _data_dir(c, variant)
        man = data_dir / "manifest.json"
        committed = None
        if c.data_source == "auto" and man.exists():
            m = json.loads(man.read_text())  # the finished shards decide the data; the loader verifies them
            committed = _digest({"shards": m.get("shards"), "complete": m.get("complete")})
        settings = {"data_source": c.data_source, "data_dir": str(data_dir), "committed": committed,
                    "allow_partial_data": c.allow_partial_data, "min_partial_pairs": c.min_partial_pairs,
                    "seed": c.seed}
        if c.data_source == "lqr" or committed is None or c.allow_partial_data:
            settings.update(standin_ics=c.standin_ics, standin_periods=c.standin_periods)

        def run(d: Path) -> dict[str, Any]:
            demos, info = prepare_demonstrations(self._orbit(variant), c, data_dir=data_dir, progress=self.progress,
                                                 log=self.log)
            save_demonstrations(demos, d / "demonstrations.npz")
            info.update(n_pairs=len(demos), fingerprint=demos.fingerprint)
            atomic_write_json(d / "data.json", _json_ready(info))
            return info

        rec = self._stage(variant, "data", settings, {"orbit": orbit_rec}, ("demonstrations.npz", "data.json"), run)
        self._data_sources[variant] = rec.get("info", {}).get("source")
        for w in rec.get("info", {}).get("warnings", []):
            self._warn(f"{variant}: {w}")
        return rec

    def _expert_kind(self, variant: str) -> str:
        """``"mpc"`` or ``"lqr"``: the DAgger/DART expert of ``variant`` (``"auto"`` resolved by the data source)."""
        if self.config.expert != "auto":
            return self.config.expert
        return "lqr" if self._data_sources.get(variant) == "lqr-standin" else "mpc"

    def _expert(self, orbit: Any, kind: str) -> tuple[Any, Any]:
        """The DAgger/DART expert and the executor to shut down afterwards (or None)."""
        c = self.config
        if kind == "lqr":
            from learn.experts import lqr_expert

            return lqr_expert(orbit), None
        from expert.mpc import MPCConfig
        from expert.expert_policy import ExpertPolicy

        mpc = MPCConfig()
        if c.mpc_steps_per_period is not None:
            mpc = replace(mpc, steps_per_period=c.mpc_steps_per_period)
        if c.mpc_iterations is not None:
            mpc = replace(mpc, major_iterations_limit=c.mpc_iterations)
        executor = None
        if c.workers > 1:
            from concurrent.futures import ProcessPoolExecutor

            from fwuav_drake.processes import exit_with_parent

            executor = ProcessPoolExecutor(max_workers=c.workers, initializer=exit_with_parent)
        return ExpertPolicy(orbit=orbit, config=mpc, executor=executor, seed=c.seed, strict=False), executor

    def _expert_label(self, kind: str) -> str:
        c = self.config
        if kind == "lqr":
            return "stand-in LQR expert (learn.experts.lqr_expert), NOT the MPC"
        if c.mpc_steps_per_period is None and c.mpc_iterations is None:
            return "MPC expert (default settings)"
        return (f"MPC expert at REDUCED settings ({c.mpc_steps_per_period or 100} CG4 steps per period, "
                f"{c.mpc_iterations or 30} SQP iterations)")

    def _train_stage(self, variant: str, method: str, orbit_rec: dict[str, Any], data_rec: dict[str, Any]) -> dict[str, Any]:
        c = self.config
        settings: dict[str, Any] = {"method": method, "seed": c.seed, "epochs": c.epochs}
        if method == "coil":
            settings["iterations"] = c.coil_iterations
        interactive = method in ("dagger", "dart")
        if interactive:
            kind = self._expert_kind(variant)
            settings.update(expert=kind, mpc_steps_per_period=c.mpc_steps_per_period, mpc_iterations=c.mpc_iterations,
                            iterations=c.dagger_iterations if method == "dagger" else c.dart_iterations,
                            directions=c.rollout_directions, periods=c.rollout_periods)

        def run(d: Path) -> dict[str, Any]:
            from learn.algorithms import ALGORITHMS
            from learn.demonstrations import load_demonstrations
            from learn.trainers import BayesianLMTrainer

            orbit = self._orbit(variant)
            demos = load_demonstrations(d.parent / "data" / "demonstrations.npz")
            kw: dict[str, Any] = {"trainer": BayesianLMTrainer(epochs=c.epochs)}
            executor = None
            if method == "coil":
                kw["iterations"] = c.coil_iterations
            if interactive:
                expert, executor = self._expert(orbit, kind)
                kw.update(expert=expert, orbit=orbit)
                its = settings["iterations"]
                if its is not None:
                    kw["iterations"] = its
                if c.rollout_directions is not None:
                    kw["n_directions"] = c.rollout_directions
                if c.rollout_periods is not None:
                    kw["periods"] = c.rollout_periods
            train_kw = {"checkpoint_dir": str(d / "progress")} if interactive else {}
            try:
                policy, history = ALGORITHMS[method](**kw).train(demos, rng=np.random.default_rng(c.seed),
                                                                 progress=self.progress, **train_kw)
            finally:
                if executor is not None:
                    executor.shutdown(cancel_futures=True)
            save_policy(policy, d / "policy.pt")
            final = history.final
            return {"f0_norm": final["f0_norm"], "train_mse": final["train_mse"],
                    "n_pairs": int(final.get("n_pairs_after", final["n_pairs"])), "totals": history.totals,
                    "expert": self._expert_label(kind) if interactive else None}

        return self._stage(variant, f"train-{method}", settings, {"orbit": orbit_rec, "data": data_rec},
                           ("policy.pt",), run)

    def _eval_stage(self, variant: str, method: str, orbit_rec: dict[str, Any], train_rec: dict[str, Any], *,
                    noise: bool) -> dict[str, Any]:
        c = self.config
        n_ics, periods = (c.noise_ics, c.noise_periods) if noise else (c.eval_ics, c.eval_periods)
        settings = {"n_ics": n_ics, "periods": periods, "noise": "radial 1e-3" if noise else None,
                    "seed": c.seed if noise else None}
        out = "noise.npz" if noise else "eval.npz"

        def run(d: Path) -> dict[str, Any]:
            from learn.evaluation import (ClosedLoopConfig, MeasurementNoise, evaluation_initial_conditions,
                                          run_evaluation, summarise_errors)

            orbit = self._orbit(variant)
            policy_path = d.parent / f"train-{method}" / "policy.pt"
            policy = load_policy(policy_path, orbit=orbit)
            ics = evaluation_initial_conditions(orbit).kept_only()
            if n_ics is not None:
                ics = ics.subsample(n_ics)
            cfg = ClosedLoopConfig(periods=periods,
                                   noise=MeasurementNoise(kind="radial", scale=1e-3) if noise else None)
            ident = {"spec": str(policy_path), "sha256": _file_digest(policy_path), "algorithm": method}
            res = run_evaluation(policy, orbit, ics, cfg, policy_id=ident, workers=c.workers, parts_dir=d / "parts",
                                 rng=np.random.default_rng(c.seed) if noise else None, progress=self.progress)
            res.metadata["seed"] = c.seed
            res.save(d / out)
            shutil.rmtree(d / "parts", ignore_errors=True)  # the result file holds every chunk
            s = summarise_errors(res.errors, frequency=orbit.frequency, divergence_threshold=cfg.divergence_threshold)
            return {"n_runs": int(res.errors.shape[0]), "periods": periods, "wall_s": res.metadata["wall_s"],
                    "bound": s.get("bound"), "t_T_periods": s.get("t_T_periods"),
                    "divergence_fraction": s.get("divergence_fraction")}

        return self._stage(variant, f"{'noise' if noise else 'eval'}-{method}", settings,
                           {"orbit": orbit_rec, "policy": train_rec}, (out,), run)

    def _report_stage(self, variant: str, recs: dict[str, dict[str, Any]], force: bool = False) -> dict[str, Any]:
        """The report of one variant from whatever train/eval/noise stages are finished."""
        from learn.report import build_report

        c = self.config
        names = dict((k, n) for n, k in METHODS)
        evaluations, policies, noise = {}, {}, {}
        for n, k in METHODS:
            if k not in c.methods:
                continue
            base = self.workdir / variant
            if f"eval-{k}" in recs:
                evaluations[n] = base / f"eval-{k}" / "eval.npz"
            if f"train-{k}" in recs:
                policies[n] = base / f"train-{k}" / "policy.pt"
            if f"noise-{k}" in recs:
                noise[n] = base / f"noise-{k}" / "noise.npz"
        orth = self.workdir / variant / "orthogonality" / "orthogonality.npz" if "orthogonality" in recs else None
        if not evaluations:
            raise RuntimeError(f"no finished evaluation for the {variant} variant in {self.workdir}: run 'fwuav pipeline' first")
        out = self.workdir / "report" / variant
        trajectory = ("COIL", 8 * 1500) if (c.trajectory and "COIL" in policies) else None
        data_info = recs.get("data", {}).get("info", {})
        warnings = [w for w in self.warnings if w.startswith(f"{variant}:")]
        settings = {"trajectory": trajectory, "config": c.to_dict(), "warnings": warnings}
        t0 = time.perf_counter()
        if out.exists() and force:
            shutil.rmtree(out)
        paths = build_report(out, evaluations={k: str(v) for k, v in evaluations.items()},
                             policies={k: str(v) for k, v in policies.items()},
                             noise={k: str(v) for k, v in noise.items()} or None, trajectory=trajectory,
                             orbit=self._orbit(variant), orthogonality=orth)
        self._annotate(paths["report"], variant, data_info, warnings, recs, names)
        wall = time.perf_counter() - t0
        atomic_write_json(out / "pipeline_stages.json", _json_ready({
            "config": c.to_dict(), "warnings": warnings, "data": data_info,
            "stages": {k: {f: v.get(f) for f in ("key", "wall_s", "finished_utc", "info")} for k, v in recs.items()},
            "settings_digest": _digest(settings)}))
        return {"paths": {k: str(v) for k, v in paths.items()}, "wall_s": wall}

    def _annotate(self, report_md: Path, variant: str, data_info: dict[str, Any], warnings: list[str],
                  recs: dict[str, dict[str, Any]], names: dict[str, str]) -> None:
        """Put the pipeline's warnings at the top of ``report.md`` and its provenance at the end."""
        c = self.config
        text = report_md.read_text()
        head, _, rest = text.partition("\n")
        warn = "".join(f"\n> **WARNING: {w.split(': ', 1)[1]}**\n" for w in warnings)
        mode = {"full": "full run (paper budgets)", "quick": "QUICK run (reduced budgets: NOT the paper's settings)",
                "tiny": "TINY smoke run (stand-in expert, a few pairs and runs: numbers are meaningless)"}[c.mode]
        lines = ["", "## Pipeline", "",
                 f"- Mode: {mode}; seed {c.seed}; generated by `fwuav pipeline` in `{self.workdir}`.",
                 f"- Orbit: {recs.get('orbit', {}).get('info', {}).get('source', '?')}.",
                 f"- Training data: {data_info.get('source', '?')}, {data_info.get('n_pairs', '?')} pairs "
                 f"({data_info.get('n_expert_pairs', '?')} expert + {data_info.get('n_zero_pairs', '?')} zero).",
                 f"- DAgger/DART expert: {self._expert_label(self._expert_kind(variant))}.",
                 f"- Budgets: trainbr {c.epochs} epochs per fit; COIL {c.coil_iterations} iterations; DAgger "
                 f"{c.dagger_iterations or 'default (5)'} / DART {c.dart_iterations or 'default (5)'} iterations, "
                 f"{c.rollout_directions or 'default'} directions, {c.rollout_periods or 'default (5)'} roll-out periods.",
                 f"- Evaluation: {c.eval_ics or 'all 12291'} initial conditions x {c.eval_periods} periods; noise test "
                 f"(radial, 1e-3) {c.noise_ics or 'all 12291'} x {c.noise_periods} periods.",
                 "- Stage wall times [s]: " + ", ".join(f"{k} {v.get('wall_s', 0):.1f}" for k, v in recs.items()) + "."]
        atomic_write_text(report_md, head + "\n" + warn + rest.rstrip("\n") + "\n" + "\n".join(lines) + "\n")

    def _expert_warning(self, variant: str) -> None:
        c = self.config
        if not any(m in c.methods for m in ("dagger", "dart")):
            return
        kind = self._expert_kind(variant)
        if kind == "lqr":
            self._warn(f"{variant}: DAgger and DART query the stand-in LQR expert (learn.experts.lqr_expert), NOT the MPC")
        elif c.mpc_steps_per_period is not None or c.mpc_iterations is not None:
            self._warn(f"{variant}: DAgger and DART query the {self._expert_label(kind)}")

    def _warn(self, msg: str) -> None:
        if msg not in self.warnings:
            self.warnings.append(msg)
            print(f"[pipeline] WARNING: {msg}", file=self.stream, flush=True)

    # ------------------------------------------------------------------------------ runs ----
    def run(self) -> dict[str, Any]:
        """Run every stage (skipping finished ones) and the reports; returns the JSON summary."""
        t0 = time.perf_counter()
        self.workdir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(self.workdir / "pipeline.json", {"format": PIPELINE_FORMAT, "config": self.config.to_dict()})
        reports: dict[str, str] = {}
        c = self.config
        for variant in c.variants:
            recs: dict[str, dict[str, Any]] = {}
            recs["orbit"] = self._orbit_stage(variant)
            recs["data"] = self._data_stage(variant, recs["orbit"])
            self._expert_warning(variant)
            for _, k in METHODS:
                if k in c.methods:
                    recs[f"train-{k}"] = self._train_stage(variant, k, recs["orbit"], recs["data"])
            for _, k in METHODS:
                if k in c.methods:
                    recs[f"eval-{k}"] = self._eval_stage(variant, k, recs["orbit"], recs[f"train-{k}"], noise=False)
            for _, k in METHODS:
                if k in c.methods:
                    recs[f"noise-{k}"] = self._eval_stage(variant, k, recs["orbit"], recs[f"train-{k}"], noise=True)
            try:  # a side figure: its failure must not hold back the comparison report
                recs["orthogonality"] = self._orthogonality_stage(variant, recs["orbit"])
            except Exception as exc:
                self._warn(f"{variant}: the orthogonality stage failed ({type(exc).__name__}: {exc}); "
                           f"the report has no orthogonality figure")
            reports[variant] = self._report_with_stage(variant, recs)
        return self._summary(t0, reports)

    def _report_with_stage(self, variant: str, recs: dict[str, dict[str, Any]]) -> str:
        """The report as a stage: skipped when its inputs and settings are unchanged."""
        c = self.config
        warnings = [w for w in self.warnings if w.startswith(f"{variant}:")]
        settings = {"trajectory": c.trajectory, "warnings": warnings, "mode": c.mode}
        out = self.workdir / "report" / variant
        key = _digest({"settings": settings, "inputs": {k: v["digests"] for k, v in sorted(recs.items())}})
        stamp = out / "report_stage.json"
        i = len(self.records) + 1
        if stamp.exists() and (out / "report.md").exists():
            try:
                if json.loads(stamp.read_text()).get("key") == key:
                    self.log(f"({i}/{self._n_stages}) {variant}/report: up to date, skipped")
                    self.records.append(StageRecord("report", variant, "skipped", 0.0, {"report.md": str(out / "report.md")}))
                    return str(out / "report.md")
            except json.JSONDecodeError:
                pass
        self.log(f"({i}/{self._n_stages}) {variant}/report: running")
        r = self._report_stage(variant, recs, force=True)
        atomic_write_json(stamp, {"key": key, "finished_utc": _utc(), "wall_s": r["wall_s"]})
        self.log(f"({i}/{self._n_stages}) {variant}/report: done in {r['wall_s']:.1f} s -> {r['paths']['report']}")
        self.records.append(StageRecord("report", variant, "run", r["wall_s"], r["paths"]))
        return r["paths"]["report"]

    def report(self) -> dict[str, Any]:
        """Regenerate every variant's report from the finished stages (``fwuav report``). A variant
        without a finished evaluation (a study still running) is skipped with a warning; none at all
        is an error."""
        t0 = time.perf_counter()
        reports = {}
        self._n_stages = len(self.config.variants)
        for variant in self.config.variants:
            recs, unfinished = {}, []
            for name in ["orbit", "data"] + [f"{s}-{k}" for s in ("train", "eval", "noise") for _, k in METHODS
                                             if k in self.config.methods] + ["orthogonality"]:
                rec = self._finished(variant, name)
                if rec is not None:
                    recs[name] = rec
                elif name.startswith(("eval", "train")):
                    unfinished.append(name)
            if "orbit" not in recs or not any(k.startswith("eval-") for k in recs):
                # a study in progress: report the variants that have results, say which have none
                # (one warning for the variant, not one per stage of a report that is not written)
                self._warn(f"{variant}: no finished {'orbit' if 'orbit' not in recs else 'evaluation'} stage "
                           f"in {self.workdir}; no report for this variant")
                continue
            for name in unfinished:
                self._warn(f"{variant}: stage {name} is not finished; the report leaves it out")
            for w in recs.get("data", {}).get("info", {}).get("warnings", []):
                self._warn(f"{variant}: {w}")
            self._data_sources[variant] = recs.get("data", {}).get("info", {}).get("source")
            self._expert_warning(variant)
            i = len(self.records) + 1
            self.log(f"({i}/{self._n_stages}) {variant}/report: running")
            r = self._report_stage(variant, recs, force=True)
            (self.workdir / "report" / variant / "report_stage.json").unlink(missing_ok=True)
            self.records.append(StageRecord("report", variant, "run", r["wall_s"], r["paths"]))
            self.log(f"({i}/{self._n_stages}) {variant}/report: done in {r['wall_s']:.1f} s -> {r['paths']['report']}")
            reports[variant] = r["paths"]["report"]
        if not reports:
            raise RuntimeError(f"{self.workdir} has no finished evaluation for any of {list(self.config.variants)}: "
                               f"run 'fwuav pipeline' first")
        return self._summary(t0, reports)

    def _summary(self, t0: float, reports: dict[str, str]) -> dict[str, Any]:
        return {
            "workdir": str(self.workdir), "mode": self.config.mode, "variants": list(self.config.variants),
            "stages": [{"name": r.name, "variant": r.variant, "status": r.status, "wall_s": round(r.wall_s, 3)}
                       for r in self.records],
            "stages_run": sum(r.status == "run" for r in self.records),
            "stages_skipped": sum(r.status == "skipped" for r in self.records),
            "wall_s": round(time.perf_counter() - t0, 3),
            "report": reports,
            "warnings": list(self.warnings),
        }


def _utc() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def run_pipeline(config: PipelineConfig, workdir: str | os.PathLike[str], *, progress: bool = True,
                 stream: TextIO | None = None) -> dict[str, Any]:
    """Run or resume the pipeline; returns the JSON summary (stages run/skipped, wall times, reports)."""
    return Pipeline(config, workdir, progress=progress, stream=stream).run()


def regenerate_report(workdir: str | os.PathLike[str], *, progress: bool = True,
                      stream: TextIO | None = None) -> dict[str, Any]:
    """Rebuild the reports of ``workdir`` from its finished stages (the configuration of its last run)."""
    p = Path(workdir) / "pipeline.json"
    if not p.exists():
        raise FileNotFoundError(f"{workdir} holds no pipeline run (pipeline.json is missing)")
    try:
        cfg = PipelineConfig.from_dict(json.loads(p.read_text())["config"])
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise ValueError(f"{p} is corrupt: {err}") from None
    return Pipeline(cfg, workdir, progress=progress, stream=stream).report()
