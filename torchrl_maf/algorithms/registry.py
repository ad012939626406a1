"""Algorithm families by name, and their configs in hydra's ConfigStore.

A family is an :class:`~torchrl_maf.algorithms.Algorithm` subclass with its typed config,
registered where it is defined with the :func:`register_family` decorator;
``algorithm.family`` in a config picks it. :func:`store_configs` puts every family's config
schema (``algorithm/<family>_schema``), every registered algorithm without a yaml file
(``algorithm/<name>``) and every registered filter (``filter/<name>``, its options from the
factory's keyword defaults) into hydra's ConfigStore, so ``algorithm=NAME`` and
``filter=NAME`` compose for anything registered in the running process.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict
from typing import Any

from hydra.core.config_store import ConfigStore

from torchrl_maf.filters import FILTERS, filter_options  # (re-exported: older imports)

from .base import Algorithm, AlgorithmConfig

__all__ = [
    "FAMILIES",
    "ALGORITHMS",
    "algorithm_config",
    "filter_options",
    "make_algorithm",
    "register_algorithm",
    "register_family",
    "store_configs",
]

#: family name -> Algorithm subclass (``algorithm.family``); filled by :func:`register_family`
#: as each family's module is imported (the package imports the shipped ones)
FAMILIES: dict[str, type[Algorithm]] = {}
#: algorithm name -> its config, for algorithms registered from code (no yaml file); the
#: shipped ones are yaml files under recipes/conf/algorithm/
ALGORITHMS: dict[str, AlgorithmConfig] = {}

# factory keyword arguments that are wiring, not options a config sets


def register_family(name: str, *, overwrite: bool = False):
    """Class decorator: make ``algorithm.family=name`` build the decorated Algorithm subclass.

    Raises:
        ValueError: ``name`` is another class's family (and not ``overwrite``), or the class
            is no Algorithm.

    Example:
        >>> from torchrl_maf.algorithms import DDPGLagrangian
        >>> @register_family("doc_ddpg", overwrite=True)
        ... class DocDDPG(DDPGLagrangian):
        ...     pass
        >>> FAMILIES.pop("doc_ddpg") is DocDDPG
        True
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"family name {name!r} is invalid: expected a non-empty string")

    def decorate(cls: type[Algorithm]) -> type[Algorithm]:
        if not (isinstance(cls, type) and issubclass(cls, Algorithm)):
            raise ValueError(f"{cls!r} for family {name!r} is not an Algorithm subclass")
        if name in FAMILIES and FAMILIES[name] is not cls and not overwrite:
            raise ValueError(f"family {name!r} is already {FAMILIES[name].__name__}")
        FAMILIES[name] = cls
        return cls

    return decorate


def register_algorithm(
    name: str,
    cls: type[Algorithm],
    *,
    config: AlgorithmConfig | None = None,
    overwrite: bool = False,
) -> None:
    """Make ``algorithm=name`` train ``cls`` (with ``config``, default ``cls.config_class``'s
    defaults); its family is registered too. Call before composing the recipe's config.

    Raises:
        ValueError: ``name`` is taken (and not ``overwrite``), or ``cls`` is no Algorithm.

    Example:
        >>> from torchrl_maf.algorithms import DDPGLagrangian, DDPGLagrangianConfig
        >>> register_algorithm("iddpg_cost", DDPGLagrangian, config=DDPGLagrangianConfig(
        ...     name="iddpg_cost", cost_critic=True), overwrite=True)
        >>> ALGORITHMS["iddpg_cost"].cost_critic  # store_configs() makes it algorithm=iddpg_cost
        True
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"algorithm name {name!r} is invalid: expected a non-empty string")
    if not (isinstance(cls, type) and issubclass(cls, Algorithm)):
        raise ValueError(f"{cls!r} for algorithm {name!r} is not an Algorithm subclass")
    if name in ALGORITHMS and not overwrite:
        raise ValueError(f"algorithm {name!r} is already registered; pass overwrite=True")
    family = getattr(config, "family", None) or name
    register_family(family, overwrite=overwrite)(cls)
    if config is None:
        config = cls.config_class(name=name, family=family)
    ALGORITHMS[name] = config


def algorithm_config(values: Mapping[str, Any] | AlgorithmConfig) -> AlgorithmConfig:
    """The typed config of an ``algorithm`` node: the one place algorithm settings are checked.

    Raises:
        ValueError: an unknown family or key, or a value its config rejects.
    """
    if isinstance(values, AlgorithmConfig):
        return values
    family = values.get("family")
    if family not in FAMILIES:
        raise ValueError(f"algorithm.family={family!r} is invalid; allowed: {sorted(FAMILIES)}")
    return FAMILIES[family].config_class.from_mapping(values)


def make_algorithm(config: Mapping[str, Any] | AlgorithmConfig, **kwargs) -> Algorithm:
    """Build the algorithm of ``config`` (see :class:`~torchrl_maf.algorithms.Algorithm` for
    ``kwargs``: ``env``, ``filter``, ``schedule``, ``network``, ``cost_limit``)."""
    cfg = algorithm_config(config)
    return FAMILIES[cfg.family](cfg, **kwargs)


def store_configs() -> None:
    """Put the families' schemas, the registered algorithms and the registered filters into
    hydra's ConfigStore (idempotent; call again after registering more)."""
    cs = ConfigStore.instance()
    for family, cls in FAMILIES.items():
        cs.store(group="algorithm", name=f"{family}_schema", node=cls.config_class)
    for name, cfg in ALGORITHMS.items():
        node = {"defaults": [{"/filter@_global_.filter": "identity"}, "_self_"], **asdict(cfg)}
        cs.store(group="algorithm", name=name, node=node)
    for name in FILTERS:
        cs.store(group="filter", name=name, node={"name": name, **filter_options(name)})
