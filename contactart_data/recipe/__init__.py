"""Recipes and `contactart run`: the whole pipeline from one YAML file."""

from __future__ import annotations

from contactart_data.recipe.run import RecipeError, RunSummary, load_recipe, run_recipe

__all__ = ["RecipeError", "RunSummary", "load_recipe", "run_recipe"]
