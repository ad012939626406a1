"""Training infrastructure: checkpoints, logging, the training loop pieces the recipes wire."""

from .checkpoint import load_checkpoint, save_checkpoint, write_text_atomic
from .checks import check_train_config, env_config
from .collectors import (
    CollectorError,
    SupervisedCollector,
    make_collector,
    sync_policy,
    worker_seed,
)
from .config import (
    CheckpointConfig,
    CollectorConfig,
    EvalConfig,
    LoggerConfig,
    TrainSchedule,
    store_schemas,
)
from .logging import RunLogger, quiet_storage_init, read_progress
from .metrics import (
    EpisodeTracker,
    final_evaluation,
    rollout_rates,
)
from .replay import sample_batches
from .rewards import LEARNING_REWARD, LeavePenalty
from .rng import rng_state, set_rng_state
from .rundir import claim_run_dir
from .state import TrainingState, resume_run
from .stopping import RunStopped, StopSignals, one_line_errors, stopping

__all__ = [
    "CheckpointConfig",
    "CollectorConfig",
    "EvalConfig",
    "LoggerConfig",
    "TrainSchedule",
    "store_schemas",
    "CollectorError",
    "RunStopped",
    "StopSignals",
    "SupervisedCollector",
    "one_line_errors",
    "stopping",
    "LEARNING_REWARD",
    "LeavePenalty",
    "TrainingState",
    "claim_run_dir",
    "env_config",
    "make_collector",
    "sync_policy",
    "worker_seed",
    "quiet_storage_init",
    "resume_run",
    "write_text_atomic",
    "EpisodeTracker",
    "RunLogger",
    "check_train_config",
    "final_evaluation",
    "load_checkpoint",
    "read_progress",
    "rng_state",
    "rollout_rates",
    "sample_batches",
    "save_checkpoint",
    "set_rng_state",
]
