"""The DDPG family: DDPG, IDDPG, IDDPG-Lag and IDDPG-MAF as one typed config.

The paper's four learners differ only in three switches (parameter sharing, a centralised
critic, a cost critic with a Lagrange multiplier) and in the filter, which is the recipe's
``filter`` group, not part of the algorithm:

============  ============  ===================  ===========  =================
name          share_params  centralised_critic   cost_critic  default filter
============  ============  ===================  ===========  =================
ddpg          false         false                false        identity
iddpg         true          true                 false        identity
iddpg_lag     true          true                 true         identity
iddpg_maf     true          true                 true         maf
============  ============  ===================  ===========  =================

All use :class:`~torchrl_maf.objectives.DDPGLagrangianLoss` (the cost term off without a
cost critic), TorchRL's :class:`~torchrl.objectives.SoftUpdate` (as :class:`~torchrl_maf.objectives.ForeachSoftUpdate`) and
:class:`~torchrl.modules.AdditiveGaussianModule`.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.envs.utils import ExplorationType
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import ValueEstimators

from torchrl_maf.modules import make_actor, make_critic
from torchrl_maf.objectives import (
    DDPGLagrangianLoss,
    ForeachSoftUpdate,
    LagrangeMultiplier,
    NStepReturns,
    PIDLagrangeMultiplier,
)

from .base import Algorithm, AlgorithmConfig, ScheduleConfig, _err
from .registry import register_family

__all__ = ["DDPGLagrangian", "DDPGLagrangianConfig", "LagrangeConfig", "make_lagrange"]

from torchrl_maf.keys import ACTION, ACTION_MASK, STATE, STATE_ACTION_COST_VALUE
from torchrl_maf.keys import OBSERVATION as OBS

LAGRANGE_TYPES = ("dual", "pid")
_MULTIPLIERS = {"dual": LagrangeMultiplier, "pid": PIDLagrangeMultiplier}


@dataclass(kw_only=True)
class LagrangeConfig:
    """The multiplier's settings; the block holds both kinds', so ``type=pid`` needs no new keys.

    Attributes:
        type: ``dual`` (projected dual ascent) or ``pid`` (Stooke et al. 2020).
        lr: dual: step per collected batch, on the LOS-rate error.
        init: dual: starting lambda.
        kp: pid: proportional gain (on the EMA of the error).
        ki: pid: integral gain.
        kd: pid: derivative gain (rising cost only).
        ema_alpha: pid: smoothing of the error and of the cost.
        delay: pid: updates back for the derivative.
        max_value: both: upper bound of lambda (null: none).
    """

    type: str = "dual"
    lr: float = 0.5
    init: float = 0.0
    kp: float = 0.05
    ki: float = 0.01
    kd: float = 0.05
    ema_alpha: float = 0.1
    delay: int = 10
    max_value: float | None = 20.0


def make_lagrange(lag: LagrangeConfig | Mapping[str, Any], *, cost_limit: float):
    """A dual-ascent or PID multiplier from its config block.

    Each kind takes the keys its constructor names (dual: ``lr``, ``init``; pid: ``kp``,
    ``ki``, ``kd``, ``ema_alpha``, ``delay``; both: ``max_value``).

    Example:
        >>> make_lagrange({"type": "pid"}, cost_limit=0.01).kp
        0.05
    """
    if isinstance(lag, Mapping):
        known = set(LagrangeConfig.__dataclass_fields__)
        unknown = sorted(set(lag) - known)
        if unknown:
            raise ValueError(
                f"algorithm.lagrange has unknown key(s) {unknown}; allowed: {sorted(known)}"
            )
        lag = LagrangeConfig(**dict(lag))
    if lag.type not in _MULTIPLIERS:
        raise _err("algorithm.lagrange.type", lag.type, f"one of {list(LAGRANGE_TYPES)}")
    cls = _MULTIPLIERS[lag.type]
    accepted = set(inspect.signature(cls).parameters) - {"cost_limit"}
    kwargs = {k: v for k, v in asdict(lag).items() if k in accepted and v is not None}
    try:
        return cls(cost_limit=cost_limit, **kwargs)
    except (TypeError, ValueError) as err:
        raise ValueError(f"algorithm.lagrange ({lag.type}): {err}") from None


@dataclass(kw_only=True)
class DDPGLagrangianConfig(AlgorithmConfig):
    """DDPG with optional parameter sharing, centralised critic and cost critic.

    Attributes:
        share_params: one actor and critic for all aircraft (IDDPG) or one each (DDPG).
        centralised_critic: critics see the global state and all actions (CTDE).
        cost_critic: a cost critic and a Lagrange multiplier in the actor loss.
        lagrange: the multiplier (used with ``cost_critic`` only).
        n_steps: the critics' targets over this many steps per aircraft
            (:class:`~torchrl_maf.objectives.NStepReturns`; 1: TD(0), the paper's).
        detour_weight: weight in every loss term of the aircraft-steps whose mask offers no
            desired heading (the detour decisions that decide the timeouts; 1: the paper's
            plain mean over the active aircraft).

    Example:
        >>> DDPGLagrangianConfig(name="iddpg_lag", cost_critic=True).lagrange.type
        'dual'
    """

    family: str = "ddpg"
    share_params: bool = True
    centralised_critic: bool = True
    cost_critic: bool = False
    lagrange: LagrangeConfig = field(default_factory=LagrangeConfig)
    n_steps: int = 1
    detour_weight: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        w = self.detour_weight
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not 0 < w < float("inf"):
            raise _err("algorithm.detour_weight", w, "a number > 0")
        if isinstance(self.n_steps, bool) or not isinstance(self.n_steps, int) or self.n_steps < 1:
            raise _err("algorithm.n_steps", self.n_steps, "an integer >= 1")
        for key in ("share_params", "centralised_critic", "cost_critic"):
            if not isinstance(getattr(self, key), bool):
                raise _err(f"algorithm.{key}", getattr(self, key), "true or false")
        if isinstance(self.lagrange, Mapping):
            self.lagrange = LagrangeConfig(**dict(self.lagrange))
        if self.cost_critic:  # a bad multiplier setting fails now, not at the first update
            make_lagrange(self.lagrange, cost_limit=0.01)


def make_networks(
    config: DDPGLagrangianConfig,
    *,
    observation_spec,
    n_agents: int,
    num_cells: int = 256,
    depth: int = 2,
    exit_prior_index: int | None = None,
    max_turn_deg: float = 30.0,
    device="cpu",
) -> dict[str, TensorDictModule | None]:
    """Actor, reward critic and (with ``cost_critic``) cost critic, sized from the specs.

    Example:
        >>> from torchrl_maf.envs import StormAirspaceEnv
        >>> env = StormAirspaceEnv(num_envs=1, n_aircraft=3)
        >>> nets = make_networks(DDPGLagrangianConfig(name="iddpg"), num_cells=8,
        ...                      observation_spec=env.observation_spec, n_agents=3)
        >>> sorted(k for k, v in nets.items() if v is not None)
        ['actor', 'critic']
    """
    obs_dim = int(observation_spec[OBS].shape[-1])
    state_dim = int(observation_spec[STATE].shape[-1])
    common = dict(obs_dim=obs_dim, n_agents=n_agents, num_cells=num_cells, depth=depth)
    critic_kw = dict(
        common,
        state_dim=state_dim,
        centralised=config.centralised_critic,
        share_params=config.share_params,
        device=device,
    )
    return {
        "actor": make_actor(
            share_params=config.share_params,
            exit_prior_index=exit_prior_index,
            max_turn_deg=max_turn_deg,
            device=device,
            **common,
        ),
        "critic": make_critic(**critic_kw),
        "cost_critic": make_critic(out_key=STATE_ACTION_COST_VALUE, **critic_kw)
        if config.cost_critic
        else None,
    }


@register_family("ddpg")
class DDPGLagrangian(Algorithm):
    """The DDPG family on :class:`~torchrl_maf.objectives.DDPGLagrangianLoss`.

    The loss's actor is ``actor -> filter``, so the actor's gradient goes through a
    differentiable filter (MAF-Net). Collection runs under ``ExplorationType.RANDOM``
    (TorchRL's collectors set it) and so does the loss (its ``deterministic_sampling_mode``):
    a filter whose ``explore_escape`` is off flies its escape turn only in deterministic
    rollouts (evaluation), as the recipe's ``train_escape=false`` asks.

    Args:
        config: a :class:`DDPGLagrangianConfig`.
        env: the training env (specs, agent count, observation layout).
        filter: the action filter.
        schedule: the optimisation settings.
        network: ``num_cells``, ``depth`` and ``exit_prior`` (bool) of the actor and critics.
        cost_limit: epsilon of the cost constraint.
        device: where the networks, the filter, the noise and the loss live (the env's
            ``device``: the collector then moves nothing between them).

    Example:
        >>> from torchrl_maf.envs import StormAirspaceEnv
        >>> from torchrl_maf.filters import make_filter
        >>> env = StormAirspaceEnv(num_envs=2, n_aircraft=3, seed=0)
        >>> alg = DDPGLagrangian(DDPGLagrangianConfig(name="iddpg"), env=env,
        ...     filter=make_filter("identity"), schedule=ScheduleConfig(),
        ...     network={"num_cells": 8, "depth": 1})
        >>> td = alg.exploration_policy(env.reset())
        >>> td["agents", "action"].shape
        torch.Size([2, 3, 1])
    """

    config_class = DDPGLagrangianConfig

    def __init__(
        self,
        config: DDPGLagrangianConfig,
        *,
        env,
        filter: TensorDictModule,
        schedule: ScheduleConfig,
        network: Mapping[str, Any],
        cost_limit: float = 0.01,
        device: str | torch.device = "cpu",
    ) -> None:
        self.config, self.schedule, self.filter = config, schedule, filter
        self.device = torch.device(device)
        self._net_kw: dict[str, Any] = dict(
            num_cells=int(network.get("num_cells", 256)), depth=int(network.get("depth", 2))
        )
        if network.get("exit_prior", False):  # learn a correction to straight-to-exit
            self._net_kw.update(
                exit_prior_index=env.obs_layout["exit_bearing_rel"].start,
                max_turn_deg=float(env.config.max_turn_deg),
            )
        self.n_agents = int(env.n_agents)
        self.obs_dim = int(env.observation_spec[OBS].shape[-1])
        # the build steps in this order (the networks draw their initial weights first, so a
        # variant that keeps make_networks starts from the same weights); each is a hook
        nets = self.make_networks(env)
        for net in (*nets.values(), filter):  # before the loss copies their parameters
            if net is not None:
                net.to(self.device)
        self.actor = nets["actor"]  # observation -> action: what a policy file holds
        self.policy = TensorDictSequential(self.actor, filter)
        self.noise = self.make_noise(env).to(self.device)
        self.exploration_policy = self.make_exploration_policy()
        self.loss = self.make_loss(nets, lagrange=self.make_multiplier(cost_limit=cost_limit))
        self.loss.to(self.device)  # the multiplier's buffers; before targets and optimisers
        self.target_updater = self.make_target_updater()
        self.actor_params = self.actor_parameters()
        self.critic_params = self.critic_parameters()
        self.opt_actor = self.make_optimiser(self.actor_params, lr=float(schedule.lr_actor))
        self.opt_critic = self.make_optimiser(self.critic_params, lr=float(schedule.lr_critic))

    # ---- hooks: what a variant of the family changes (see algorithms/rule_residual.py)
    #: the key the exploration noise perturbs (the actor's output the critics judge)
    noise_key = ACTION
    #: exploration noise in units of the schedule's sigma
    sigma_scale = 1.0

    def make_networks(self, env) -> dict[str, TensorDictModule | None]:
        """``actor`` (observation -> action), ``critic`` and ``cost_critic`` (or None)."""
        return make_networks(
            self.config,
            observation_spec=env.observation_spec,
            n_agents=self.n_agents,
            **self._net_kw,
        )

    def make_noise(self, env) -> AdditiveGaussianModule:
        """The exploration noise on :attr:`noise_key`, annealed over the schedule's frames."""
        s = self.schedule
        return AdditiveGaussianModule(
            spec=env.full_action_spec_unbatched[ACTION],
            sigma_init=float(s.sigma_init) * self.sigma_scale,
            sigma_end=float(s.sigma_end) * self.sigma_scale,
            annealing_num_steps=int(s.anneal_frames),
            action_key=self.noise_key,
        )

    def make_exploration_policy(self) -> TensorDictModule:
        """What the collector flies: actor, noise, filter."""
        return TensorDictSequential(self.actor, self.noise, self.filter)

    def make_multiplier(self, *, cost_limit: float):
        """The Lagrange multiplier of the cost term (``config.lagrange``), None without a
        cost critic. A variant with another multiplier returns any object with ``value``
        (a detached scalar tensor), ``update(J_c)`` and ``state_dict`` (a module)."""
        if not self.config.cost_critic:
            return None
        return make_lagrange(self.config.lagrange, cost_limit=float(cost_limit))

    #: the loss :meth:`make_loss` builds: ``(actor, critic, cost_critic, *, lagrange)``, e.g.
    #: a subclass of DDPGLagrangianLoss with another actor objective or target
    loss_class: ClassVar[type[DDPGLagrangianLoss]] = DDPGLagrangianLoss

    def make_loss(self, nets: Mapping[str, Any], *, lagrange) -> DDPGLagrangianLoss:
        """The TorchRL loss on :meth:`loss_actor_network` and the critics, with its TD(0)
        value estimator and sampling mode set."""
        loss = self.loss_class(
            self.loss_actor_network(), nets["critic"], nets["cost_critic"], lagrange=lagrange
        )
        loss.make_value_estimator(ValueEstimators.TD0, gamma=float(self.schedule.gamma))
        # TorchRL runs a loss under DETERMINISTIC by default; this one evaluates the policy as
        # it was collected (RANDOM), so a filter with explore_escape off learns without its
        # escape turn, as it flew (the noise module is not part of the loss's actor)
        loss.deterministic_sampling_mode = ExplorationType.RANDOM
        return loss

    def make_target_updater(self):
        """The target-network update :meth:`update` steps after each gradient step."""
        return ForeachSoftUpdate(self.loss, tau=float(self.schedule.tau))

    def actor_parameters(self) -> list[torch.nn.Parameter]:
        """The tensors the actor optimiser steps (the loss's trainable actor parameters; a
        frozen filter inside the loss's actor is left out)."""
        return [p for p in self.loss.actor_network_params.values(True, True) if p.requires_grad]

    def critic_parameters(self) -> list[torch.nn.Parameter]:
        """The tensors the critic optimiser steps: reward critic, then cost critic."""
        params = list(self.loss.value_network_params.values(True, True))
        if self.loss.use_cost:
            params += list(self.loss.cost_network_params.values(True, True))
        return params

    def make_optimiser(self, params: list[torch.nn.Parameter], *, lr: float):
        """One parameter group's optimiser (Adam)."""
        # foreach: one kernel per step for all tensors (CPU defaults to a Python loop)
        return torch.optim.Adam(params, lr=lr, foreach=True)

    def loss_actor_network(self) -> TensorDictModule:
        """The module the actor loss differentiates and the critics judge: actor -> filter,
        so the gradient goes through a differentiable filter (the paper's design)."""
        return TensorDictSequential(self.actor, self.filter)

    def replay_data(self, batch: TensorDictBase) -> TensorDictBase:
        """The batch as n-step transitions when ``n_steps > 1`` (the rewards the loss reads,
        now: call after ``loss.set_keys``), with per-aircraft loss weights when
        ``detour_weight != 1``."""
        k = self.loss.tensor_keys
        if self.config.n_steps > 1:
            batch = NStepReturns(
                n_steps=self.config.n_steps,
                gamma=float(self.schedule.gamma),
                reward_keys=[k.reward, k.cost] if self.loss.use_cost else [k.reward],
            )(batch)
        if self.config.detour_weight != 1.0:
            # no desired bin (value 1) in the mask of the transition's first state
            detour = ~(batch.get(ACTION_MASK) == 1.0).any(-1, keepdim=True)
            w = 1.0 + (float(self.config.detour_weight) - 1.0) * detour.to(torch.float32)
            batch = batch.clone(False)
            batch.set(k.loss_weight, w)
        return batch

    def on_batch(self, stats: Mapping[str, float], frames: int) -> None:
        if self.loss.use_cost and stats["aircraft_done"]:
            self.loss.lagrange.update(stats["los"])  # J_c: per-aircraft LOS rate
        self.noise.step(frames)

    def actor_learns(self) -> bool:
        """Whether this update steps the actor (a variant may train its critics first)."""
        return True

    def actor_regulariser(self, batch: TensorDictBase, out: TensorDictBase):
        """An extra term of the actor's loss (None: none); may add diagnostics to ``out``."""
        return None

    def update(self, batch: TensorDictBase) -> TensorDictBase:
        out = self.loss(batch)
        learns = self.actor_learns()
        total = out["loss_actor"] + out["loss_value"] if learns else out["loss_value"]
        if self.loss.use_cost:
            total = total + out["loss_cost_value"]
        extra = self.actor_regulariser(batch, out) if learns else None
        if extra is not None:
            total = total + extra
        self.opt_actor.zero_grad(set_to_none=True)
        self.opt_critic.zero_grad(set_to_none=True)
        total.backward()
        clip = self.schedule.grad_clip
        if learns:
            torch.nn.utils.clip_grad_norm_(self.actor_params, clip, foreach=True)
        torch.nn.utils.clip_grad_norm_(self.critic_params, clip, foreach=True)
        if learns:
            self.opt_actor.step()
        self.opt_critic.step()
        self.target_updater.step()
        return out.detach()

    def state_dict(self) -> dict[str, Any]:
        return {
            "loss": self.loss.state_dict(),
            "opt_actor": self.opt_actor.state_dict(),
            "opt_critic": self.opt_critic.state_dict(),
            "noise": self.noise.state_dict(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.loss.load_state_dict(state["loss"])
        self.opt_actor.load_state_dict(state["opt_actor"])
        self.opt_critic.load_state_dict(state["opt_critic"])
        self.noise.load_state_dict(state["noise"])

    @property
    def log_values(self) -> dict[str, float]:
        return {"lagrangian": float(self.loss.lagrangian), "sigma": float(self.noise.sigma)}

    def postfix(self, row: Mapping[str, Any]) -> dict[str, str]:
        return {"lam": f"{row['lagrangian']:.2f}"}

    @property
    def actor_kwargs(self) -> dict[str, Any]:
        return dict(
            obs_dim=self.obs_dim,
            n_agents=self.n_agents,
            share_params=bool(self.config.share_params),
            **self._net_kw,
        )
