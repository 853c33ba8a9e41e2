"""The pipeline's COIL of a ``lead_head`` recipe (:attr:`learn.recipes.Recipe.lead_head`): the
method's fit completed by a head for the leading consequence direction (:mod:`learn.lead_direction`),
from scratch or on the trained COIL of the recipe it builds on (re-verified before it is read)."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np

from learn.recipes import Recipe, get_recipe

from .stage_cache import file_digest

__all__ = ["built_on_policy", "train_lead_head"]


def built_on_policy(variant_dir: Path, recipe: Recipe, coil_inputs: Mapping[str, Mapping[str, Any]] | None) -> Any:
    """The trained COIL policy of the recipe ``recipe`` builds on (None when it builds on none):
    ``<variant_dir>/<base>/train-coil/policy.pt``, refused in one line if it is a link or its SHA-256
    is not the one its stage recorded (``coil_inputs["main"]``)."""
    if recipe.builds_on is None:
        return None
    from learn.checkpoints import load_policy

    path = variant_dir / get_recipe(recipe.builds_on).stage("train-coil") / "policy.pt"
    recorded = ((coil_inputs or {}).get("main") or {}).get("outputs", {}).get("policy.pt")
    if path.is_symlink() or not path.is_file():
        raise FileNotFoundError(f"{path}: the COIL that recipe {recipe.name!r} builds on is missing or a link")
    if recorded is None or file_digest(path) != recorded:
        raise ValueError(f"{path} is not the policy its stage recorded (SHA-256 differs): run 'fwuav pipeline' again")
    return load_policy(path)


def train_lead_head(learner: Any, orbit: Any, demonstrations: Any, *, rng: np.random.Generator, progress: bool,
                    main: Any = None) -> tuple[Any, Any]:
    """``(policy, history)`` of ``learner`` completed by a lead-direction head at ``orbit``: trains both,
    or with ``main`` (the built-on policy, trained on ``demonstrations`` with the same seed) the head only."""
    from learn.lead_direction import LeadDirectionHeadLearner, leading_consequence_direction

    head = LeadDirectionHeadLearner(learner=learner, lead=leading_consequence_direction(orbit))
    if main is None:
        return head.train(demonstrations, rng=rng, progress=progress)
    return head.attach(main, demonstrations, rng=rng, progress=progress)
