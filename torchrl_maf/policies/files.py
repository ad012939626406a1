"""Trained policies as small files, and the loader that rebuilds ``actor -> filter``.

A policy file (``torch.save`` of a dict) holds the actor's weights and constructor arguments,
the filter's name and state, the environment config it was trained on and its evaluation
summary, all as tensors and plain Python values. The project ships some in
``torchrl_maf/assets/policies/``.

Policy files are meant to be shared, so they are read with ``torch.load(weights_only=True)``:
a file that holds anything else (a pickled object, hence possibly code) is refused, not run.
Every unreadable or foreign file raises a one-line ValueError naming the file.

What a loaded policy fits:

* A shared-parameter actor (IDDPG, IDDPG-MAF; ``share_params=True``) is one per-aircraft
  network, so it flies any aircraft count as is
  (:class:`~torchrl_maf.modules.actor_critic.AnyAgentCountMLP`).
* An independent actor (DDPG; ``share_params=False``) has one network per aircraft and flies
  its training count only.
* Both need the observation layout they were trained on (``n_probes``, ``n_obs_storms``,
  ``n_obs_aircraft``) and the filter its mask layout (``n_probes``, ``max_turn_deg``). The
  loaded policy checks the observation and mask sizes and the aircraft count of every
  tensordict it is given (one-line ValueError naming the file); ``max_turn_deg`` is not in
  the tensordict, so only ``load_policy(..., config=env.config)`` can check it.
"""

from __future__ import annotations

import io
import numbers
import pickle
import warnings
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential

from torchrl_maf import keys
from torchrl_maf._io import write_atomic
from torchrl_maf.filters import make_filter
from torchrl_maf.modules import make_actor

__all__ = [
    "export_policy",
    "load_policy",
    "load_pretrained_policy",
    "list_pretrained",
    "with_filter",
    "POLICY_DIR",
]

POLICY_DIR = Path(__file__).resolve().parent.parent / "assets" / "policies"
FORMAT = 1
_OBS = keys.OBSERVATION
_MASK = keys.ACTION_MASK
#: entries every policy file has (filter_arch and filter_variant are None unless MAF-Net)
_REQUIRED = ("actor_kwargs", "actor_state", "filter", "filter_state", "env_config")
#: the AirspaceConfig fields that fix the observation vector's layout
_OBS_FIELDS = ("n_probes", "n_obs_storms", "n_obs_aircraft")
_WHAT = "a torchrl-maf policy file (policy.pt of `torchrl-maf train`, or export_policy's)"


