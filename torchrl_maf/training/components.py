"""Builders that turn an algorithm config into TorchRL parts: filter, actor, critics, loss.

The recipe (recipes/train.py) wires these; they hold no training state of their own.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from contextlib import contextmanager
from typing import Any

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

from torchrl_maf.modules import make_actor, make_critic
from torchrl_maf.objectives import DDPGLagrangianLoss, LagrangeMultiplier, PIDLagrangeMultiplier

__all__ = [
    "ALGORITHMS",
    "FILTERS",
    "IdentityFilter",
    "check_algorithm",
    "escape_as",
    "make_filter",
    "make_lagrange",
    "make_networks",
    "make_loss",
]

GROUP = "agents"
ACTION = (GROUP, "action")
ACTION_RAW = (GROUP, "action_raw")
MASK = (GROUP, "action_mask")
OBS = (GROUP, "observation")
COST_VALUE = (GROUP, "state_action_cost_value")

#: Algorithm names the recipe knows (one yaml each under recipes/conf/algorithm/).
ALGORITHMS = (
    "ddpg",
    "iddpg",
    "iddpg_lag",
    "iddpg_maf",
    "iddpg_maf_h1",
    "iddpg_maf_h2",
    "iddpg_maf_h3",
    "iddpg_maf_full",
)
#: Filter names (torchrl_maf.filters.make_filter).
FILTERS = ("identity", "projection", "maf", "maf_h1", "maf_h2", "maf_h3", "maf_full")
LAGRANGE_TYPES = ("dual", "pid")


class _Identity(nn.Module):
    def forward(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return action, action


class IdentityFilter(TensorDictModule):
    """The control filter: the action passes unchanged (kept also as ``action_raw``).

    Used when :mod:`torchrl_maf.filters` is not available; same keys as the real filters.

    Example:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("agents", "action"): torch.ones(2, 3, 1)}, [2])
        >>> IdentityFilter()(td)["agents", "action_raw"].shape
        torch.Size([2, 3, 1])
    """

    differentiable = True

    def __init__(self) -> None:
        super().__init__(_Identity(), in_keys=[ACTION], out_keys=[ACTION_RAW, ACTION])


@contextmanager
def escape_as(filt: TensorDictModule, on: bool):
    """Within the block the filter's escape turn is ``on`` (filters without one: no-op)."""
    if not hasattr(filt, "escape"):
        yield filt
        return
    before = filt.escape
    filt.escape = bool(on)
    try:
        yield filt
    finally:
        filt.escape = before


def make_filter(name: str, *, config=None, path=None) -> TensorDictModule:
    """The action filter ``name`` from torchrl_maf.filters (identity needs nothing else).

    ``path``: a MAF-Net checkpoint for the ``maf*`` filters (default: the shipped one).
    """
    if name not in FILTERS:
        raise ValueError(f"filter={name!r} is invalid; allowed: {list(FILTERS)}")
    try:
        from torchrl_maf.filters import make_filter as _make
    except ImportError:
        _make = None
    if _make is None:
        if name == "identity":
            return IdentityFilter()
        raise ValueError(
            f"filter={name!r} needs torchrl_maf.filters.make_filter, which is not "
            "available in this installation; use filter=identity"
        )
    try:
        kwargs = {"path": path} if (path is not None and name.startswith("maf")) else {}
        return _make(name, config=config, **kwargs)
    except FileNotFoundError as err:  # MAF-Net needs its pre-trained checkpoint
        raise ValueError(f"filter={name!r}: {err}") from None


def check_algorithm(alg: Mapping[str, Any]) -> None:
    """Validate an algorithm config up front (a bad override fails before training starts)."""
    name = alg.get("name")
    if name not in ALGORITHMS:
        raise ValueError(f"algorithm.name={name!r} is invalid; allowed: {list(ALGORITHMS)}")
    if alg.get("filter") not in FILTERS:
        raise ValueError(
            f"algorithm.filter={alg.get('filter')!r} is invalid; allowed: {list(FILTERS)}"
        )
    for key in ("share_params", "centralised_critic", "cost_critic"):
        if not isinstance(alg.get(key), bool):
            raise ValueError(f"algorithm.{key}={alg.get(key)!r} is invalid: expected true/false")
    lag = alg.get("lagrange") or {}
    if alg["cost_critic"] and lag.get("type", "dual") not in LAGRANGE_TYPES:
        raise ValueError(
            f"algorithm.lagrange.type={lag.get('type')!r} is invalid; allowed: "
            f"{list(LAGRANGE_TYPES)}"
        )


