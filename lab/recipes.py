"""Recipes that were measured and not adopted (``lab/NOTES.md``). They join the recipe table only
when :func:`register_lab_recipes` is called (``fwuav lab pipeline`` does), so the shipped table
(:data:`learn.recipes.RECIPES`) stays what the results use.

* ``smooth-4x-data``: ``smooth-expert`` with four times the paper's demonstrations (5148 expert
  pairs + 1200 zero pairs, the paper's ratio, draws and seed: its first 1287 pairs are the
  smooth-expert set's), tried for the reference variant; measured worse there than the 1287 pairs
  (``lab/NOTES.md``, "More demonstrations"). Its data set left the repository (git history keeps
  it); ``fwuav expert dataset`` remakes it with the command the pipeline names.
"""
from __future__ import annotations

from dataclasses import replace

import learn.recipes
from learn.recipes import SMOOTH_EXPERT, Recipe, register_recipe

__all__ = ["SMOOTH_4X_DATA", "LAB_RECIPES", "register_lab_recipes"]

SMOOTH_4X_DATA = replace(
    SMOOTH_EXPERT, name="smooth-4x-data", dataset=(("target_pairs", 5148), ("n_zero", 1200)),
    summary="the smooth-expert recipe with four times the paper's demonstrations (5148 expert + 1200 zero pairs, the "
            "paper's draws and seed: its first 1287 pairs are the smooth-expert set's); algorithms and budgets the paper's")

LAB_RECIPES: tuple[Recipe, ...] = (SMOOTH_4X_DATA,)


def register_lab_recipes() -> None:
    """Add the lab's recipes to :data:`learn.recipes.RECIPES` (once; again is a no-op)."""
    for r in LAB_RECIPES:
        if r.name not in learn.recipes.RECIPES:
            register_recipe(r)
