"""One table from two pipeline runs: the rows of a run over more recipes added to a published report.

A published report (``docs/results/<variant>/``: ``report_data/`` and ``pipeline_stages.json``,
:mod:`learn.pipeline.published_report`) is one ``fwuav pipeline`` run. A recipe left out of that run
is added by running the pipeline for it alone, with the same configuration otherwise, and merging
the two folders (``fwuav report --results DIR --add-run <workdir>/report/<variant>``):

- the two runs must be the same run but for their recipes (mode, seed, budgets, data source,
  expert, evaluation and noise-test sizes, methods: every setting but ``recipes``, ``workers`` and
  ``trajectory``), on the same orbit (the orbit stage's key); their recipes must be disjoint, and a
  stage both made (the orbit, the orthogonality figure) must have the same key in both;
- stage keys are content hashes that do not depend on which other recipes ran, so the merged
  ``pipeline_stages.json`` is the record a single run over the union of the recipes makes
  (``tests/test_report_stage_keys.py`` recomputes every key of it from its configuration);
- rows, noise rows, stages and the "Pipeline" section's recipes follow the recipes' order
  (:data:`learn.recipes.RECIPES`); the closed-loop trajectory, the orthogonality histories, the
  robustness table and the panel layout stay the base report's; the section names both work
  directories.

Nothing is written before every check has passed; the figures, ``report.md`` and ``results.json``
are then rendered from the merged folder (:func:`render_published_report`).
"""
from __future__ import annotations

import os
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any, Mapping

from fwuav_drake.fileio import atomic_write_bytes, atomic_write_json

from learn.recipes import RECIPES, get_recipe
from learn.report import method_of_row

from .pipeline_config import PipelineConfig
from .published_report import STAGES_FILE, read_published_report, render_published_report
from .report_text import stages_summary

__all__ = ["merge_published_reports", "MERGE_IGNORED_SETTINGS"]

#: Settings two merged runs may differ in: what they ran, how many processes, the trajectory figure
#: (the base report's is kept).
MERGE_IGNORED_SETTINGS = ("recipes", "workers", "trajectory")
#: Stages every run makes once, whatever its recipes.
_SHARED_STAGES = ("orbit", "orthogonality")


def _read(folder: Path) -> tuple[Any, dict[str, Any], PipelineConfig]:
    data, stages, config = read_published_report(folder)
    if not isinstance(stages.get("stages"), dict) or not isinstance(stages.get("warnings"), list):
        raise ValueError(f"{folder / STAGES_FILE} is corrupt: it records no stages or warnings")
    return data, stages, config


def _recipe_of_stage(name: str) -> str | None:
    """The recipe a stage belongs to (None: a stage every run shares)."""
    if name in _SHARED_STAGES:
        return None
    head, sep, _ = name.partition("/")
    return head if sep else "paper"


def _recipe_of_row(name: str) -> str:
    """``"COIL (smooth-expert)"`` -> ``smooth-expert``; ``"COIL"`` -> ``paper`` (the inverse of
    :meth:`learn.recipes.Recipe.row`, whose method part is :func:`learn.report.method_of_row`)."""
    rest = name[len(method_of_row(name)):]
    return rest[2:-1] if rest.startswith(" (") and rest.endswith(")") else "paper"


def _settings(config: PipelineConfig) -> dict[str, Any]:
    """The run's settings with the data directory as the pipeline resolves it: none given is the
    project's ``data/expert`` (:func:`learn.pipeline.training_data.expert_data_dir`)."""
    from learn.demonstrations import project_path, resolve_project_path

    from .training_data import REPO_DATA

    d = config.to_dict()
    d["data_dir"] = project_path(REPO_DATA if d.get("data_dir") is None else resolve_project_path(d["data_dir"]))
    return d


def _check_same_run(base: PipelineConfig, added: PipelineConfig, base_stages: Mapping[str, Any],
                    added_stages: Mapping[str, Any], where: tuple[Path, Path]) -> None:
    a, b = _settings(base), _settings(added)
    keys = (set(a) | set(b)) - set(MERGE_IGNORED_SETTINGS)
    differ = sorted(k for k in keys if a.get(k) != b.get(k))
    if differ:
        k = differ[0]
        raise ValueError(f"{where[1]} is another run's report than {where[0]}'s: setting {k!r} is {b.get(k)!r} "
                         f"there and {a.get(k)!r} here (only {', '.join(MERGE_IGNORED_SETTINGS)} may differ)")
    both = sorted(set(base.recipes) & set(added.recipes))
    if both:
        raise ValueError(f"recipe {both[0]!r} is in both {where[0]} and {where[1]}: a report holds each recipe once")
    for s in _SHARED_STAGES:
        ka, kb = base_stages.get(s, {}).get("key"), added_stages.get(s, {}).get("key")
        if ka is not None and kb is not None and ka != kb:
            raise ValueError(f"the {s} stage of {where[1]} ({kb[:12]}) is not the one of {where[0]} ({ka[:12]}): "
                             f"the runs flew another orbit or setting")
    if "orbit" not in base_stages or "orbit" not in added_stages:
        raise ValueError("both runs must record their orbit stage")


