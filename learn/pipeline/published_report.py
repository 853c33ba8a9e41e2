"""The pipeline's published report folder (``<workdir>/report/<variant>/``, committed as
``docs/results/<dir>/``) and how it is rendered.

The report stage writes the compact report data (``report_data/``, :mod:`learn.report_data`: error
statistics instead of the 20 MB error matrices, the noise distributions, the table entries, the
closed-loop trajectory, the orthogonality histories, and the inputs of the "Pipeline" section)
and ``pipeline_stages.json``, and then renders the figures, ``report.md`` and ``results.json``
from those two alone (:func:`render_published_report`). ``fwuav report --results DIR`` runs the
same rendering on a committed folder, so its report comes back byte for byte without the stage
cache.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from learn.recipes import get_recipe

from .pipeline_config import PipelineConfig
from .report_text import annotate_report, pipeline_section

__all__ = ["render_published_report", "read_published_report", "STAGES_FILE"]

#: The stage records next to a published report (:func:`learn.pipeline.report_text.stages_summary`).
STAGES_FILE = "pipeline_stages.json"


def read_published_report(results_dir: str | os.PathLike[str]) -> tuple[Any, dict[str, Any], PipelineConfig]:
    """``(report data, stage records, configuration)`` of the published folder ``results_dir``; a
    folder without ``pipeline_stages.json``, report data not written by the pipeline or a corrupt
    stage file is refused in one line."""
    from learn.report_data import REPORT_DATA_DIR, load_report_data

    results = Path(results_dir)
    stages_file = results / STAGES_FILE
    if not stages_file.is_file():
        raise FileNotFoundError(f"{results} is no published pipeline report ({STAGES_FILE} is missing)")
    data = load_report_data(results / REPORT_DATA_DIR)
    if data.extra.get("pipeline") is None:
        raise ValueError(f"{results / REPORT_DATA_DIR} was not written by the pipeline (no section inputs)")
    try:
        stages = json.loads(stages_file.read_text(encoding="utf-8"))
        config = PipelineConfig.from_dict(stages["config"])
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, AttributeError) as err:
        raise ValueError(f"{stages_file} is corrupt: {err}") from None
    return data, stages, config


def render_published_report(results_dir: str | os.PathLike[str], out_dir: str | os.PathLike[str] | None = None
                            ) -> dict[str, Path]:
    """Write the figures, ``report.md`` and ``results.json`` of the published folder ``results_dir``
    from its ``report_data/`` and ``pipeline_stages.json`` into ``out_dir`` (default: the folder
    itself); returns the paths written."""
    from learn.report import write_report_data
    from learn.report_data import REPORT_DATA_DIR

    results = Path(results_dir)
    out = results if out_dir is None else Path(out_dir)
    data, stages, config = read_published_report(results)
    try:  # every input checked before anything is written
        section, warnings = _section(config, stages, data.extra["pipeline"])
    except (KeyError, TypeError, AttributeError, IndexError) as err:
        raise ValueError(f"{results / STAGES_FILE} or {results / REPORT_DATA_DIR} is malformed "
                         f"({type(err).__name__}: {err})") from None
    paths = write_report_data(out, data)
    annotate_report(paths["report"], warnings=warnings, section=section)
    return paths


def _section(config: PipelineConfig, stages: dict[str, Any], section_inputs: dict[str, Any]) -> tuple[Any, list[str]]:
    """The report's "Pipeline" section and warnings from the stage records and the section inputs."""
    recipes = []
    for r in section_inputs["recipes"]:
        recipe = get_recipe(r["name"])
        info = dict(stages["stages"].get(recipe.stage("data"), {}).get("info", {}))
        info = dict(info, expert_time=r["expert_time"])
        if "edge_expert_time" in r:  # COIL's extra data set (recipe.coil_data "edge-draws")
            info["edge"] = dict(stages["stages"].get(recipe.stage("edge-data"), {}).get("info", {}),
                                expert_time=r["edge_expert_time"])
        recipes.append((recipe, info, r["expert"]))
    first_data = stages["stages"].get(recipes[0][0].stage("data"), {}).get("info", {})
    section = pipeline_section(config, workdir=section_inputs["workdir"], recs=stages["stages"], data_info=first_data,
                               expert=recipes[0][2], recipes=recipes,
                               evaluation_set_size=int(section_inputs["evaluation_set_size"]),
                               runs=section_inputs.get("runs"))
    return section, [str(w) for w in stages["warnings"]]
