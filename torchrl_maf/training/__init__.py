"""Training infrastructure: checkpoints, logging, the training loop pieces the recipes wire."""

from .checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from .checks import check_train_config
from .components import (
    ALGORITHMS,
    FILTERS,
    IdentityFilter,
    check_algorithm,
    escape_as,
    make_filter,
    make_lagrange,
    make_loss,
    make_networks,
)
from .logging import RunLogger, read_progress
from .metrics import (
    EpisodeTracker,
    final_evaluation,
    penalise_leaving,
    penalise_timeout,
    rollout_rates,
)
from .pretrained import export_policy, list_pretrained, load_policy, load_pretrained_policy

__all__ = [
    "ALGORITHMS",
    "FILTERS",
    "EpisodeTracker",
    "IdentityFilter",
    "RunLogger",
    "check_algorithm",
    "check_train_config",
    "export_policy",
    "final_evaluation",
    "list_pretrained",
    "load_checkpoint",
    "load_policy",
    "load_pretrained_policy",
    "escape_as",
    "make_filter",
    "make_lagrange",
    "make_loss",
    "make_networks",
    "penalise_leaving",
    "penalise_timeout",
    "read_progress",
    "rng_state",
    "rollout_rates",
    "save_checkpoint",
    "set_rng_state",
]
