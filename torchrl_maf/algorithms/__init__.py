"""Algorithms as units: a typed config and a class per family, registered by name.

The recipe (recipes/train.py) asks :func:`make_algorithm` for the loss, optimisers, policies
and update step; adding an algorithm is one file with an :class:`Algorithm` subclass (a
variant of a family overrides its build hooks) and its config, registered with
:func:`register_family`, plus :func:`register_algorithm` or a yaml file under
recipes/conf/algorithm/ naming its ``family``. See docs/architecture.md.

Example:
    >>> from torchrl_maf.algorithms import algorithm_config
    >>> cfg = algorithm_config({"name": "iddpg_maf", "family": "ddpg", "cost_critic": True})
    >>> cfg.share_params, cfg.lagrange.type
    (True, 'dual')
"""

from .base import Algorithm, AlgorithmConfig, ScheduleConfig
from .ddpg import DDPGLagrangian, DDPGLagrangianConfig, LagrangeConfig, make_lagrange, make_networks
from .registry import (
    ALGORITHMS,
    FAMILIES,
    algorithm_config,
    filter_options,
    make_algorithm,
    register_algorithm,
    register_family,
    store_configs,
)
from .rule_residual import RuleResidualConfig, RuleResidualDDPG

__all__ = [
    "ALGORITHMS",
    "FAMILIES",
    "Algorithm",
    "AlgorithmConfig",
    "DDPGLagrangian",
    "DDPGLagrangianConfig",
    "LagrangeConfig",
    "RuleResidualConfig",
    "RuleResidualDDPG",
    "ScheduleConfig",
    "algorithm_config",
    "filter_options",
    "make_algorithm",
    "make_lagrange",
    "make_networks",
    "register_algorithm",
    "register_family",
    "store_configs",
]
