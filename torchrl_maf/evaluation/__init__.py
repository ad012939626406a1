"""The evaluation protocol, the method registry, tables and figures (see docs/evaluation.md)."""

from .methods import METHODS, available_methods, register_method, resolve_method
from .paired import paired_difference, per_run_rates
from .protocol import evaluate
from .result import EPISODE_KEYS, FORMAT, OUTCOME_KEYS, EvaluationResult
from .stats import episode_outcomes, wilson_interval

__all__ = [
    "EPISODE_KEYS",
    "EvaluationResult",
    "episode_outcomes",
    "FORMAT",
    "METHODS",
    "OUTCOME_KEYS",
    "available_methods",
    "evaluate",
    "paired_difference",
    "per_run_rates",
    "register_method",
    "resolve_method",
    "wilson_interval",
]
