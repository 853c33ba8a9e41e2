"""Closed-loop Monte-Carlo evaluation of hover policies (the paper's comparison).

* :mod:`.initial_conditions`: the 19500-candidate / 12291-kept evaluation set.
* :mod:`.closed_loop`: the batched evaluator of one batch (``evaluate_batch``, resumable from a checkpoint).
* :mod:`.runner`: whole evaluation sets (``run_evaluation``): chunks, a process pool, resume; ``EvaluationResult``.
* :mod:`.trajectory`: one closed-loop run recorded at every step (``simulate_closed_loop``).
* :mod:`.metrics`: ultimate bound ``b``, ``t_T``, the envelope ``e0 exp(-gamma k)``, divergence
  fraction, noise-test distribution; pure functions of the error matrix.
* measurement noise on the policy input: :mod:`fwuav_drake.measurement_noise` (re-exported here).
* one closed-loop period: :mod:`fwuav_drake.closed_loop_period` (the evaluator's loop calls it).
* :mod:`.control`: policies (zero, linear); the slope post-processing is :mod:`fwuav_drake.slope_policies`'.
* :mod:`.envelope`: the envelope study's orbits, tests, compact data and report (its stages:
  :mod:`learn.pipeline.envelope_study`).
"""
from fwuav_drake.measurement_noise import MeasurementNoise

from .closed_loop import STATUS_NAMES, BatchResult, ClosedLoopConfig, evaluate_batch
from .control import LinearPolicy, ZeroPolicy, clip_slopes, postprocess_slopes, project_zero_sum, slope_bound
from .initial_conditions import EVALUATION_SCALES, InitialConditions, evaluation_initial_conditions
from .metrics import (
    Envelope,
    UltimateBound,
    divergence_fraction,
    error_distribution,
    fit_envelope,
    json_ready,
    summarise_errors,
    time_to_bound,
    ultimate_bound,
)
from .runner import EvaluationResult, run_evaluation
from .trajectory import ClosedLoopTrajectory, simulate_closed_loop

__all__ = [
    "STATUS_NAMES", "BatchResult", "ClosedLoopConfig", "ClosedLoopTrajectory", "EvaluationResult",
    "evaluate_batch", "run_evaluation", "simulate_closed_loop",
    "LinearPolicy", "ZeroPolicy", "clip_slopes", "postprocess_slopes", "project_zero_sum", "slope_bound",
    "EVALUATION_SCALES", "InitialConditions", "evaluation_initial_conditions",
    "Envelope", "UltimateBound", "divergence_fraction", "error_distribution", "fit_envelope", "json_ready",
    "summarise_errors", "time_to_bound", "ultimate_bound",
    "MeasurementNoise",
]  # fmt: skip
