"""The pipeline driver: the stages of one variant in order, each through the one
:class:`~learn.pipeline.stage_cache.StageCache`, then the report (``fwuav pipeline``), or the
report alone from the finished stages (``fwuav report``)."""
from __future__ import annotations

import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Mapping, TextIO

import numpy as np

from fwuav_drake.fileio import atomic_write_json, read_json_object
from learn.checkpoints import load_policy, save_policy

from learn.recipes import PAPER, Recipe, get_recipe, record_recipe

from .interactive_expert import expert_label, interactive_expert
from .pipeline_config import METHODS, PIPELINE_FORMAT, PipelineConfig
from .published_report import STAGES_FILE, render_published_report
from .report_text import write_stages_summary
from .progress_checks import prepare_progress, workdir_lock
from .stage_cache import StageCache, digest, file_digest
from .training_data import (built_on_policy, check_recipe_data, check_recipe_methods, coil_sources, coil_stage_inputs,
                            data_manifest, dataset_expert_time, expert_data_dir, prepare_demonstrations, project_path,
                            summed_solve_s)

__all__ = ["Pipeline", "run_pipeline", "regenerate_report"]


def _json_ready(obj: Any) -> Any:
    from learn.evaluation import json_ready

    return json_ready(obj)


def evaluation_set(orbit: Any, n_ics: int | None) -> Any:
    """The kept evaluation initial conditions of ``orbit``, ``n_ics`` of them spread over the set (None: all)."""
    from learn.evaluation import evaluation_initial_conditions

    ics = evaluation_initial_conditions(orbit).kept_only()
    return ics if n_ics is None else ics.subsample(n_ics)