def make_lagrange(lag: Mapping[str, Any], *, cost_limit: float):
    """A dual-ascent or PID multiplier from its config block.

    The block holds the settings of both kinds (``recipes/conf/algorithm/*.yaml``), so that
    ``algorithm.lagrange.type=pid`` works without adding keys; each kind takes the ones its
    constructor names (dual: ``lr``, ``init``; pid: ``kp``, ``ki``, ``kd``, ``ema_alpha``,
    ``delay``; both: ``max_value``). A key neither kind knows is an error.
    """
    kind = lag.get("type", "dual")
    classes = {"dual": LagrangeMultiplier, "pid": PIDLagrangeMultiplier}
    if kind not in classes:
        raise ValueError(
            f"algorithm.lagrange.type={kind!r} is invalid; allowed: {list(LAGRANGE_TYPES)}"
        )
    accepted = {
        name: set(inspect.signature(c).parameters) - {"cost_limit"} for name, c in classes.items()
    }
    unknown = sorted(set(lag) - {"type"} - set().union(*accepted.values()))
    if unknown:
        raise ValueError(
            f"algorithm.lagrange has unknown key(s) {unknown}; allowed: "
            f"{sorted(set().union(*accepted.values()) | {'type'})}"
        )
    kwargs = {k: v for k, v in lag.items() if k in accepted[kind] and v is not None}
    try:
        return classes[kind](cost_limit=cost_limit, **kwargs)
    except (TypeError, ValueError) as err:
        raise ValueError(f"algorithm.lagrange ({kind}): {err}") from None


def make_networks(
    alg: Mapping[str, Any],
    *,
    obs_dim: int,
    state_dim: int,
    n_agents: int,
    num_cells: int = 256,
    depth: int = 2,
    device="cpu",
    exit_prior_index: int | None = None,
    max_turn_deg: float = 30.0,
) -> dict[str, nn.Module]:
    """Actor, reward critic and (if the algorithm has one) cost critic.

    ``exit_prior_index`` (with ``max_turn_deg``) makes the actor learn a correction to
    straight-to-exit (:class:`~torchrl_maf.modules.actor_critic.ExitPriorHead`)."""
    check_algorithm(alg)
    share = alg["share_params"]
    common = dict(
        obs_dim=obs_dim, n_agents=n_agents, num_cells=num_cells, depth=depth, device=device
    )
    critic_kw = dict(
        common, state_dim=state_dim, centralised=alg["centralised_critic"], share_params=share
    )
    nets = {
        "actor": make_actor(
            share_params=share,
            exit_prior_index=exit_prior_index,
            max_turn_deg=max_turn_deg,
            **common,
        ),
        "critic": make_critic(**critic_kw),
        "cost_critic": make_critic(out_key=COST_VALUE, **critic_kw) if alg["cost_critic"] else None,
    }
    return nets


def make_loss(
    alg: Mapping[str, Any],
    nets: Mapping[str, nn.Module],
    filt: TensorDictModule,
    *,
    gamma: float,
    cost_limit: float,
) -> DDPGLagrangianLoss:
    """The loss; its actor is ``actor -> filter`` so the gradient goes through the filter."""
    from torchrl.objectives import ValueEstimators

    policy = TensorDictSequential(nets["actor"], filt)
    lagrange = None
    if nets.get("cost_critic") is not None:
        lagrange = make_lagrange(alg.get("lagrange") or {}, cost_limit=cost_limit)
    loss = DDPGLagrangianLoss(policy, nets["critic"], nets.get("cost_critic"), lagrange=lagrange)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    return loss