def _plain(x: Any) -> Any:
    """``x`` with numpy scalars and arrays turned into Python values, mappings into dicts:
    a weights-only ``torch.load`` refuses everything but tensors and plain values."""
    if isinstance(x, torch.Tensor):
        return x.detach().cpu()
    if isinstance(x, Mapping):
        return {(k if isinstance(k, (str, int)) else str(k)): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(_plain(v) for v in x)
    if isinstance(x, (bool, str, type(None))):
        return x
    if isinstance(x, numbers.Integral):
        return int(x)
    if isinstance(x, numbers.Real):
        return float(x)
    if hasattr(x, "tolist"):  # numpy arrays and scalars of other kinds
        return _plain(x.tolist())
    return x  # anything else: the weights-only check in export_policy names it


def export_policy(
    path: str | Path,
    *,
    actor,
    actor_kwargs: dict,
    filter_name: str,
    filt,
    env_config: dict,
    info: dict[str, Any] | None = None,
    filter_options: dict[str, Any] | None = None,
) -> Path:
    """Write a policy file (atomically) that :func:`load_policy` reads back.

    Args:
        path: where to write (parents are created).
        actor: the actor module (its state dict is saved).
        actor_kwargs: :func:`~torchrl_maf.modules.make_actor` arguments that rebuild it
            (``obs_dim``, ``n_agents``, ``share_params``, ``num_cells``, ``depth``).
        filter_name: the filter's name (:data:`~torchrl_maf.filters.FILTERS`).
        filt: the filter module (its state, and MAF-Net's architecture and variant).
        env_config: the AirspaceConfig dict it was trained on.
        info: free-form plain values (algorithm, evaluation summary, ...).
        filter_options: the options the filter was built with (the recipe's ``filter.*``
            other than ``name`` and ``path``), so a rule-based filter is rebuilt the same.

    Raises:
        ValueError: something in the file would not be a tensor or a plain value (the loader
            reads weights only, so it could not read the file back).
    """
    state = {
        "format": FORMAT,
        "actor_kwargs": _plain(dict(actor_kwargs)),
        "actor_state": {k: v.detach().cpu() for k, v in actor.state_dict().items()},
        "filter": str(filter_name),
        "filter_options": _plain(dict(filter_options or {})),
        "filter_state": {k: v.detach().cpu() for k, v in filt.state_dict().items()},
        # MAF-Net: its architecture and variant, so the file needs no filter checkpoint
        "filter_arch": _plain(dict(filt.arch)) if hasattr(filt, "arch") else None,
        "filter_variant": getattr(filt, "variant", None),
        "env_config": _plain(dict(env_config)),
        "info": _plain(dict(info or {})),
    }
    # write only what load_policy can read: the same weights-only load, in memory
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    try:
        torch.load(buf, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - whatever the unpickler refuses
        raise ValueError(
            f"export_policy {str(path)!r}: the policy holds a value that is not a tensor or a "
            f"plain Python value, so load_policy could not read it: {_first_line(err)}"
        ) from None
    return write_atomic(path, lambda f: torch.save(state, f))


def _first_line(err: BaseException, limit: int = 160) -> str:
    text = next((line.strip() for line in str(err).splitlines() if line.strip()), "")
    text = text.replace("\x1b[1m", "").replace("\x1b[0m", "")
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def _read(path: Path) -> dict:
    """The validated dict of a policy file; every failure is a one-line ValueError."""
    name = repr(str(path))
    _check_archive(path, name)
    state = _load(path, name)
    _check_format(state, name)
    _check_entries(state, name)
    return state


def _check_archive(path: Path, name: str) -> None:
    """The file exists, is a file, is not empty and is a zip archive (as torch.save writes)."""
    if not path.exists():
        raise ValueError(f"policy file {name} does not exist")
    if not path.is_file():
        raise ValueError(f"policy file {name} is not a file; expected {_WHAT}")
    if path.stat().st_size == 0:
        raise ValueError(f"policy file {name} is empty; expected {_WHAT}")
    # torch.save writes a zip archive; anything else (JSON, a bare pickle, random bytes, a
    # truncated file, whose zip directory at the end is missing) is not one
    if not zipfile.is_zipfile(path):
        raise ValueError(
            f"policy file {name} is not a torch.save archive (truncated, or another kind of "
            f"file); expected {_WHAT}"
        )


def _load(path: Path, name: str) -> Any:
    """The weights-only ``torch.load`` of the file: tensors and plain values, nothing run."""
    try:
        with warnings.catch_warnings():  # e.g. pickle-protocol notes: the error says it all
            warnings.simplefilter("ignore")
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unreadable file gets the same clear error
        if isinstance(err, pickle.UnpicklingError):
            hint = (
                " (a training checkpoint: the policy file is the policy.pt beside it)"
                if path.name == "checkpoint.pt"
                else ""
            )
            raise ValueError(
                f"policy file {name} holds objects other than tensors and plain values and is "
                f"refused, since unpickling them could run code{hint}; expected {_WHAT}"
            ) from None
        raise ValueError(
            f"policy file {name} could not be read ({_first_line(err)}); expected {_WHAT}"
        ) from None


def _check_format(state: Any, name: str) -> None:
    """The loaded value is a dict of this format (else: what kind of file it is instead)."""
    if not isinstance(state, dict):
        raise ValueError(
            f"policy file {name} holds a {type(state).__name__}, not a dict; expected {_WHAT}"
        )
    fmt = state.get("format")
    if fmt != FORMAT:
        if fmt == "torchrl_maf.mafnet":
            what = "a MAF-Net filter checkpoint (use MAFNet.from_pretrained)"
        elif {"loss", "opt_actor"} <= set(state):
            what = "a training checkpoint (its run folder's policy.pt is the policy file)"
        else:
            what = f"format {fmt!r}"
            if fmt is None:
                what = "no 'format' entry"
        raise ValueError(
            f"policy file {name} is not a policy file: {what}; expected {_WHAT}, format {FORMAT}"
        )


def _check_entries(state: dict, name: str) -> None:
    """The entries a policy file needs are there, of their kinds (a damaged file if not)."""
    missing = [k for k in _REQUIRED if k not in state]
    if missing:
        raise ValueError(f"policy file {name} is damaged: no {missing} entry; expected {_WHAT}")
    kinds = {
        "actor_kwargs": dict,
        "actor_state": dict,
        "filter": str,
        "filter_state": dict,
        "env_config": dict,
    }
    for key, kind in kinds.items():
        if not isinstance(state[key], kind):
            raise ValueError(
                f"policy file {name} is damaged: {key!r} is a {type(state[key]).__name__}, "
                f"expected a {kind.__name__}"
            )
    if not isinstance(state.get("filter_options", {}), dict):
        raise ValueError(
            f"policy file {name} is damaged: 'filter_options' is a "
            f"{type(state['filter_options']).__name__}, expected a dict"
        )
    ak = state["actor_kwargs"]
    for key in ("obs_dim", "n_agents"):
        v = ak.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(
                f"policy file {name} is damaged: actor_kwargs[{key!r}]={v!r}, expected an "
                "integer >= 1"
            )
    if not isinstance(ak.get("share_params", True), bool):
        raise ValueError(
            f"policy file {name} is damaged: actor_kwargs['share_params']="
            f"{ak['share_params']!r}, expected True or False"
        )


def _differences(trained: Any, config: Any, fields: tuple[str, ...]) -> str:
    return ", ".join(
        f"{f}={getattr(trained, f)!r} (the config has {getattr(config, f)!r})"
        for f in fields
        if getattr(trained, f) != getattr(config, f)
    )


class _InputCheck:
    """Forward pre-hook of a loaded policy: the tensordict must fit what the file was trained
    for (observation and mask sizes; the aircraft count of an independent actor). The hook
    runs before the actor, so a mismatch is a one-line error instead of a shape error deep
    inside TorchRL, and on the first call of a rollout, before any step."""

    def __init__(self, *, source: str, obs_dim: int, n_agents: int | None, trained) -> None:
        self.source = source
        self.obs_dim = int(obs_dim)
        self.n_agents = n_agents  # None: a shared actor, any count
        self.n_bins = int(trained.n_probes)
        self.layout = ", ".join(f"{f}={getattr(trained, f)!r}" for f in _OBS_FIELDS)

    def __call__(self, module, args, kwargs):
        td = args[0] if args else kwargs.get("tensordict")
        if not isinstance(td, TensorDictBase):
            return None
        obs = td.get(_OBS, None)
        if isinstance(obs, torch.Tensor):
            if obs.shape[-1] != self.obs_dim:
                raise ValueError(
                    f"policy file {self.source} was trained on observations of {self.obs_dim} "
                    f"values ({self.layout}), but it is given {obs.shape[-1]}: fly it in an env "
                    "with those settings"
                )
            if self.n_agents is not None and obs.ndim >= 2 and obs.shape[-2] != self.n_agents:
                raise ValueError(_independent_error(self.source, self.n_agents, obs.shape[-2]))
        mask = td.get(_MASK, None)
        if isinstance(mask, torch.Tensor) and mask.shape[-1] != self.n_bins:
            raise ValueError(
                f"policy file {self.source} was trained with action masks of {self.n_bins} bins "
                f"(n_probes={self.n_bins}), but it is given {mask.shape[-1]}: fly it in an env "
                f"with n_probes={self.n_bins}"
            )
        return None


def _independent_error(source: str, trained: int, asked: int) -> str:
    return (
        f"policy file {source} holds one actor per aircraft (share_params=False, e.g. DDPG) "
        f"for {trained} aircraft and cannot fly {asked}: fly it with n_aircraft={trained}, or "
        "use a shared-parameter policy (e.g. iddpg, iddpg_maf), which flies any count"
    )


def load_policy(
    path: str | Path, *, device: str | torch.device = "cpu", config=None
) -> TensorDictSequential:
    """The deterministic policy ``actor -> filter`` of a policy file.

    Args:
        path: the policy file.
        device: where the module lives.
        config: optionally, the AirspaceConfig (or its dict) it will fly in, checked now:
            its aircraft count (an independent actor flies its training count only), its
            observation layout (``n_probes``, ``n_obs_storms``, ``n_obs_aircraft``) and,
            for a MAF-Net filter, its ``max_turn_deg``; a
            projection or identity filter is built for its mask layout. Without it the
            policy checks what the tensordicts it is given show (all but ``max_turn_deg``).

    The returned module has attributes ``actor`` (the module before the filter: put another
    filter behind it with :func:`with_filter`), ``env_config`` (dict), ``filter_name``,
    ``info`` and ``source`` (the file). A shared-parameter actor (IDDPG, IDDPG-MAF) flies any aircraft
    count, with or without ``config``.

    Raises:
        ValueError: (one line, naming the file) the file is missing, unreadable, not a policy
            file, damaged, holds anything but tensors and plain values, or does not fit
            ``config``; later, on a call with a tensordict it does not fit.

    Example:
        >>> policy = load_policy(POLICY_DIR / "iddpg.pt")
        >>> policy.filter_name, policy.env_config["n_aircraft"]
        ('identity', 8)
    """
    path = Path(path)
    state = _read(path)
    name = repr(str(path))
    trained = _trained_config(state, name)
    actor_kwargs = dict(state["actor_kwargs"])
    shared = bool(actor_kwargs.get("share_params", True))
    if config is not None:
        config = _fly_config(config)
        _check_config(name, trained, config, state)
    actor = _rebuild_actor(name, actor_kwargs, state["actor_state"], device, shared)
    # the filter's mask layout: a rule-based filter is exact for any layout, so it is built
    # for the config it will fly in; MAF-Net is trained for one (checked above)
    filt = _rebuild_filter(name, state, trained, config if config is not None else trained)
    policy = TensorDictSequential(actor, filt).to(device).eval()
    for p in policy.parameters():
        p.requires_grad_(False)
    policy.input_check = _InputCheck(
        source=name,
        obs_dim=actor_kwargs["obs_dim"],
        n_agents=None if shared else int(actor_kwargs["n_agents"]),
        trained=trained,
    )
    policy.register_forward_pre_hook(policy.input_check, with_kwargs=True)
    # the actor, reachable by name but not a second submodule (state_dict keeps its keys)
    object.__setattr__(policy, "actor", actor)
    policy.env_config = state["env_config"]
    policy.filter_name = state["filter"]
    policy.info = state.get("info") or {}
    policy.source = str(path)
    return policy


def _trained_config(state: dict, name: str):
    """The AirspaceConfig the policy was trained on (its file's ``env_config``)."""
    from storm_airspace import AirspaceConfig

    try:
        return AirspaceConfig.from_dict(state["env_config"])
    except (TypeError, ValueError) as err:
        raise ValueError(
            f"policy file {name} is damaged: its env_config is invalid ({_first_line(err)})"
        ) from None


def _fly_config(config):
    """:func:`load_policy`'s ``config`` as an AirspaceConfig (a dict is read as one)."""
    from storm_airspace import AirspaceConfig

    if isinstance(config, Mapping):
        config = AirspaceConfig.from_dict(config)
    if not isinstance(config, AirspaceConfig):
        raise ValueError(
            f"load_policy config={config!r} is invalid: expected an AirspaceConfig, its "
            "dict, or None"
        )
    return config


def _rebuild_actor(name: str, actor_kwargs: dict, actor_state: dict, device, shared: bool):
    """The actor of ``actor_kwargs`` with the file's weights (any aircraft count if shared)."""
    try:
        actor = make_actor(device=device, any_agent_count=shared, **actor_kwargs)
        actor.load_state_dict(actor_state)
    except (TypeError, ValueError, RuntimeError, KeyError) as err:
        raise ValueError(
            f"policy file {name} is damaged: its actor weights do not fit its actor_kwargs "
            f"{actor_kwargs} ({_first_line(err)})"
        ) from None
    return actor


def _rebuild_filter(name: str, state: dict, trained, filter_config):
    """The file's filter: MAF-Net from its architecture, variant and weights (for the
    ``trained`` config), else the registered filter built for ``filter_config``."""
    options = dict(state.get("filter_options") or {})  # older files have none
    try:
        if state.get("filter_arch") is not None:
            from torchrl_maf.filters import MAFNet

            filt = MAFNet(
                config=trained,
                variant=state.get("filter_variant") or "full",
                **state["filter_arch"],
            )
            filt.load_state_dict(state["filter_state"])
            filt.freeze()
            if "escape" in options:
                filt.escape = bool(options["escape"])
        else:
            filt = make_filter(state["filter"], config=filter_config, **options)
            if state["filter_state"]:
                filt.load_state_dict(state["filter_state"])
    except (TypeError, ValueError, RuntimeError, KeyError) as err:
        raise ValueError(
            f"policy file {name}: its filter {state['filter']!r} could not be rebuilt "
            f"({_first_line(err)})"
        ) from None
    return filt


def _check_config(name: str, trained, config, state: dict) -> None:
    """One-line errors for a config a policy file cannot fly, naming what it needs."""
    from storm_airspace import obs_layout

    actor_kwargs = state["actor_kwargs"]
    n = int(actor_kwargs["n_agents"])
    if not actor_kwargs.get("share_params", True) and config.n_aircraft != n:
        raise ValueError(_independent_error(name, n, config.n_aircraft))
    obs_dim = obs_layout(config)["active"].stop
    if obs_dim != actor_kwargs["obs_dim"]:
        raise ValueError(
            f"policy file {name} was trained on observations of {actor_kwargs['obs_dim']} "
            f"values, the config gives {obs_dim}: it needs "
            f"{_differences(trained, config, _OBS_FIELDS) or 'its own observation layout'}"
        )
    if state.get("filter_arch") is not None:
        # MAF-Net's network is trained for one mask layout (its window of reachable bins)
        diff = _differences(trained, config, ("n_probes", "max_turn_deg"))
        if diff:
            raise ValueError(
                f"policy file {name}: its MAF-Net filter was trained for another mask layout; "
                f"it needs {diff}"
            )


def list_pretrained() -> list[str]:
    """Names of the shipped policies.

    Example:
        >>> "iddpg_maf" in list_pretrained()
        True
    """
    return sorted(p.stem for p in POLICY_DIR.glob("*.pt"))


def load_pretrained_policy(
    name: str, *, device: str | torch.device = "cpu", config=None
) -> TensorDictSequential:
    """A shipped trained policy (actor plus its filter), ready for evaluation.

    Args:
        name: e.g. ``"iddpg_maf"`` (IDDPG with the MAF-Net filter); :func:`list_pretrained`
            lists them.
        device: where the module lives.
        config: the AirspaceConfig to fly in, checked now (see :func:`load_policy`).

    Example:
        >>> from torchrl_maf.evaluation import evaluate
        >>> policy = load_pretrained_policy("iddpg_maf")
        >>> policy.filter_name, policy.env_config["n_aircraft"]
        ('maf', 8)
        >>> res = evaluate(policy, preset="paper-n4", n_runs=2, seed=0)  # any aircraft count
        >>> sum(res.counts.values())
        8
    """
    names = list_pretrained()
    if name not in names:
        raise ValueError(f"unknown pretrained policy {name!r}; available: {names}")
    return load_policy(POLICY_DIR / f"{name}.pt", device=device, config=config)


def with_filter(policy, filter_name: str, *, config=None):
    """``policy`` flown behind the registered filter ``filter_name``, built for ``config``.

    A policy loaded by :func:`load_policy` has its own filter replaced (its ``actor`` goes
    behind the new one); any other module or callable writing ``("agents", "action")`` (a
    planner) gets the filter appended. ``"identity"`` gives the unfiltered actor's actions.

    Args:
        policy: a loaded policy, a TensorDictModule or a callable ``td -> td``.
        filter_name: one of :data:`torchrl_maf.filters.FILTERS`.
        config: the AirspaceConfig it will fly in (default: the policy's training config,
            else the default config).

    Raises:
        ValueError: ``filter_name`` is not registered (one line, naming the allowed ones).

    Example:
        >>> policy = load_pretrained_policy("iddpg_maf")
        >>> swapped = with_filter(policy, "projection")
        >>> type(swapped[1]).__name__, swapped[0] is policy.actor
        ('ProjectionFilter', True)
    """
    from storm_airspace import AirspaceConfig

    if config is None and isinstance(getattr(policy, "env_config", None), Mapping):
        config = AirspaceConfig.from_dict(policy.env_config)
    filt = make_filter(filter_name, config=config)
    actor = getattr(policy, "actor", None)
    if actor is not None and getattr(policy, "filter_name", None) is not None:
        out = TensorDictSequential(actor, filt).eval()
        object.__setattr__(out, "actor", actor)
        for attr in ("env_config", "info", "source", "input_check"):
            setattr(out, attr, getattr(policy, attr, None))
        out.filter_name = filter_name
        if out.input_check is not None:  # the checks of what the actor was trained on stay
            out.register_forward_pre_hook(out.input_check, with_kwargs=True)
        return out
    if isinstance(policy, torch.nn.Module):
        return TensorDictSequential(policy, filt)
    return lambda td: filt(policy(td))
