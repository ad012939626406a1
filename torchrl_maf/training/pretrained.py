"""Trained policies as small files, and the loader that rebuilds ``actor -> filter``.

A policy file (``torch.save`` of a dict) holds the actor's weights and constructor arguments,
the filter's name and state, the environment config it was trained on and its evaluation
summary. The project ships some in ``torchrl_maf/assets/policies/``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictSequential

from torchrl_maf.modules import make_actor

from .checkpoint import save_checkpoint
from .components import make_filter

__all__ = [
    "export_policy",
    "load_policy",
    "load_pretrained_policy",
    "list_pretrained",
    "POLICY_DIR",
]

POLICY_DIR = Path(__file__).resolve().parent.parent / "assets" / "policies"


def export_policy(
    path: str | Path,
    *,
    actor,
    actor_kwargs: dict,
    filter_name: str,
    filt,
    env_config: dict,
    info: dict[str, Any] | None = None,
) -> Path:
    """Write a policy file (atomically) that :func:`load_policy` reads back."""
    state = {
        "format": 1,
        "actor_kwargs": dict(actor_kwargs),
        "actor_state": {k: v.detach().cpu() for k, v in actor.state_dict().items()},
        "filter": filter_name,
        "filter_state": {k: v.detach().cpu() for k, v in filt.state_dict().items()},
        # MAF-Net: its architecture and variant, so the file needs no filter checkpoint
        "filter_arch": dict(filt.arch) if hasattr(filt, "arch") else None,
        "filter_variant": getattr(filt, "variant", None),
        "env_config": dict(env_config),
        "info": dict(info or {}),
    }
    return save_checkpoint(path, state)


def load_policy(
    path: str | Path, *, device: str | torch.device = "cpu", config=None
) -> TensorDictSequential:
    """The deterministic policy ``actor -> filter`` of a policy file.

    Args:
        path: the policy file.
        device: where the module lives.
        config: the AirspaceConfig it will fly in; a shared-parameter actor (IDDPG) is rebuilt
            for that config's aircraft count (same weights), so a policy trained with 8
            aircraft flies scenarios of any size. Independent actors (DDPG) cannot.

    The returned module has attributes ``env_config`` (dict), ``filter_name`` and ``info``.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"policy file {str(path)!r} does not exist")
    state = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(state, dict) or state.get("format") != 1:
        raise ValueError(f"{str(path)!r} is not a torchrl-maf policy file (format 1)")
    from storm_airspace import AirspaceConfig

    env_config = AirspaceConfig.from_dict(state["env_config"])
    actor_kwargs = dict(state["actor_kwargs"])
    if config is not None and config.n_aircraft != actor_kwargs["n_agents"]:
        if not actor_kwargs.get("share_params", True):
            raise ValueError(
                f"{str(path)!r} holds one actor per aircraft for {actor_kwargs['n_agents']} "
                f"aircraft; it cannot fly n_aircraft={config.n_aircraft}"
            )
        actor_kwargs["n_agents"] = config.n_aircraft
    actor = make_actor(device=device, **actor_kwargs)
    actor.load_state_dict(state["actor_state"])
    if state.get("filter_arch") is not None:
        from torchrl_maf.filters import MAFNet

        filt = MAFNet(config=env_config, variant=state["filter_variant"], **state["filter_arch"])
        filt.load_state_dict(state["filter_state"])
        filt.freeze()
    else:
        filt = make_filter(state["filter"], config=env_config)
        if state["filter_state"]:
            filt.load_state_dict(state["filter_state"])
    policy = TensorDictSequential(actor, filt).to(device).eval()
    for p in policy.parameters():
        p.requires_grad_(False)
    policy.env_config = state["env_config"]
    policy.filter_name = state["filter"]
    policy.info = state["info"]
    return policy


def list_pretrained() -> list[str]:
    """Names of the shipped policies."""
    return sorted(p.stem for p in POLICY_DIR.glob("*.pt"))


def load_pretrained_policy(
    name: str, *, device: str | torch.device = "cpu", config=None
) -> TensorDictSequential:
    """A shipped trained policy (actor plus its filter), ready for evaluation.

    Args:
        name: e.g. ``"iddpg_maf-paper-n8"``; :func:`list_pretrained` lists them.
        device: where the module lives.
        config: the AirspaceConfig to fly in (see :func:`load_policy`).

    Example:
        >>> import torchrl_maf
        >>> policy = torchrl_maf.load_pretrained_policy(list_pretrained()[0])
        >>> sorted(policy.env_config)[:2]
        ['conflict_fraction', 'desired_buffer_deg']
    """
    names = list_pretrained()
    if name not in names:
        raise ValueError(f"unknown pretrained policy {name!r}; available: {names}")
    return load_policy(POLICY_DIR / f"{name}.pt", device=device, config=config)
