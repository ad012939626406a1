"""Validation of the whole training config, before the first frame is collected.

Every value ``torchrl-maf train`` reads is checked here, evaluation and checkpoint settings
included, so a typo costs one line on stderr instead of a run: ``eval.final_runs=-3`` used to
be rejected only after eleven minutes of training. The ranges are stated once, as data, by the
typed config groups of :mod:`torchrl_maf.training.config`, which check themselves when built;
what is left here is what spans groups or needs the machine (the device, the filters, the
simulator's own validation of the env block).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from storm_airspace import AirspaceConfig

from torchrl_maf.algorithms import algorithm_config
from torchrl_maf.envs import make_config
from torchrl_maf.filters import filter_options
from torchrl_maf.policies import resolve_device

from .collectors import check_collector
from .config import (
    COST_MEASURES,
    NETWORK_KEYS,
    RUN_KEYS,
    CheckpointConfig,
    CollectorConfig,
    EvalConfig,
    LoggerConfig,
    TrainSchedule,
    check_values,
    integer,
)

__all__ = ["COST_MEASURES", "check_train_config", "default_filter", "env_config", "run_name"]


def check_train_config(cfg: Mapping[str, Any]) -> None:
    """Raise a one-line ``ValueError`` naming the first invalid value of a training config.

    The groups are checked in this order (so the first error is the same whichever
    group a user looks at first): schedule, algorithm and cost, filter and network, the
    run's own keys, collector, eval, checkpoint and run folder, logger, env.

    Args:
        cfg: the composed config of ``recipes/conf/train.yaml`` (a DictConfig or a plain dict).

    Example:
        >>> check_train_config({"schedule": {"n_envs": 0}})
        Traceback (most recent call last):
        ...
        ValueError: schedule.n_envs=0 is invalid: expected an integer >= 1
    """
    cfg = _plain(cfg)
    schedule = TrainSchedule.from_mapping(cfg.get("schedule"))
    algorithm_config(cfg["algorithm"])  # the algorithm family's own checks
    check_values(cfg, RUN_KEYS, names=("cost_limit", "cost_measure"))
    _check_filter(cfg)
    check_values(cfg.get("network", {}), NETWORK_KEYS, "network")
    own = ("train_escape", "progress_bar", "figures", "leave_penalty", "seed", "torch_threads")
    check_values(cfg, RUN_KEYS, names=own)
    device = resolve_device(cfg.get("device", "cpu"))
    col = CollectorConfig.from_mapping(cfg.get("collector"))
    check_collector(workers=col.workers, backend=col.backend, n_envs=schedule.n_envs,
                    sync=col.sync, timeout=col.timeout)  # fmt: skip
    if device.type != "cpu" and (col.workers > 1 or col.backend != "local"):
        raise ValueError(
            f"device={cfg.get('device')!r} with collector.workers={col.workers} "
            f"(backend {col.backend!r}) is not supported: collecting workers fly on the "
            "CPU; use collector.workers=1 or device=cpu"
        )
    EvalConfig.from_mapping(cfg.get("eval"))
    CheckpointConfig.from_mapping(cfg.get("checkpoint"))
    check_values(cfg, RUN_KEYS, names=("stop_after", "resume", "run_dir"))
    LoggerConfig.from_mapping(cfg.get("logger"))
    _check_env(cfg)


def _check_filter(cfg: Mapping[str, Any]) -> None:
    filt = dict(cfg.get("filter") or {})
    known = filter_options(filt.get("name"))  # a ValueError names the registered filters
    unknown = sorted(set(filt) - {"name"} - set(known))
    if unknown:
        raise ValueError(
            f"filter {filt['name']!r} has no option(s) {unknown}; its options: {sorted(known)}"
        )


def _check_env(cfg: Mapping[str, Any]) -> None:
    env = cfg["env"]
    integer(1, nullable=True).validate("env.n_aircraft", env.get("n_aircraft"))
    overrides = env.get("overrides") or {}
    if not isinstance(overrides, Mapping):
        raise ValueError(
            f"env.overrides={overrides!r} is invalid: expected a mapping of AirspaceConfig fields"
        )
    try:
        env_config(cfg)  # the simulator's own validation, with its words
    except (TypeError, KeyError) as err:
        raise ValueError(f"env: {err}") from None


def env_config(cfg: Mapping[str, Any]) -> AirspaceConfig:
    """The AirspaceConfig of a training config's ``env`` block (preset, aircraft count,
    overrides of any other field).

    Example:
        >>> env_config({"env": {"preset": "paper-n4", "n_aircraft": 3}}).n_aircraft
        3
    """
    env = _plain(cfg)["env"]
    over = dict(env.get("overrides") or {})
    if env.get("n_aircraft") is not None:
        over["n_aircraft"] = env["n_aircraft"]
    return make_config(preset=env["preset"], **over)


def default_filter(algorithm: str) -> str:
    """The filter algorithm ``algorithm`` trains with unless ``filter=`` says otherwise: the
    one its yaml file's defaults list names (``recipes/conf/algorithm/<name>.yaml``, read
    without importing the recipes), ``identity`` for an algorithm registered from code.

    Example:
        >>> default_filter("iddpg_maf"), default_filter("iddpg")
        ('maf', 'identity')
    """
    import importlib.util
    from pathlib import Path

    from torchrl_maf.algorithms import ALGORITHMS

    if algorithm in ALGORITHMS:  # store_configs gives registered algorithms identity
        return "identity"
    spec = importlib.util.find_spec("torchrl_maf_recipes")
    if spec is not None and spec.submodule_search_locations:
        root = Path(list(spec.submodule_search_locations)[0])
        path = root / "conf" / "algorithm" / f"{algorithm}.yaml"
        if path.is_file():
            import yaml

            for item in (yaml.safe_load(path.read_text()) or {}).get("defaults") or []:
                if isinstance(item, dict):
                    for key, value in item.items():
                        if key.lstrip("/").split("@")[0] == "filter" and value:
                            return str(value)
    return "identity"


def run_name(cfg: Mapping[str, Any]) -> str:
    """A training run's name: its algorithm, then ``+FILTER`` when the filter is not the
    algorithm's default (``iddpg_maf+projection``, ``iddpg+maf``; ``iddpg_maf`` with MAF-Net
    and ``iddpg`` with the identity keep the plain name). It names the run folder
    ``runs/<name>/<stamp>``, the method of ``eval.json`` and the curves' label; as a method
    it reads ``NAME+FILTER`` like :func:`torchrl_maf.evaluation.methods.split_filter`.

    Example:
        >>> run_name({"algorithm": {"name": "iddpg_maf"}, "filter": {"name": "projection"}})
        'iddpg_maf+projection'
        >>> run_name({"algorithm": {"name": "iddpg_maf"}, "filter": {"name": "maf"}})
        'iddpg_maf'
    """
    cfg = _plain(cfg)
    name = str(cfg["algorithm"]["name"])
    filt = (cfg.get("filter") or {}).get("name")
    if filt is None or str(filt) == default_filter(name):
        return name
    return f"{name}+{filt}"


def _plain(cfg) -> dict:
    try:
        from omegaconf import DictConfig, OmegaConf

        if isinstance(cfg, DictConfig):
            return OmegaConf.to_container(cfg, resolve=True)
    except ImportError:  # pragma: no cover - omegaconf is a dependency
        pass
    return dict(cfg)
