"""The one-command pipeline: orbit -> expert data -> BC, DAgger, DART, COIL -> evaluation -> report.

A thin orchestrator over the library: the orbit comes from :mod:`fwuav_drake.orbit` (or
:func:`expert.orbit_finder.solve_orbit` on request), the data from :mod:`expert.mpc_dataset` /
:mod:`learn.demonstrations`, training from :mod:`learn.algorithms`, the Monte Carlo from
:mod:`learn.evaluation` and the figures and Table 1 from :func:`learn.report.build_report`.
Nothing here re-implements any of them. One module per job:

* :mod:`.pipeline_config`: :class:`PipelineConfig`, the presets of the modes, the methods.
* :mod:`.stage_cache`: the one stage cache (keys, ``stage.json``, the check of what is reused),
  used by every stage and by the report.
* :mod:`.training_data`: which demonstrations a variant trains on (committed, partial or stand-in).
* :mod:`.interactive_expert`: the DAgger/DART expert and the lifetime of its labelling processes.
* :mod:`.report_text`: the warnings, the "Pipeline" section and ``pipeline_stages.json`` of a report.
* :mod:`.published_report`: the report rendered from its report data and stage records alone
  (the report stage, ``fwuav report --results``).
* :mod:`.driver`: :class:`Pipeline`, the stages in order (``fwuav pipeline``, ``fwuav report``).

Work directory layout (``<workdir>``)::

    pipeline.json                    the configuration of the last run (``fwuav report`` reads it)
    <variant>/<stage>/stage.json     a finished stage: its key, outputs and their SHA-256, wall time
    <variant>/<stage>/pending.json   a stage that was started and not finished (partial work inside)
    <variant>/orbit/orbit.json
    <variant>/data/demonstrations.npz, data.json
    <variant>/train-<method>/policy.pt        (DAgger/DART: progress/ holds finished iterations)
    <variant>/eval-<method>/eval.npz          (parts/ holds finished chunks while it runs)
    <variant>/noise-<method>/noise.npz
    <variant>/report/stage.json      the report stage's record (its outputs are the folder below)
    <variant>/<recipe>/<stage>/      the stages of a recipe other than the paper's (data, train-*, eval-*, noise-*)
    report/<variant>/report.md, results.json, pipeline_stages.json, report_data/, performance.png, ...

Resuming. A stage's key is the SHA-256 of its own settings and of the output digests of the
stages it reads. A stage whose ``stage.json`` holds the same key and whose outputs still have the
recorded SHA-256 is skipped; otherwise it runs (after clearing partial work made under another
key), and a changed or missing output is named in a warning. Outputs are written atomically by the
library functions and ``stage.json`` last, so Ctrl-C or SIGTERM at any moment keeps every finished
stage, and the DAgger/DART iterations and evaluation chunks already finished inside the
interrupted stage.
"""
from __future__ import annotations

from .driver import Pipeline, regenerate_report, run_pipeline
from .pipeline_config import METHODS, PIPELINE_FORMAT, PRESETS, PipelineConfig
from .training_data import REPO_DATA, prepare_demonstrations, standin_demonstrations

__all__ = ["PipelineConfig", "Pipeline", "run_pipeline", "regenerate_report", "METHODS", "PRESETS",
           "prepare_demonstrations", "standin_demonstrations", "REPO_DATA", "PIPELINE_FORMAT"]
