"""Evaluation on the tabletop suite and its LIBERO-Plus-style perturbation axes (see docs/eval.md)."""

from worldpilot.eval.report import comparison_table, wilson
from worldpilot.eval.suite import EvalRun, evaluate, merge

__all__ = ["EvalRun", "comparison_table", "evaluate", "merge", "wilson"]
