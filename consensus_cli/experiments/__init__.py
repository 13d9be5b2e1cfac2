"""Experiment pipeline: TOML recipes, their end-to-end execution with a resumable ledger, and the report.

    from consensus_cli.experiments import load_recipe, run_recipe
    outcomes = run_recipe(load_recipe("recipes/quickstart.toml"), "runs/quickstart")
"""

from consensus_cli.experiments.pipeline import run_recipe
from consensus_cli.experiments.recipe import Recipe, load_recipe, parse_recipe
from consensus_cli.experiments.report import write_report

__all__ = ["Recipe", "load_recipe", "parse_recipe", "run_recipe", "write_report"]
