"""IDDPG over the safe-bin rule: a goal-naming actor whose critics judge what it asked for.

Three changes to the paper's design, each aimed at a measured reason why learning behind the
filter added nothing (docs/results/learning.md):

- **What the policy sees**: the whole 12-bin motion-aware mask beside its observation (actor
  and critics).
- **What it can ask for**: a target heading, as an offset from the safe-bin rule's
  (:mod:`torchrl_maf.modules.rule_residual`); the turn limit and the filter come after. An
  untrained actor flies the rule exactly, so learning starts from the strongest reactive
  reference instead of from random headings.
- **Where the filter sits in the gradient**: nowhere. The critics read the actor's intent
  (``("agents", "intent")``), the filter acts on the env side of it, so no filter can alias
  the gradient (many raw actions -> one safe action); ``intervention_penalty`` charges the
  learning reward for every step the filter changed the heading, so the actor learns to ask
  for what the filter would allow.

``bc_start`` starts the actor from a cloned one instead of the rule (a policy file of the
same network, e.g. ``experiments/fmt_demos.py bc``: behaviour cloning of FMT* demonstrations,
:mod:`torchrl_maf.training.demonstrations`); the rule term then pulls toward that actor's
intent, frozen at the start, instead of toward intent 0.

Everything else (TD(0) critics, the cost critic and the Lagrange multiplier, soft targets,
the recipe) is :class:`~torchrl_maf.algorithms.DDPGLagrangian`'s.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential

from torchrl_maf.keys import ACTION, ACTION_MASK, ACTION_RAW, INTENT, STATE, STATE_ACTION_COST_VALUE
from torchrl_maf.modules import make_actor, make_critic

from .base import _err
from .ddpg import DDPGLagrangian, DDPGLagrangianConfig
from .registry import register_family

__all__ = ["RuleResidualDDPG", "RuleResidualConfig"]


@dataclass(kw_only=True)
class RuleResidualConfig(DDPGLagrangianConfig):
    """:class:`DDPGLagrangianConfig` plus the goal-naming actor's settings.

    Attributes:
        residual_deg: the target heading's offset from the rule's at intent 1 (180: any
            heading can be named).
        sigma_scale: exploration noise in units of the schedule's sigma (intent units).
        intervention_penalty: subtracted from the learning reward of each aircraft-step in
            which the filter changed the heading the actor asked for (0: none).
        rule_weight: weight of ``mean(intent ** 2)`` in the actor loss: a behaviour-cloning
            term toward the rule (intent 0), as TD3+BC keeps a policy near its data, so a
            critic that is still wrong cannot pull the actor far from the rule.
        actor_warmup: collected batches during which only the critics learn (the actor
            flies the rule, with noise, while its critics learn what the noise does).
        bc_start: a policy file of the same actor (same network, ``residual_deg`` and
            observation layout) whose weights start the actor; the rule term then pulls
            toward its intent (frozen) instead of toward 0. None: start as the rule.

    Example:
        >>> RuleResidualConfig(name="iddpg_rr", cost_critic=True).residual_deg
        180.0
    """

    family: str = "rule_residual"
    residual_deg: float = 180.0
    sigma_scale: float = 0.25
    intervention_penalty: float = 0.0
    rule_weight: float = 1.0
    actor_warmup: int = 10
    bc_start: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        b = self.bc_start
        if b is not None and (not isinstance(b, str) or not b):
            raise _err("algorithm.bc_start", b, "a policy file path or null")
        w = self.rule_weight
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not 0 <= w < float("inf"):
            raise _err("algorithm.rule_weight", w, "a number >= 0")
        n = self.actor_warmup
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise _err("algorithm.actor_warmup", n, "an integer >= 0")
        for key, lo in (("residual_deg", 0.0), ("sigma_scale", 0.0)):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo < v <= 180:
                raise _err(f"algorithm.{key}", v, f"a number in ({lo:g}, 180]")
        v = self.intervention_penalty
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v < float("inf"):
            raise _err("algorithm.intervention_penalty", v, "a number >= 0")
        self.residual_deg = float(self.residual_deg)


@register_family("rule_residual")
class RuleResidualDDPG(DDPGLagrangian):
    """The DDPG family with the goal-naming actor of :mod:`torchrl_maf.modules.rule_residual`.

    Example:
        >>> from torchrl_maf.algorithms import ScheduleConfig
        >>> from torchrl_maf.envs import StormAirspaceEnv
        >>> from torchrl_maf.filters import make_filter
        >>> env = StormAirspaceEnv(num_envs=2, n_aircraft=3, seed=0)
        >>> alg = RuleResidualDDPG(RuleResidualConfig(name="iddpg_rr"), env=env,
        ...     filter=make_filter("projection"), schedule=ScheduleConfig(),
        ...     network={"num_cells": 8, "depth": 1})
        >>> td = alg.exploration_policy(env.reset())
        >>> td["agents", "intent"].shape, td["agents", "action"].shape
        (torch.Size([2, 3, 1]), torch.Size([2, 3, 1]))
    """

    config_class = RuleResidualConfig
    noise_key = INTENT
    #: frozen intent module of the ``bc_start`` actor (None: the rule term pulls toward 0)
    _anchor: TensorDictModule | None = None

    @property
    def sigma_scale(self) -> float:
        return float(self.config.sigma_scale)

    def make_networks(self, env) -> dict[str, TensorDictModule | None]:
        lay = env.obs_layout
        self._n_bins = int(env.observation_spec[ACTION_MASK].shape[-1])
        self._net_kw = dict(
            num_cells=self._net_kw["num_cells"],
            depth=self._net_kw["depth"],
            mask_bins=self._n_bins,
            rule_residual_deg=float(self.config.residual_deg),
            heading_index=lay["heading"].start,
            exit_index=lay["exit_bearing_rel"].start,
            max_turn_deg=float(env.config.max_turn_deg),
        )
        actor = make_actor(
            obs_dim=self.obs_dim,
            n_agents=self.n_agents,
            share_params=self.config.share_params,
            **self._net_kw,
        )
        critic_kw = dict(
            obs_dim=self.obs_dim,
            n_agents=self.n_agents,
            state_dim=int(env.observation_spec[STATE].shape[-1]),
            centralised=self.config.centralised_critic,
            share_params=self.config.share_params,
            num_cells=self._net_kw["num_cells"],
            depth=self._net_kw["depth"],
            action_key=INTENT,
            mask_bins=self._n_bins,
        )
        cost = None
        if self.config.cost_critic:
            cost = make_critic(out_key=STATE_ACTION_COST_VALUE, **critic_kw)
        self._anchor = None
        if self.config.bc_start is not None:
            self._anchor = self._load_start(actor, Path(self.config.bc_start))
        return {"actor": actor, "critic": make_critic(**critic_kw), "cost_critic": cost}

    def _load_start(self, actor, path: Path) -> TensorDictModule:
        """Load ``path``'s actor weights into ``actor``; returns a frozen copy of its intent
        module (the rule term's anchor). One-line ValueError for a file that does not fit."""
        from torchrl_maf.policies import load_policy

        where = f"algorithm.bc_start={str(path)!r}"
        try:
            src = load_policy(path).actor
        except ValueError as err:
            raise ValueError(f"{where}: {err}") from None
        head = src[1].module if len(src) == 2 else None
        residual = getattr(head, "residual", None)
        if residual != float(self.config.residual_deg):
            raise ValueError(
                f"{where}: not a rule-residual actor with residual_deg="
                f"{self.config.residual_deg:g} (it has {residual!r})"
            )
        try:
            actor.load_state_dict(src.state_dict())
        except RuntimeError as err:
            why = " ".join(str(err).split())[:200]
            raise ValueError(f"{where}: its actor does not fit this network ({why})") from None
        anchor = copy.deepcopy(actor[0])
        for p in anchor.parameters():
            p.requires_grad_(False)
        return anchor

    def make_exploration_policy(self) -> TensorDictModule:
        intent, head = self.actor[0], self.actor[1]
        return TensorDictSequential(intent, self.noise, head, self.filter)

    def loss_actor_network(self) -> TensorDictModule:
        return self.actor[0]  # observation, mask -> intent: the critics judge the intent

    batches_seen = 0

    def on_batch(self, stats, frames: int) -> None:
        super().on_batch(stats, frames)
        self.batches_seen += 1

    def actor_learns(self) -> bool:
        return self.batches_seen > int(self.config.actor_warmup)

    def actor_regulariser(self, batch: TensorDictBase, out: TensorDictBase):
        w = float(self.config.rule_weight)
        if not w:
            return None
        net = self.loss.actor_network
        td = net(batch.select(*net.in_keys).copy())
        intent = td.get(INTENT)
        if self._anchor is not None:  # toward the cloned start, not toward the rule
            with torch.no_grad():
                ref = self._anchor(batch.select(*self._anchor.in_keys).copy()).get(INTENT)
            intent = intent - ref
        active = batch.get(self.loss.tensor_keys.active).to(intent.dtype)
        rule = (intent.pow(2) * active).sum() / active.sum().clamp(min=1.0)
        out.set("loss_rule", rule.detach())
        return w * rule

    def state_dict(self) -> dict[str, Any]:
        return super().state_dict() | {"batches_seen": int(self.batches_seen)}

    def load_state_dict(self, state) -> None:
        super().load_state_dict(state)
        self.batches_seen = int(state.get("batches_seen", 0))

    def replay_data(self, batch: TensorDictBase) -> TensorDictBase:
        batch = super().replay_data(batch)
        w = float(self.config.intervention_penalty)
        if w and ACTION_RAW in batch.keys(True):
            reward = ("next", *self.loss.tensor_keys.reward)
            changed = (batch.get(ACTION) - batch.get(ACTION_RAW)).abs() > 1e-3
            batch = batch.clone(False)
            batch.set(reward, batch.get(reward) - w * changed.to(batch.get(reward).dtype))
        return batch

    @property
    def actor_kwargs(self) -> dict[str, Any]:
        return dict(
            obs_dim=self.obs_dim,
            n_agents=self.n_agents,
            share_params=bool(self.config.share_params),
            **self._net_kw,
        )
