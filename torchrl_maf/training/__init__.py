"""Training infrastructure: checkpoints, logging, the training loop pieces the recipes wire."""

from .checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from .checks import check_train_config
from .logging import RunLogger, read_progress
from .metrics import (
    EpisodeTracker,
    final_evaluation,
    rollout_rates,
)
from .rewards import LEARNING_REWARD, LeavePenalty
from .state import TrainingState

__all__ = [
    "LEARNING_REWARD",
    "LeavePenalty",
    "TrainingState",
    "EpisodeTracker",
    "RunLogger",
    "check_train_config",
    "final_evaluation",
    "load_checkpoint",
    "read_progress",
    "rng_state",
    "rollout_rates",
    "save_checkpoint",
    "set_rng_state",
]
