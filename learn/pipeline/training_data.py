"""The pipeline's training data: which demonstrations a variant trains on, and where they came from.

The committed data set ``data/expert/<variant>/`` is used when complete. When it is not: the full
pipeline resumes generating it (:func:`expert.mpc_dataset.generate_dataset` with the arguments
recorded in its manifest); ``--quick`` uses the expert pairs finished so far (with a loud warning in
the output and the report) plus zero pairs in the set's own ratio (its manifest's ``n_zero_pairs``
per ``target_pairs``: 300 per 1287 for the committed sets), or, if fewer than ``min_partial_pairs``
usable pairs exist, a small data set labelled by the stand-in LQR expert
(:func:`learn.experts.lqr_expert`), said explicitly in the report.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from fwuav_drake.fileio import read_json_object
from learn.recipes import COIL_DATA_STAGES, PAPER, Recipe, check_dataset_recipe, check_edge_dataset, get_recipe

from learn.demonstrations import project_path, resolve_project_path
from learn.recipe_learner import PAPER_EXPERT_PAIRS, dataset_size as _set_size, zero_pairs_for

from .pipeline_config import PipelineConfig

__all__ = ["REPO_DATA", "PAPER_EXPERT_PAIRS", "prepare_demonstrations", "standin_demonstrations", "coil_stage_inputs",
           "coil_sources", "data_manifest", "built_on_policy", "project_path", "resolve_project_path",
           "check_recipe_data", "check_recipe_methods", "summed_solve_s",
           "expert_data_dir", "zero_pairs_for", "dataset_expert_time", "missing_dataset"]

#: The committed expert data sets (``data/expert/<variant>``) of a source checkout.
REPO_DATA = Path(__file__).resolve().parents[2] / "data" / "expert"


def expert_data_dir(config: PipelineConfig, variant: str, recipe: Recipe = PAPER, *, edge: bool = False) -> Path:
    """The expert data-set directory of ``variant`` under ``recipe``: for the paper's recipe
    ``config.data_dir`` or ``data/expert/<variant>``; for another recipe
    ``<config.data_dir or data/expert>/<variant>-<recipe>``; with ``edge`` the recipe's edge data set
    ``<...>/<data set>-edge`` (:meth:`learn.recipes.Recipe.edge_data_name`)."""
    if edge or not recipe.is_paper:
        name = recipe.edge_data_name(variant) if edge else recipe.data_name(variant)
        return (REPO_DATA if config.data_dir is None else Path(config.data_dir)) / name
    if config.data_dir is None:
        return REPO_DATA / variant
    p = Path(config.data_dir)
    # one directory per variant when several run: DIR/<variant> if it exists, else DIR itself
    return p / variant if (p / variant / "manifest.json").exists() else p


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
    nz = zero_pairs_for(len(x))
    return demos.with_zero_pairs(nz), {"n_expert_pairs": int(len(x)), "n_zero_pairs": nz}


def _usable(inputs: np.ndarray, min_pairs: int) -> bool:
    """Enough pairs to train on, and some with ``||x|| > 1`` (COIL's Fisher set)."""
    return len(inputs) >= min_pairs and bool(np.any(np.linalg.norm(inputs, axis=1) > 1.0))


def missing_dataset(variant: str, recipe: Recipe, data_dir: Path, *, edge: bool = False) -> FileNotFoundError:
    """The error of a full run without its data set (``edge``: its edge data set): it names the
    command that makes it."""
    from expert.mpc_dataset import N_ZERO_PAIRS
    from learn.recipes import EDGE_MAX_INITIAL_ERROR

    size = f" --target-pairs {recipe.dataset_value('target_pairs', PAPER_EXPERT_PAIRS)}"
    n_zero = recipe.dataset_value("n_zero", N_ZERO_PAIRS)
    if n_zero != N_ZERO_PAIRS:
        size += f" --n-zero {n_zero}"
    if edge:
        size += f" --max-initial-error {EDGE_MAX_INITIAL_ERROR:g}"
    return FileNotFoundError(f"no expert data set in {data_dir}; generate it with 'fwuav expert dataset "
                             f"--variant {variant} --n-ics 2000 --seed 0{size}{recipe.dataset_flags()} --out {data_dir}'")


def prepare_demonstrations(orbit: Any, config: PipelineConfig, *, recipe: Recipe = PAPER, data_dir: Path | None = None,
                           progress: bool = True, log: Callable[[str], None] = print,
                           scheduler: str | None = None) -> tuple[Any, dict[str, Any]]:
    """The training set of one variant under ``recipe`` and a JSON record of where it came from
    (``source``, ``warnings``, pair counts). See the module docstring for the rules. ``scheduler``:
    a Dask scheduler for a resumed generation (else ``config.workers`` local processes)."""
    from learn.demonstrations import load_training_set

    variant = orbit.variant
    data_dir = expert_data_dir(config, variant, recipe) if data_dir is None else Path(data_dir)
    info: dict[str, Any] = {"data_dir": project_path(data_dir), "warnings": []}
    standin = lambda: standin_demonstrations(orbit, n_ics=config.standin_ics, periods=config.standin_periods,  # noqa: E731
                                             seed=config.seed)
    if config.data_source == "lqr":
        demos, counts = standin()
        info.update(counts, source="lqr-standin")
        info["warnings"].append(f"the training data were labelled by the stand-in LQR expert (learn.experts.lqr_expert), "
                                f"NOT the MPC expert: {counts['n_expert_pairs']} expert pairs + {counts['n_zero_pairs']} zero pairs")
        return demos, info
    from expert.mpc import MPCConfig
    from expert.mpc_dataset import generate_dataset, load_dataset

    if not (data_dir / "manifest.json").exists():
        if not config.allow_partial_data:
            raise missing_dataset(variant, recipe, data_dir)
        ds = None
    else:
        ds = load_dataset(data_dir, orbit=orbit, variant=variant)  # verifies every shard and the orbit
        check_dataset_recipe(ds.manifest, recipe, data_dir)
    if ds is not None and not ds.manifest.get("complete", False) and not config.allow_partial_data:
        m = ds.manifest
        mpc = dict(m["mpc"])
        if mpc.get("weights") is not None:
            mpc["weights"] = tuple(mpc["weights"])
        log(f"expert data set {data_dir} is incomplete ({ds.n_pairs} expert pairs of {m.get('target_pairs')}); "
            f"resuming its generation (slow: about 100 s per initial condition per core)")
        generate_dataset(orbit=orbit, n_ics=int(m["n_ics"]), seed=int(m["seed"]), out=data_dir,
                         config=MPCConfig(**mpc), periods=int(m["periods"]), target_pairs=m.get("target_pairs"),
                         n_zero=_set_size(m)[1], workers=config.workers, scheduler=scheduler,
                         progress=progress, max_initial_error=m.get("max_initial_error"))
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
    n_set, n_zero = _set_size(m)
    n_full = n_set + n_zero
    n_have = 0 if ds is None else int(np.sum(~ds.is_zero))
    incomplete = f"data set incomplete: {n_have} pairs of {n_full}"
    if ds is not None and _usable(ds.inputs[~ds.is_zero], config.min_partial_pairs):
        demos = load_training_set(data_dir)
        nz = zero_pairs_for(demos.n_expert, m)
        demos = demos.with_zero_pairs(nz)
        info.update(source="committed-partial", n_expert_pairs=n_have, n_zero_pairs=nz, n_full=n_full)
        info["warnings"].append(f"{incomplete} ({info['data_dir']} is still being generated); trained on the {n_have} finished "
                                f"MPC expert pairs plus {nz} zero pairs in the set's ratio ({n_zero} per {n_set}); with so "
                                f"few pairs the policies are not expected to stabilise: this report checks the chain, it is "
                                f"not a result")
        return demos, info
    demos, counts = standin()
    info.update(counts, source="lqr-standin", n_full=n_full, n_committed_pairs=n_have)
    info["warnings"].append(f"{incomplete} ({info['data_dir']}; fewer than {config.min_partial_pairs} usable pairs): the quick "
                            f"training data were labelled by the stand-in LQR expert (learn.experts.lqr_expert), NOT the "
                            f"MPC expert: {counts['n_expert_pairs']} expert pairs + {counts['n_zero_pairs']} zero pairs")
    return demos, info


def check_recipe_methods(config: PipelineConfig, recipes: tuple[Recipe, ...]) -> None:
    """Refuse (one line) a recipe that cannot train in this run (:meth:`learn.recipes.Recipe.check_methods`)."""
    for i, recipe in enumerate(recipes):
        recipe.check_methods(config.methods, [r.name for r in recipes[:i]])


def check_recipe_data(config: PipelineConfig, recipes: tuple[Recipe, ...]) -> None:
    """Before any stage: every recipe's committed data set (and edge data set) must have been made
    with the recipe's MPC settings (read from its manifest, not trusted from the directory name),
    and a full run needs every data set it trains on."""
    if config.data_source != "auto":
        return
    for variant in config.variants:
        for recipe in recipes:
            for edge in (False, True) if recipe.uses_edge_data else (False,):
                man = expert_data_dir(config, variant, recipe, edge=edge) / "manifest.json"
                if man.exists():
                    m = read_json_object(man, "data-set manifest")
                    check_dataset_recipe(m, recipe, man.parent)
                    if edge:
                        check_edge_dataset(m, man.parent)
                elif not config.allow_partial_data:
                    raise missing_dataset(variant, recipe, man.parent, edge=edge)


def coil_stage_inputs(recipe: Recipe, recs: Mapping[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """The records of the stages COIL reads under ``recipe.coil_data`` (DAgger trains before COIL);
    for a recipe built on another's COIL, that recipe's and its COIL (``main``)."""
    if recipe.builds_on is None:
        return {s: recs[recipe.stage(s)] for s in recipe.coil_input_stages}
    base = get_recipe(recipe.builds_on)
    return {**{s: recs[base.stage(s)] for s in base.coil_input_stages}, "main": recs[base.stage("train-coil")]}


#: The file (or folder) of each COIL data source's stage (:data:`learn.recipes.COIL_DATA_STAGES`).
COIL_SOURCE_FILES: dict[str, str] = {"dagger-aggregate": "progress", "edge-draws": "demonstrations.npz"}


def coil_sources(variant_dir: Path, recipe: Recipe) -> dict[str, Path]:
    """Where the pipeline keeps each source of ``recipe``'s COIL training set (``variant_dir``: the
    pipeline's folder of one variant): the stages of the recipe it builds on, else its own."""
    base = recipe.trained_on()
    return {k: variant_dir / base.stage(COIL_DATA_STAGES[k]) / COIL_SOURCE_FILES[k] for k in base.coil_data}


def data_manifest(data_rec: Mapping[str, Any]) -> dict[str, Any] | None:
    """The manifest of the expert data set a data stage read (its record ``data_rec``), or None."""
    data_dir = data_rec.get("info", {}).get("data_dir")
    man_path = resolve_project_path(str(data_dir or "")) / "manifest.json"
    return read_json_object(man_path, "data-set manifest") if data_dir and man_path.is_file() else None


def built_on_policy(variant_dir: Path, recipe: Recipe, coil_inputs: Mapping[str, Mapping[str, Any]] | None) -> Any:
    """The trained COIL policy of the recipe ``recipe`` builds on (None when it builds on none):
    ``<variant_dir>/<base>/train-coil/policy.pt``, refused in one line if it is a link or its SHA-256
    is not the one its stage recorded (``coil_inputs["main"]``)."""
    if recipe.builds_on is None:
        return None
    from learn.checkpoints import load_policy

    from .stage_cache import file_digest

    path = variant_dir / get_recipe(recipe.builds_on).stage("train-coil") / "policy.pt"
    recorded = ((coil_inputs or {}).get("main") or {}).get("outputs", {}).get("policy.pt")
    if path.is_symlink() or not path.is_file():
        raise FileNotFoundError(f"{path}: the COIL that recipe {recipe.name!r} builds on is missing or a link")
    if recorded is None or file_digest(path) != recorded:
        raise ValueError(f"{path} is not the policy its stage recorded (SHA-256 differs): run 'fwuav pipeline' again")
    return load_policy(path)


def dataset_expert_time(data_info: Mapping[str, Any]) -> dict[str, Any] | None:
    """The MPC time that made a variant's training data (``data_info``: the data stage's record):
    ``solve_s``, the sum of the per-solve wall times recorded in the data set's shards (every solve
    of every finished run, also the rejected ones and the runs past the target; single-core
    seconds: the generation runs them on several processes at once), and ``n_solves``. None for
    the stand-in LQR data, which no MPC labelled. The shards record each solve's time; the
    manifest and ``summary.json`` record only the median, so the sum is read from the shards."""
    if not str(data_info.get("source", "")).startswith("committed"):
        return None
    from expert.mpc_dataset import load_dataset

    ds = load_dataset(resolve_project_path(data_info["data_dir"]))
    return {"solve_s": float(np.sum(ds.run_solve_s)), "n_solves": int(ds.run_solve_s.size)}


def summed_solve_s(*times: Mapping[str, Any] | None) -> float | None:
    """The summed MPC solve time [s] of the data sets a row trained on (:func:`dataset_expert_time`
    records; None when no MPC made the first)."""
    if not times or times[0] is None:
        return None
    return float(sum(t["solve_s"] for t in times if t is not None))
