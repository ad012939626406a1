"""Validation of the whole training config, before the first frame is collected.

Every value ``torchrl-maf train`` reads is checked here, evaluation and checkpoint settings
included, so a typo costs one line on stderr instead of a run: ``eval.final_runs=-3`` used to
be rejected only after eleven minutes of training.
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping
from typing import Any

from storm_airspace import AirspaceConfig

from torchrl_maf.algorithms import algorithm_config
from torchrl_maf.envs import make_config
from torchrl_maf.filters import filter_options
from torchrl_maf.policies import resolve_device

from .collectors import check_collector
from .logging import check_logger_backend
from .ttq import check_target_reach

__all__ = ["COST_MEASURES", "check_train_config", "default_filter", "env_config", "run_name"]

#: where the multiplier's cost J_c is measured (the recipe's ``cost_measure``)
COST_MEASURES = ("batch", "deterministic")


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
    s = cfg.get("schedule", {})
    _check_schedule(s)
    _check_algorithm(cfg)
    _check_filter_and_network(cfg)
    for key in ("train_escape", "progress_bar", "figures"):
        _bool(cfg, "", key)
    _num(cfg, "", "leave_penalty", lo=0, what="a number >= 0")
    _int(cfg, "", "seed", lo=0)
    _int(cfg, "", "torch_threads", lo=1)
    device = resolve_device(cfg.get("device", "cpu"))
    _check_collector(cfg, n_envs=s["n_envs"], device=device)
    _check_eval(cfg["eval"])
    _check_checkpoint_and_run(cfg)
    _check_logger(cfg["logger"])
    _check_env(cfg)


def _check_schedule(s: Mapping[str, Any]) -> None:
    for key in ("n_envs", "iterations", "updates_per_batch", "batch_size", "buffer_size"):
        _int(s, "schedule", key, lo=1)
    for key in ("lr_actor", "lr_critic", "tau"):
        _num(s, "schedule", key, lo=0, hi=1, lo_open=True, what="0 < value <= 1")
    _num(s, "schedule", "gamma", lo=0, hi=1, what="0 <= gamma <= 1")
    _num(s, "schedule", "sigma_init", lo=0, what="a number >= 0")
    _num(s, "schedule", "sigma_end", lo=0, hi=s["sigma_init"], what="0 <= sigma_end <= sigma_init")
    _num(s, "schedule", "anneal_frac", lo=0, hi=1, lo_open=True, what="0 < value <= 1")
    _num(s, "schedule", "grad_clip", lo=0, lo_open=True, what="a number > 0")
    if s["batch_size"] > s["buffer_size"]:
        raise ValueError(
            f"schedule.batch_size={s['batch_size']!r} is invalid: expected at most "
            f"schedule.buffer_size={s['buffer_size']!r}"
        )


def _check_algorithm(cfg: Mapping[str, Any]) -> None:
    algorithm_config(cfg["algorithm"])  # the algorithm family's own checks
    _num(cfg, "", "cost_limit", lo=0, hi=1, hi_open=True, what="0 <= value < 1 (a LOS rate)")
    if cfg.get("cost_measure", "batch") not in COST_MEASURES:
        raise ValueError(
            f"cost_measure={cfg.get('cost_measure')!r} is invalid; allowed: {list(COST_MEASURES)}"
        )


def _check_filter_and_network(cfg: Mapping[str, Any]) -> None:
    filt = dict(cfg.get("filter") or {})
    known = filter_options(filt.get("name"))  # a ValueError names the registered filters
    unknown = sorted(set(filt) - {"name"} - set(known))
    if unknown:
        raise ValueError(
            f"filter {filt['name']!r} has no option(s) {unknown}; its options: {sorted(known)}"
        )
    net = cfg.get("network", {})
    _int(net, "network", "num_cells", lo=1)
    _int(net, "network", "depth", lo=0)
    if not isinstance(net.get("exit_prior", False), bool):
        raise ValueError(
            f"network.exit_prior={net.get('exit_prior')!r} is invalid: expected true or false"
        )


def _check_collector(cfg: Mapping[str, Any], *, n_envs: int, device) -> None:
    col = {"workers": 1, "backend": "local", "ray_init": {}, "sync": True, "timeout": 300.0}
    col |= dict(cfg.get("collector") or {})
    check_collector(
        workers=col["workers"], backend=col["backend"], n_envs=n_envs, sync=col["sync"],
        timeout=col["timeout"],
    )  # fmt: skip
    if device.type != "cpu" and (col["workers"] > 1 or col["backend"] != "local"):
        raise ValueError(
            f"device={cfg.get('device')!r} with collector.workers={col['workers']} "
            f"(backend {col['backend']!r}) is not supported: collecting workers fly on the "
            "CPU; use collector.workers=1 or device=cpu"
        )
    if not isinstance(col["ray_init"], Mapping):
        raise ValueError(
            f"collector.ray_init={col['ray_init']!r} is invalid: expected a mapping of "
            "ray.init keyword arguments"
        )


def _check_eval(ev: Mapping[str, Any]) -> None:
    _int(ev, "eval", "every", lo=0)
    _int(ev, "eval", "runs", lo=1)
    _int(ev, "eval", "final_runs", lo=1)
    _int(ev, "eval", "seed", lo=0)
    check_target_reach(ev.get("target_reach"))  # null, a rate in [0, 1] or a method name
    if ev.get("target_reach") is not None and ev["every"] == 0:
        raise ValueError(
            f"eval.target_reach={ev['target_reach']!r} needs periodic evaluations: "
            "eval.every=0 has none (set eval.every >= 1)"
        )


def _check_checkpoint_and_run(cfg: Mapping[str, Any]) -> None:
    ck = cfg["checkpoint"]
    _int(ck, "checkpoint", "every", lo=0)
    _bool(ck, "checkpoint", "save_buffer")
    if "keep_best" in ck:
        _bool(ck, "checkpoint", "keep_best")
    if cfg.get("stop_after") is not None:
        _int(cfg, "", "stop_after", lo=1)
    for key in ("resume", "run_dir"):
        v = cfg.get(key)
        if v is not None and not (isinstance(v, str) and v):
            raise ValueError(f"{key}={v!r} is invalid: expected a path or null")


def _check_logger(lg: Mapping[str, Any]) -> None:
    check_logger_backend(lg["backend"])  # unknown, or its module not installed
    if lg.get("wandb_mode") not in ("offline", "online", "disabled"):
        raise ValueError(
            f"logger.wandb_mode={lg.get('wandb_mode')!r} is invalid; allowed: "
            "['offline', 'online', 'disabled']"
        )


def _check_env(cfg: Mapping[str, Any]) -> None:
    env = cfg["env"]
    if env.get("n_aircraft") is not None:
        _int(env, "env", "n_aircraft", lo=1)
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


def _name(section: str, key: str) -> str:
    return f"{section}.{key}" if section else key


def _int(d: Mapping, section: str, key: str, *, lo: int) -> None:
    v = d.get(key)
    if not isinstance(v, int) or isinstance(v, bool) or v < lo:
        raise ValueError(f"{_name(section, key)}={v!r} is invalid: expected an integer >= {lo}")


def _bool(d: Mapping, section: str, key: str) -> None:
    v = d.get(key)
    if not isinstance(v, bool):
        raise ValueError(f"{_name(section, key)}={v!r} is invalid: expected true or false")


def _num(
    d: Mapping,
    section: str,
    key: str,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
    what: str,
) -> None:
    v = d.get(key)
    ok = isinstance(v, numbers.Real) and not isinstance(v, bool) and v == v  # not NaN
    if ok and lo is not None:
        ok = v > lo if lo_open else v >= lo
    if ok and hi is not None:
        ok = v < hi if hi_open else v <= hi
    if not ok or abs(v) == float("inf"):
        raise ValueError(f"{_name(section, key)}={v!r} is invalid: expected {what}")