def _ordered(names: list[str], recipe_of: Any, order: list[str]) -> list[str]:
    """``names`` grouped by recipe in ``order``, each group in its given order (stable)."""
    rank = {r: i for i, r in enumerate(order)}
    return sorted(names, key=lambda n: rank[recipe_of(n)])


def merge_published_reports(base_dir: str | os.PathLike[str], added_dir: str | os.PathLike[str],
                            out_dir: str | os.PathLike[str] | None = None) -> dict[str, Path]:
    """Add the rows of the published pipeline report ``added_dir`` (another run's recipes) to the one
    of ``base_dir`` and render the merged report into ``out_dir`` (default: ``base_dir`` itself);
    returns the paths written. See the module docstring for what is refused."""
    from learn.report_data import REPORT_DATA_DIR, save_report_data

    base, added = Path(base_dir), Path(added_dir)
    if base.resolve() == added.resolve():
        raise ValueError(f"{added} is the report it would be added to")
    data_a, stages_a, config_a = _read(base)
    data_b, stages_b, config_b = _read(added)
    if data_a.variant != data_b.variant or data_a.frequency != data_b.frequency:
        raise ValueError(f"{added} is a report of the {data_b.variant!r} variant at {data_b.frequency} Hz, "
                         f"{base} of {data_a.variant!r} at {data_a.frequency} Hz")
    _check_same_run(config_a, config_b, stages_a["stages"], stages_b["stages"], (base, added))
    order = [r for r in RECIPES if r in set(config_a.recipes) | set(config_b.recipes)]
    for r in order:
        get_recipe(r)

    methods = {**data_a.methods, **data_b.methods}
    noise = {**(data_a.noise or {}), **(data_b.noise or {})}
    for name in list(methods) + list(noise):
        if _recipe_of_row(name) not in order:
            raise ValueError(f"row {name!r} belongs to no recipe of either run")
    section_a, section_b = data_a.extra["pipeline"], data_b.extra["pipeline"]
    if section_a["evaluation_set_size"] != section_b["evaluation_set_size"]:
        raise ValueError(f"{added} evaluated {section_b['evaluation_set_size']} initial conditions, "
                         f"{base} {section_a['evaluation_set_size']}")
    by_name = {r["name"]: r for r in (*section_a["recipes"], *section_b["recipes"])}
    runs = [*(section_a.get("runs") or [{"workdir": section_a["workdir"], "recipes": list(config_a.recipes)}]),
            *(section_b.get("runs") or [{"workdir": section_b["workdir"], "recipes": list(config_b.recipes)}])]
    section = {**section_a, "recipes": [by_name[r] for r in order], "runs": runs}
    merged_data = replace(data_a, methods={n: methods[n] for n in _ordered(list(methods), _recipe_of_row, order)},
                          noise={n: noise[n] for n in _ordered(list(noise), _recipe_of_row, order)} or None,
                          extra={**data_a.extra, "pipeline": section})

    recs_a, recs_b = stages_a["stages"], stages_b["stages"]
    own = {**{k: v for k, v in recs_b.items() if k not in _SHARED_STAGES}, **recs_a}
    stage_order = ["orbit", *_ordered([k for k in own if k not in _SHARED_STAGES],
                                      _recipe_of_stage, order), *(["orthogonality"] if "orthogonality" in own else [])]
    recs = {k: own[k] for k in stage_order if k in own}
    config = replace(config_a, recipes=tuple(order))
    trajectory = (data_a.trajectory_label, data_a.trajectory_run)
    summary = stages_summary(config, warnings=list(dict.fromkeys([*stages_a["warnings"], *stages_b["warnings"]])),
                             data_info=stages_a["data"], recs=recs,
                             trajectory=None if data_a.trajectory is None else trajectory)

    out = base if out_dir is None else Path(out_dir)
    target = out / REPORT_DATA_DIR
    if target.is_symlink() or (out / STAGES_FILE).is_symlink():
        raise ValueError(f"{target} or {out / STAGES_FILE} is a symbolic link: the merge writes no file through a link")
    with tempfile.TemporaryDirectory(prefix="fwuav-merge-") as tmp:  # both inputs read in full before writing
        staged = Path(tmp)
        save_report_data(merged_data, staged / REPORT_DATA_DIR)
        atomic_write_json(staged / STAGES_FILE, summary)
        render_published_report(staged, staged)  # every input checked and rendered once before the real write
        target.mkdir(parents=True, exist_ok=True)
        written = {f.name for f in (staged / REPORT_DATA_DIR).iterdir()}
        for name in sorted(written):
            atomic_write_bytes(target / name, (staged / REPORT_DATA_DIR / name).read_bytes())
        for stale in target.iterdir():
            if stale.name not in written:
                stale.unlink()
        atomic_write_bytes(out / STAGES_FILE, (staged / STAGES_FILE).read_bytes())
    return render_published_report(out, out)
