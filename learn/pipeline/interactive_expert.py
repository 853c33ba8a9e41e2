"""The DAgger/DART expert of a pipeline run and the lifetime of the processes that label for it.

The MPC expert (:class:`expert.expert_policy.ExpertPolicy`) labels on a process pool when
``workers > 1``, or on the Dask cluster of ``scheduler``; :func:`interactive_expert` owns that
executor (:func:`fwuav_drake.executors.open_executor`) and shuts it down (cancelling queued labels)
when training ends, also on Ctrl-C or an error. The stand-in LQR expert needs none.
"""
from __future__ import annotations

import contextlib
from dataclasses import replace
from typing import Any, Iterator

from learn.recipes import PAPER, Recipe

from .pipeline_config import PipelineConfig

__all__ = ["interactive_expert", "expert_label", "mpc_config"]


def mpc_config(config: PipelineConfig, recipe: Recipe = PAPER) -> Any:
    """The MPC settings of the expert: :class:`expert.mpc.MPCConfig`'s defaults with the recipe's
    settings and the pipeline's reductions (``mpc_steps_per_period``, ``mpc_iterations``) applied."""
    mpc = recipe.mpc_config()
    if config.mpc_steps_per_period is not None:
        mpc = replace(mpc, steps_per_period=config.mpc_steps_per_period)
    if config.mpc_iterations is not None:
        mpc = replace(mpc, major_iterations_limit=config.mpc_iterations)
    return mpc


@contextlib.contextmanager
def interactive_expert(orbit: Any, kind: str, config: PipelineConfig, *, recipe: Recipe = PAPER,
                       scheduler: str | None = None) -> Iterator[Any]:
    """The expert of ``kind`` (``"lqr"`` or ``"mpc"``) on ``orbit`` under ``recipe``, with its labelling
    processes (``config.workers > 1``) or Dask client (``scheduler``) alive for the ``with`` block.
    The stand-in LQR expert has no MPC settings: a recipe's do not apply to it."""
    if kind == "lqr":
        from learn.experts import lqr_expert

        yield lqr_expert(orbit)
        return
    from expert.expert_policy import ExpertPolicy
    from fwuav_drake.executors import open_executor

    with open_executor(workers=config.workers, scheduler=scheduler) as executor:
        yield ExpertPolicy(orbit=orbit, config=mpc_config(config, recipe), executor=executor, seed=config.seed,
                           strict=False)


def expert_label(kind: str, config: PipelineConfig, recipe: Recipe = PAPER) -> str:
    """How the report names the DAgger/DART expert of ``kind`` under ``recipe``."""
    if kind == "lqr":
        return "stand-in LQR expert (learn.experts.lqr_expert), NOT the MPC"
    own = "".join(f", {k} {v:g}" for k, v in recipe.mpc)  # the recipe's settings
    if config.mpc_steps_per_period is None and config.mpc_iterations is None:
        return f"MPC expert (default settings{own})"
    mpc = mpc_config(config, recipe)
    return (f"MPC expert at REDUCED settings ({mpc.steps_per_period} CG4 steps per period, "
            f"{mpc.major_iterations_limit} SQP iterations{own})")
