"""What a recipe trains, assembled once (:meth:`learn.recipes.Recipe.learner`,
:meth:`~learn.recipes.Recipe.training_set`): the method's learner with the recipe's size, ensemble
and lead-direction head, and COIL's training set from the sources the recipe names. The pipeline
and ``fwuav train --recipe`` both call these, so a recipe is one definition and no branch elsewhere.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

__all__ = ["INTERACTIVE", "PAPER_EXPERT_PAIRS", "recipe_learner", "coil_training_set", "HeadOnMain", "dataset_size",
           "zero_pairs_for"]

#: The learners that query an expert during training (their runs keep their own size in an ensemble).
INTERACTIVE = ("dagger", "dart")

#: Expert pairs of the paper's data set (``reference_learning.md``: N = 1287 expert + 300 zero pairs);
#: the ``--target-pairs`` of the committed sets, and the ratio of a set with no manifest to say otherwise.
PAPER_EXPERT_PAIRS = 1287


def dataset_size(manifest: Mapping[str, Any]) -> tuple[int, int]:
    """(expert pairs, zero pairs) a complete set of ``manifest`` holds (the paper's when it does not say)."""
    from expert.mpc_dataset import N_ZERO_PAIRS

    return int(manifest.get("target_pairs") or PAPER_EXPERT_PAIRS), int(manifest.get("n_zero_pairs", N_ZERO_PAIRS))


def zero_pairs_for(n_expert: int, manifest: Mapping[str, Any] | None = None) -> int:
    """Zero pairs for ``n_expert`` expert pairs in the ratio of the complete set (``manifest``; None:
    the paper's 300 per 1287), at least one."""
    n_set, n_zero = dataset_size(manifest or {})
    return max(1, int(round(n_expert * n_zero / n_set)))


class HeadOnMain:
    """A lead-direction head fitted onto a trained main policy (``main``, trained on the same data
    with the same seed): :meth:`train` fits the head only and merges it exactly."""

    def __init__(self, *, head: Any, main: Any) -> None:
        self.head, self.main, self.name = head, main, head.name

    def hyperparameters(self) -> dict[str, Any]:
        return self.head.hyperparameters()

    def train(self, demonstrations: Any, *, rng: np.random.Generator, progress: bool = True) -> tuple[Any, Any]:
        return self.head.attach(self.main, demonstrations, rng=rng, progress=progress)


def recipe_learner(recipe: Any, method: str, *, orbit: Any, main: Any = None,
                   adapt: Callable[[Any], Any] | None = None, settings: Mapping[str, Any]) -> Any:
    """The learner of ``method`` under ``recipe`` (see :meth:`learn.recipes.Recipe.learner`)."""
    from learn.algorithms import ALGORITHMS

    if method not in ALGORITHMS:
        raise ValueError(f"unknown method {method!r} (known: {', '.join(ALGORITHMS)})")
    interactive = method in INTERACTIVE
    kw = dict(settings, orbit=orbit) if interactive else dict(settings)  # DAgger/DART roll out on the orbit
    if recipe.hidden is not None and not (interactive and recipe.ensemble > 1):
        if kw.get("hidden", recipe.hidden) != recipe.hidden:
            raise ValueError(f"recipe {recipe.name!r} sets {recipe.hidden} hidden units, not {kw['hidden']}")
        kw["hidden"] = recipe.hidden
    learner = ALGORITHMS[method](**kw)
    if adapt is not None:
        learner = adapt(learner)
    if recipe.ensemble > 1:
        from learn.ensemble import EnsembleLearner

        learner = EnsembleLearner(learner=learner, members=recipe.ensemble,
                                  member_hidden=recipe.hidden if interactive else None)
    if main is not None and not recipe.lead_head:
        raise ValueError(f"recipe {recipe.name!r} builds on no trained policy")
    if recipe.lead_head:
        from learn.lead_direction import LeadDirectionHeadLearner, leading_consequence_direction

        learner = LeadDirectionHeadLearner(learner=learner, lead=leading_consequence_direction(orbit))
        if main is not None:
            learner = HeadOnMain(head=learner, main=main)
    return learner


def coil_training_set(recipe: Any, demos: Any, *, sources: Mapping[str, Any],
                      manifest: Mapping[str, Any] | None = None) -> Any:
    """COIL's training set under ``recipe.coil_data``: the data set ``demos`` or, with
    ``"dagger-aggregate"`` (``sources`` value: a DAgger progress directory), the DAgger run's
    aggregated data (re-verified against its ``progress.json``), then with ``"edge-draws"`` (a
    demonstrations file or an expert data-set directory) the edge draws' expert pairs; expert pairs in
    that order, then zero pairs in the data set's ratio (``manifest``; None: 300 per 1287)."""
    from learn.demonstrations import Demonstrations, load_training_set
    from learn.learning_progress import aggregated_demonstrations

    parts, names = [demos], ["data set"]
    if "dagger-aggregate" in recipe.coil_data:
        parts, names = [aggregated_demonstrations(Path(sources["dagger-aggregate"]))], ["DAgger aggregate"]
    if "edge-draws" in recipe.coil_data:
        parts.append(load_training_set(Path(sources["edge-draws"])))
        names.append("edge draws")
    if len({p.n_inputs for p in parts}) != 1:
        raise ValueError(f"COIL's training sets ({', '.join(names)}) have different input sizes")
    keep = [~p.is_zero_pair for p in parts]
    x = np.concatenate([p.inputs[k] for p, k in zip(parts, keep)])
    y = np.concatenate([p.targets[k] for p, k in zip(parts, keep)])
    meta = dict(parts[0].metadata, union_of=names)
    return Demonstrations(inputs=x, targets=y, metadata=meta).with_zero_pairs(zero_pairs_for(len(x), manifest))