class Pipeline:
    """Runs (or resumes) the pipeline of ``config`` in ``workdir``; see :mod:`learn.pipeline`.

    ``scheduler``: a Dask scheduler address that runs the evaluations, the MPC labels and a resumed
    data-set generation instead of the local processes (``config.workers``). Like ``progress`` it
    decides where the work runs, not its results, so it is not part of the configuration."""

    def __init__(self, config: PipelineConfig, workdir: str | os.PathLike[str], *, progress: bool = True,
                 stream: TextIO | None = None, scheduler: str | None = None) -> None:
        self.config = config
        self.workdir = Path(workdir)
        self.progress = progress
        self.scheduler = scheduler
        self.stream = stream if stream is not None else sys.stderr
        self.warnings: list[str] = []
        self.cache = StageCache(log=self.log, warn=self._warn, root=self.workdir)
        self.recipes: tuple[Recipe, ...] = tuple(get_recipe(r) for r in config.recipes)
        self._methods = [k for _, k in METHODS if k in config.methods]
        self._n_stages = len(config.variants) * (3 + sum(len(r.stages(self._methods)) for r in self.recipes))
        self._orbits: dict[str, Any] = {}
        check_recipe_methods(config, self.recipes)  # before any work: COIL's data may be DAgger's
        self._data_sources: dict[tuple[str, str], str | None] = {}

    @property
    def records(self) -> list[Any]:
        return self.cache.records

    # -------------------------------------------------------------------------- plumbing ----
    def log(self, msg: str) -> None:
        print(f"[pipeline] {msg}", file=self.stream, flush=True)

    def _warn(self, msg: str) -> None:
        if msg not in self.warnings:
            self.warnings.append(msg)
            print(f"[pipeline] WARNING: {msg}", file=self.stream, flush=True)

    def _counter(self) -> str:
        return f"{len(self.records) + 1}/{self._n_stages}"

    def _stage(self, variant: str, name: str, settings: dict[str, Any], inputs: Mapping[str, dict[str, Any]],
               outputs: tuple[str, ...], fn: Any) -> dict[str, Any]:
        """Run ``fn(stage_dir)`` through the cache; ``inputs`` are the records of the stages read."""
        return self.cache.run(variant=variant, name=name, counter=self._counter(),
                              record_dir=self.workdir / variant / name, key=StageCache.key(name, variant, settings, inputs),
                              settings=settings, outputs=outputs, fn=fn)

    def _orbit(self, variant: str) -> Any:
        from fwuav_drake.orbit import load_orbit

        if variant not in self._orbits:
            self._orbits[variant] = load_orbit(self.workdir / variant / "orbit" / "orbit.json")
        return self._orbits[variant]

    def _expert_kind(self, variant: str, recipe: Recipe = PAPER) -> str:
        """``"mpc"`` or ``"lqr"``: the DAgger/DART expert of ``variant`` under ``recipe`` (``"auto"``
        resolved by the data source)."""
        if self.config.expert != "auto":
            return self.config.expert
        return "lqr" if self._data_sources.get((variant, recipe.name)) == "lqr-standin" else "mpc"

    @staticmethod
    def _prefix(variant: str, recipe: Recipe) -> str:
        """``"variant: "`` (the paper's recipe) or ``"variant: [recipe] "``: how a warning starts."""
        return f"{variant}: " if recipe.is_paper else f"{variant}: [{recipe.name}] "

    def _expert_warning(self, variant: str, recipe: Recipe = PAPER) -> None:
        c = self.config
        if not any(m in c.methods for m in ("dagger", "dart")):
            return
        kind, head = self._expert_kind(variant, recipe), self._prefix(variant, recipe)
        if kind == "lqr":
            self._warn(f"{head}DAgger and DART query the stand-in LQR expert (learn.experts.lqr_expert), NOT the MPC"
                       + ("" if not recipe.mpc else ": the recipe's MPC settings do not apply to it"))
        elif c.mpc_steps_per_period is not None or c.mpc_iterations is not None:
            self._warn(f"{head}DAgger and DART query the {expert_label(kind, c, recipe)}")

    # ---------------------------------------------------------------------------- stages ----
    def _orbit_stage(self, variant: str) -> dict[str, Any]:
        from fwuav_drake.orbit import DEFAULT_ORBITS, SHIPPED_ORBITS, save_orbit, shipped_orbit, shipped_orbit_path

        c = self.config
        # the shipped default orbit of the variant (or the one given), or (solve_orbit) the verbatim reference orbit as
        # the finder's initial guess: the guess every shipped orbit was solved from (docs/orbits.md)
        name = "reference-verbatim" if c.solve_orbit else c.orbit or DEFAULT_ORBITS[variant]
        src = shipped_orbit_path(name)
        settings = {"solve_orbit": c.solve_orbit, "packaged": file_digest(src) if src.exists() else None}

        def run(d: Path) -> dict[str, Any]:
            if not c.solve_orbit:
                save_orbit(shipped_orbit(name), d / "orbit.json")
                return {"source": f"shipped orbit fwuav_drake/data/orbits/{SHIPPED_ORBITS[name]}"}
            from expert.orbit_finder import OrbitSolveOptions, solve_orbit

            sol = solve_orbit(shipped_orbit(name), variant=variant,
                              options=OrbitSolveOptions(solver="newton", formulation="single"))
            if not sol.success:
                raise RuntimeError(f"the {variant} orbit solve failed: {sol.status}")
            save_orbit(sol.orbit, d / "orbit.json")
            return {"source": "re-solved (Newton, single shooting, from the shipped verbatim reference orbit)",
                    "status": sol.status}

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

    def _data_stage(self, variant: str, recipe: Recipe, orbit_rec: dict[str, Any], *, edge: bool = False) -> dict[str, Any]:
        """The training data of ``variant`` under ``recipe`` (stage ``data``), or with ``edge`` the
        recipe's edge data set (stage ``edge-data``, the extra COIL data of ``"edge-draws"``)."""
        from learn.demonstrations import save_demonstrations

        c = self.config
        data_dir = expert_data_dir(c, variant, recipe, edge=edge)
        man = data_dir / "manifest.json"
        committed = None
        if c.data_source == "auto" and man.exists():
            m = read_json_object(man, "data-set manifest")  # the finished shards decide the data; the loader verifies them
            committed = digest({"shards": m.get("shards"), "complete": m.get("complete")})
        # keyed by content (the finished shards' digest), never by where the data set lies
        settings = {"data_source": c.data_source, "committed": committed,
                    "allow_partial_data": c.allow_partial_data, "min_partial_pairs": c.min_partial_pairs,
                    "seed": c.seed}
        if c.data_source == "lqr" or committed is None or c.allow_partial_data:
            settings.update(standin_ics=c.standin_ics, standin_periods=c.standin_periods)
        settings.update(recipe.key_settings())

        def run(d: Path) -> dict[str, Any]:
            demos, info = prepare_demonstrations(self._orbit(variant), c, recipe=recipe, data_dir=data_dir,
                                                 progress=self.progress, scheduler=self.scheduler, log=self.log)
            save_demonstrations(demos, d / "demonstrations.npz")
            info.update(n_pairs=len(demos), fingerprint=demos.fingerprint)
            atomic_write_json(d / "data.json", _json_ready(info))
            return info

        rec = self._stage(variant, recipe.stage("edge-data" if edge else "data"), settings, {"orbit": orbit_rec},
                          ("demonstrations.npz", "data.json"), run)
        if edge:
            for w in rec.get("info", {}).get("warnings", []):
                self._warn(f"{self._prefix(variant, recipe)}edge data: {w}")
        else:
            self._note_data(variant, recipe, rec)
        return rec

    def _note_data(self, variant: str, recipe: Recipe, data_rec: Mapping[str, Any]) -> None:
        """Remember the data source of ``variant`` under ``recipe`` (it decides the ``auto`` expert)
        and repeat its warnings."""
        self._data_sources[(variant, recipe.name)] = data_rec.get("info", {}).get("source")
        for w in data_rec.get("info", {}).get("warnings", []):
            self._warn(f"{self._prefix(variant, recipe)}{w}")
        if recipe.mpc and data_rec.get("info", {}).get("source") == "lqr-standin":
            self._warn(f"{self._prefix(variant, recipe)}the stand-in LQR expert labelled this recipe's training data: "
                       f"its MPC settings do not apply to them")

    def _train_stage(self, variant: str, recipe: Recipe, method: str, orbit_rec: dict[str, Any],
                     data_rec: dict[str, Any], coil_inputs: Mapping[str, dict[str, Any]] | None = None) -> dict[str, Any]:
        """One method's policy; ``coil_inputs``: the records of the stages COIL's ``recipe.coil_data``
        reads (``train-dagger``, ``edge-data``)."""
        c = self.config
        settings: dict[str, Any] = {"method": method, "seed": c.seed, "epochs": c.epochs}
        if method == "coil":
            settings["iterations"] = c.coil_iterations
        interactive = method in ("dagger", "dart")
        if interactive:
            kind = self._expert_kind(variant, recipe)
            settings.update(expert=kind, mpc_steps_per_period=c.mpc_steps_per_period, mpc_iterations=c.mpc_iterations,
                            iterations=c.dagger_iterations if method == "dagger" else c.dart_iterations,
                            directions=c.rollout_directions, periods=c.rollout_periods)
        settings.update(recipe.key_settings())

        def run(d: Path) -> dict[str, Any]:
            from learn.demonstrations import load_demonstrations
            from learn.trainers import BayesianLMTrainer

            orbit, variant_dir = self._orbit(variant), self.workdir / variant
            demos = recipe.training_set(method, load_demonstrations(d.parent / "data" / "demonstrations.npz"),
                                        sources=coil_sources(variant_dir, recipe), manifest=data_manifest(data_rec))
            kw: dict[str, Any] = {"trainer": BayesianLMTrainer(epochs=c.epochs)}
            if method == "coil":
                kw["iterations"] = c.coil_iterations
            rng = np.random.default_rng(c.seed)
            main = built_on_policy(variant_dir, recipe, coil_inputs) if method == "coil" else None
            if not interactive:
                policy, history = recipe.learner(method, orbit=orbit, main=main, **kw).train(
                    demos, rng=rng, progress=self.progress)
            else:
                for name, value in (("iterations", settings["iterations"]), ("n_directions", c.rollout_directions),
                                    ("periods", c.rollout_periods)):
                    if value is not None:
                        kw[name] = value
                with interactive_expert(orbit, kind, c, recipe=recipe, scheduler=self.scheduler) as expert:
                    run_learner = recipe.learner(method, orbit=orbit, expert=expert, **kw)
                    self._share_labels(variant, recipe, method, d / "progress", run_learner.progress_identity(demos))
                    policy, history = run_learner.train(
                        demos, rng=rng, progress=self.progress, checkpoint_dir=str(d / "progress"))
            record_recipe(policy, recipe)
            save_policy(policy, d / "policy.pt")
            final = history.final
            return {"f0_norm": final["f0_norm"], "train_mse": final["train_mse"],
                    "n_pairs": int(final.get("n_pairs_after", final["n_pairs"])), "totals": history.totals,
                    "expert": expert_label(kind, c, recipe) if interactive else None}

        inputs = {"orbit": orbit_rec, "data": data_rec, **(coil_inputs or {})}
        return self._stage(variant, recipe.stage(f"train-{method}"), settings, inputs, ("policy.pt",), run)

    def _share_labels(self, variant: str, recipe: Recipe, method: str, progress_dir: Path,
                      identity: dict[str, Any]) -> None:
        """An ensemble recipe's DAgger/DART runs as its ``data_from`` recipe's run does (same expert,
        data and settings): start from that run's progress when it is this run's, so no label is made
        twice; a damaged or foreign progress of its own is dropped (``progress_checks.prepare_progress``)."""
        source = None
        if recipe.ensemble > 1 and recipe.data_from is not None:
            source = self.workdir / variant / get_recipe(recipe.data_from).stage(f"train-{method}") / "progress"
        prepare_progress(progress_dir, identity, source=source, warn=self._warn,
                         log=lambda m: self.log(f"{self._prefix(variant, recipe)}{method}: {m}"))

    def _eval_stage(self, variant: str, recipe: Recipe, method: str, orbit_rec: dict[str, Any],
                    train_rec: dict[str, Any], *, noise: bool) -> dict[str, Any]:
        c = self.config
        n_ics, periods = (c.noise_ics, c.noise_periods) if noise else (c.eval_ics, c.eval_periods)
        settings = {"n_ics": n_ics, "periods": periods, "noise": "radial 1e-3" if noise else None,
                    "seed": c.seed if noise else None, **recipe.key_settings()}
        out = "noise.npz" if noise else "eval.npz"

        def run(d: Path) -> dict[str, Any]:
            from learn.evaluation import ClosedLoopConfig, MeasurementNoise, run_evaluation, summarise_errors

            orbit = self._orbit(variant)
            policy_path = d.parent / f"train-{method}" / "policy.pt"
            policy = load_policy(policy_path, orbit=orbit)
            cfg = ClosedLoopConfig(periods=periods,
                                   noise=MeasurementNoise(kind="radial", scale=1e-3) if noise else None)
            ident = {"spec": policy_path.relative_to(self.workdir).as_posix(), "sha256": file_digest(policy_path),
                     "algorithm": method}  # the work directory's own path is no part of the result
            res = run_evaluation(policy, orbit, evaluation_set(orbit, n_ics), cfg, policy_id=ident, workers=c.workers,
                                 scheduler=self.scheduler, parts_dir=d / "parts",
                                 rng=np.random.default_rng(c.seed) if noise else None, progress=self.progress)
            res.metadata["seed"] = c.seed
            res.save(d / out)
            shutil.rmtree(d / "parts", ignore_errors=True)  # the result file holds every chunk
            s = summarise_errors(res.errors, frequency=orbit.frequency, divergence_threshold=cfg.divergence_threshold)
            return {"n_runs": int(res.errors.shape[0]), "periods": periods, "wall_s": res.metadata["wall_s"],
                    "bound": s.get("bound"), "t_T_periods": s.get("t_T_periods"),
                    "divergence_fraction": s.get("divergence_fraction")}

        return self._stage(variant, recipe.stage(f"{'noise' if noise else 'eval'}-{method}"), settings,
                           {"orbit": orbit_rec, "policy": train_rec}, (out,), run)

    def _report_rows(self, variant: str, recs: Mapping[str, Any]) -> dict[str, dict[str, Path]]:
        """The files of each report row (``"COIL"``, ``"COIL (smooth-expert)"``, in the order of the
        recipes, then of :data:`METHODS`) whose stage finished, by kind (``eval``, ``train``, ``noise``)."""
        base, c = self.workdir / variant, self.config
        rows: dict[str, dict[str, Path]] = {"eval": {}, "train": {}, "noise": {}}
        for recipe in self.recipes:
            for label, k in METHODS:
                for kind, fname in (("eval", "eval.npz"), ("train", "policy.pt"), ("noise", "noise.npz")):
                    stage = recipe.stage(f"{kind}-{k}")
                    if k in c.methods and stage in recs:
                        rows[kind][recipe.row(label)] = base / stage / fname
        return rows

    def _report_stage(self, variant: str, recs: dict[str, dict[str, Any]], *, force: bool) -> dict[str, Any]:
        """The report of one variant from the finished stages ``recs``: a stage like the others (its key
        hashes the settings and the digests of every stage it reads), rebuilt always when ``force``.
        Its record is ``<workdir>/<variant>/report/stage.json``, its outputs ``<workdir>/report/<variant>/``."""
        from learn.evaluation.initial_conditions import DEFAULT_TRAJECTORY_RUN
        from learn.report_data import REPORT_DATA_DIR, compile_report_data, save_report_data

        c = self.config
        base = self.workdir / variant
        picked = self._report_rows(variant, recs)
        if not picked["eval"]:
            raise RuntimeError(f"no finished evaluation for the {variant} variant in {self.workdir}: run 'fwuav pipeline' first")
        orth = base / "orthogonality" / "orthogonality.npz" if "orthogonality" in recs else None
        coil = self.recipes[0].row("COIL")  # the closed-loop figure: COIL of the first recipe
        trajectory = (coil, DEFAULT_TRAJECTORY_RUN) if (c.trajectory and coil in picked["train"]) else None
        data = {r.name: recs.get(r.stage("data"), {}).get("info", {}) for r in self.recipes}
        warnings = [w for w in self.warnings if w.startswith(f"{variant}:")]
        # "layout": the report's files since the report data (report_data/) and the data-set expert column
        settings = {"trajectory": c.trajectory, "warnings": warnings, "mode": c.mode, "layout": 2}
        robust = base / "robustness" / "robustness.json"  # from `fwuav evaluate robustness --out`
        if robust.is_file():
            settings["robustness"] = file_digest(robust)

        def run(out: Path) -> dict[str, Any]:
            orbit = self._orbit(variant)
            times = {r.name: dataset_expert_time(data[r.name]) for r in self.recipes}
            edge_times = {r.name: dataset_expert_time(recs[r.stage("edge-data")].get("info", {}))
                          for r in self.recipes if r.stage("edge-data") in recs}
            extras = {r.row(label): {"dataset_expert_s": summed_solve_s(times[r.name], edge_times.get(r.name)
                                                                         if label == "COIL" else None), "recipe": r.name}
                      for r in self.recipes for label, _ in METHODS}
            section_inputs = {"workdir": project_path(self.workdir), "evaluation_set_size": len(evaluation_set(orbit, None)),
                              "recipes": [{"name": r.name, "expert": expert_label(self._expert_kind(variant, r), c, r),
                                           "expert_time": times[r.name],
                                           **({"edge_expert_time": edge_times[r.name]} if r.name in edge_times else {})}
                                          for r in self.recipes]}
            report_data = compile_report_data(
                evaluations={k: str(v) for k, v in picked["eval"].items()},
                policies={k: str(v) for k, v in picked["train"].items()},
                noise={k: str(v) for k, v in picked["noise"].items()} or None, trajectory=trajectory, orbit=orbit,
                orthogonality=orth, robustness=robust if "robustness" in settings else None, row_extras=extras,
                panel_columns=None if len(self.recipes) == 1 else len(c.methods), extra={"pipeline": section_inputs})
            save_report_data(report_data, out / REPORT_DATA_DIR)
            write_stages_summary(out / STAGES_FILE, c, warnings=warnings, data_info=data[self.recipes[0].name],
                                 recs=recs, trajectory=trajectory)
            paths = render_published_report(out)  # from the saved files alone, as `fwuav report --results` does
            return {"paths": {k: Path(v).relative_to(self.workdir).as_posix() for k, v in paths.items()}}

        return self.cache.run(variant=variant, name="report", counter=self._counter(), record_dir=base / "report",
                              out_dir=self.workdir / "report" / variant,
                              key=StageCache.key("report", variant, settings, recs), settings=settings,
                              outputs=None, fn=run, force=force)

    # ------------------------------------------------------------------------------ runs ----
    def run(self) -> dict[str, Any]:
        """Run every stage (skipping finished ones) and the reports; returns the JSON summary."""
        t0 = time.perf_counter()
        self.workdir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(self.workdir / "pipeline.json", {"format": PIPELINE_FORMAT, "config": self.config.to_dict()})
        reports: dict[str, str] = {}
        c = self.config
        check_recipe_data(self.config, self.recipes)
        for variant in c.variants:
            recs: dict[str, dict[str, Any]] = {}
            recs["orbit"] = self._orbit_stage(variant)
            for r in self.recipes:  # each recipe: its own data set, policies and evaluations, in r.stages order
                names = r.stages(self._methods)
                for i, name in enumerate(names):
                    kind, _, k = name.split("/")[-1].partition("-")
                    if kind in ("data", "edge"):
                        recs[name] = self._data_stage(variant, r, recs["orbit"], edge=kind == "edge")
                        if not names[min(i + 1, len(names) - 1)].split("/")[-1].startswith(("data", "edge-")):
                            self._expert_warning(variant, r)  # after the recipe's data stages
                    elif kind == "train":
                        recs[name] = self._train_stage(variant, r, k, recs["orbit"], recs[r.stage("data")],
                                                       coil_inputs=coil_stage_inputs(r, recs) if k == "coil" else None)
                    else:
                        recs[name] = self._eval_stage(variant, r, k, recs["orbit"], recs[r.stage(f"train-{k}")],
                                                      noise=kind == "noise")
            try:  # a side figure: its failure must not hold back the comparison report
                recs["orthogonality"] = self._orthogonality_stage(variant, recs["orbit"])
            except Exception as exc:
                self._warn(f"{variant}: the orthogonality stage failed ({type(exc).__name__}: {exc}); "
                           f"the report has no orthogonality figure")
            self._report_stage(variant, recs, force=False)
            reports[variant] = self._report_path(variant)
        return self._summary(t0, reports)

    def _report_path(self, variant: str) -> str:
        return str(self.workdir / "report" / variant / "report.md")

    def report(self) -> dict[str, Any]:
        """Regenerate every variant's report from the finished stages (``fwuav report``). A variant
        without a finished evaluation (a study still running) is skipped with a warning; none at all
        is an error. A stage whose outputs fail their recorded SHA-256 counts as unfinished."""
        t0 = time.perf_counter()
        reports = {}
        self._n_stages = len(self.config.variants)
        names = ["orbit"] + [n for r in self.recipes for n in r.stages(self._methods)] + ["orthogonality"]
        for variant in self.config.variants:
            recs, unfinished = {}, []
            for name in names:
                d = self.workdir / variant / name
                rec = self.cache.finished(d, consequence=f"the report leaves {variant}/{name} out (run 'fwuav pipeline')")
                if rec is not None:
                    recs[name] = rec
                elif name.split("/")[-1].startswith(("eval", "train")) or (d / "stage.json").exists():
                    unfinished.append(name)  # not run yet, or its outputs fail the check
            if "orbit" not in recs or not any(k.split("/")[-1].startswith("eval-") for k in recs):
                # a study in progress: report the variants that have results, say which have none
                # (one warning for the variant, not one per stage of a report that is not written)
                self._warn(f"{variant}: no finished {'orbit' if 'orbit' not in recs else 'evaluation'} stage "
                           f"in {self.workdir}; no report for this variant")
                continue
            for name in unfinished:
                self._warn(f"{variant}: stage {name} is not finished; the report leaves it out")
            for r in self.recipes:
                self._note_data(variant, r, recs.get(r.stage("data"), {}))
                self._expert_warning(variant, r)
            self._report_stage(variant, recs, force=True)
            reports[variant] = self._report_path(variant)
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


def run_pipeline(config: PipelineConfig, workdir: str | os.PathLike[str], *, progress: bool = True,
                 stream: TextIO | None = None, scheduler: str | None = None) -> dict[str, Any]:
    """Run or resume the pipeline (on the Dask cluster of ``scheduler`` when given); returns the
    JSON summary (stages run/skipped, wall times, reports)."""
    pipeline = Pipeline(config, workdir, progress=progress, stream=stream, scheduler=scheduler)
    with workdir_lock(pipeline.workdir):
        return pipeline.run()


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
    pipeline = Pipeline(cfg, workdir, progress=progress, stream=stream)
    with workdir_lock(pipeline.workdir):
        return pipeline.report()
