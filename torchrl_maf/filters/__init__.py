"""Action filters as swappable TensorDictModules: identity, projection and MAF-Net.

Every filter reads ``("agents", "action")``, ``("agents", "action_mask")`` and
``("agents", "observation")``, keeps the incoming action as ``("agents", "action_raw")`` and
writes the filtered one to ``("agents", "action")``; see docs/filters.md.

Example:
    >>> from torchrl_maf.envs import StormAirspaceEnv
    >>> from torchrl_maf.filters import make_filter
    >>> env = StormAirspaceEnv(num_envs=2, seed=0)
    >>> td = env.reset()
    >>> td["agents", "action"] = torch.zeros(2, 8, 1)
    >>> td = make_filter("maf")(td)
    >>> sorted(k for k in td["agents"].keys() if k.startswith("action"))
    ['action', 'action_mask', 'action_raw']
"""

import torch  # noqa: F401  (used by the doctest above)

from .base import ActionFilter, IdentityFilter, ProjectionFilter
from .geometry import (
    ACTION_KEY,
    MASK_KEY,
    OBSERVATION_KEY,
    RAW_ACTION_KEY,
    bin_window,
    candidate_bin,
    filter_targets,
)
from .mafnet import DEFAULT_CHECKPOINT, VARIANTS, MAFNet, load_checkpoint, save_checkpoint
from .registry import FILTERS, filter_options, make_filter, register_filter

__all__ = [
    "ACTION_KEY",
    "MASK_KEY",
    "OBSERVATION_KEY",
    "RAW_ACTION_KEY",
    "ActionFilter",
    "IdentityFilter",
    "ProjectionFilter",
    "MAFNet",
    "VARIANTS",
    "DEFAULT_CHECKPOINT",
    "FILTERS",
    "filter_options",
    "make_filter",
    "register_filter",
    "candidate_bin",
    "bin_window",
    "filter_targets",
    "load_checkpoint",
    "save_checkpoint",
]
