"""DDPGLagrangianLoss: DDPG with a reward critic, a cost critic and a Lagrange multiplier.

The reward critic is trained exactly as in TorchRL's :class:`~torchrl.objectives.DDPGLoss`
(TD(0) target from target networks). A cost critic of the same form, with its own target,
estimates the discounted cost ``Q_c``. The actor minimises the normalised Lagrangian

    L_actor = (-Q_r(s, pi(s)) + lambda Q_c(s, pi(s))) / (1 + lambda)

(OmniSafe's off-policy form; the paper's Eq. 27 without the normalisation is the same
gradient direction up to the scale 1/(1 + lambda), which keeps the actor's step size bounded
as lambda grows). lambda is held *inside* the loss (``loss.lagrange``) so it is checkpointed
with it, and is detached in the actor loss: it is updated by dual ascent on the measured cost
(``loss.lagrange.update(J_c)``), never by the actor's gradient.

Multi-agent data: every per-aircraft key lives under ``"agents"`` with batch ``[B, N]``.
Aircraft that are inactive in the transition's first state (waiting to enter, or already
finished) contribute nothing to any loss term: each term is a mean over the active
(transition, aircraft) pairs only.

Without a cost critic (``cost_network=None``) the loss is plain (I)DDPG: the project's
``ddpg`` and ``iddpg`` algorithms use this same class with the cost term off, so every
algorithm shares one masking and target code path.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule, ValueEstimators
from torchrl.objectives.utils import distance_loss
from torchrl.objectives.value import TD0Estimator

from torchrl_maf import keys

from .lagrange import LagrangeMultiplier, PIDLagrangeMultiplier
from .masked import loss_mask, masked_mean
from .multistep import STEPS_TO_NEXT_OBS

__all__ = ["DDPGLagrangianLoss"]


class DDPGLagrangianLoss(LossModule):
    """Multi-agent DDPG loss with an optional cost critic and Lagrange multiplier.

    Args:
        actor_network: the deterministic policy used in the actor loss and (with target
            parameters) in the TD target. Pass ``TensorDictSequential(actor, filter)`` so that
            the actor's gradient goes through the (frozen, differentiable) action filter.
        value_network: the reward critic, writing ``tensor_keys.state_action_value``.
        cost_network: the cost critic, writing ``tensor_keys.cost_value``; ``None`` turns the
            cost term off (plain DDPG / IDDPG).
        lagrange: a :class:`LagrangeMultiplier` or :class:`PIDLagrangeMultiplier`; defaults
            to a dual-ascent multiplier with the paper's cost limit 0.01 when a cost critic
            is given.
        loss_function: ``"l2"``, ``"l1"`` or ``"smooth_l1"`` for both critics.
        delay_actor: use a target actor in the TD target (DDPG as in the paper).
        delay_value: use target critics.

    Keys (``set_keys``): ``state_action_value``, ``cost_value``, ``reward``, ``cost``,
    ``done``, ``terminated``, ``active``, ``steps_to_next_obs``, ``loss_weight``; defaults are the ``("agents", ...)`` keys of
    :class:`~torchrl_maf.envs.StormAirspaceEnv`.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_maf.modules import make_actor, make_critic
        >>> actor = make_actor(obs_dim=4, n_agents=2, num_cells=8)
        >>> q_r = make_critic(obs_dim=4, n_agents=2, state_dim=3, num_cells=8)
        >>> q_c = make_critic(obs_dim=4, n_agents=2, state_dim=3, num_cells=8,
        ...                   out_key=("agents", "state_action_cost_value"))
        >>> loss = DDPGLagrangianLoss(actor, q_r, q_c)
        >>> loss.make_value_estimator(ValueEstimators.TD0, gamma=0.95)
        >>> def obs(): return {("agents", "observation"): torch.randn(5, 2, 4),
        ...                    ("agents", "active"): torch.ones(5, 2, 1, dtype=torch.bool),
        ...                    "state": torch.randn(5, 3)}
        >>> flag = torch.zeros(5, 2, 1, dtype=torch.bool)
        >>> td = TensorDict({**obs(), ("agents", "action"): torch.rand(5, 2, 1),
        ...     "next": TensorDict({**obs(), ("agents", "reward"): torch.randn(5, 2, 1),
        ...         ("agents", "cost"): torch.zeros(5, 2, 1), ("agents", "done"): flag,
        ...         ("agents", "terminated"): flag}, [5])}, [5])
        >>> out = loss(td)
        >>> sorted(k for k in out.keys() if k.startswith("loss"))
        ['loss_actor', 'loss_cost_value', 'loss_value']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            state_action_value: reward-critic output.
            cost_value: cost-critic output.
            reward: per-aircraft reward, read under ``"next"``.
            cost: per-aircraft cost, read under ``"next"``.
            done: per-aircraft done flag, read under ``"next"``.
            terminated: per-aircraft terminated flag, read under ``"next"`` (no bootstrap).
            active: per-aircraft active flag of the transition's first state (loss mask).
            loss_weight: optional per-aircraft weight of every loss term (a weighted mean
                over the active aircraft; absent: the plain mean).
            steps_to_next_obs: per-aircraft window length ``k`` of n-step transitions
                (:class:`~torchrl_maf.objectives.NStepReturns`): the bootstrap is discounted
                by ``gamma ** k``; absent, by ``gamma`` (TD(0)).
        """

        state_action_value: NestedKey = keys.STATE_ACTION_VALUE
        cost_value: NestedKey = keys.STATE_ACTION_COST_VALUE
        reward: NestedKey = keys.REWARD
        cost: NestedKey = keys.COST
        done: NestedKey = keys.AGENT_DONE
        terminated: NestedKey = keys.AGENT_TERMINATED
        active: NestedKey = keys.ACTIVE
        steps_to_next_obs: NestedKey = STEPS_TO_NEXT_OBS
        loss_weight: NestedKey = keys.agents("loss_weight")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0

    actor_network: TensorDictModule
    value_network: TensorDictModule
    cost_network: TensorDictModule
    actor_network_params: TensorDictParams
    value_network_params: TensorDictParams
    cost_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    target_value_network_params: TensorDictParams
    target_cost_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: TensorDictModule,
        value_network: TensorDictModule,
        cost_network: TensorDictModule | None = None,
        *,
        lagrange: LagrangeMultiplier | PIDLagrangeMultiplier | None = None,
        loss_function: str = "l2",
        delay_actor: bool = True,
        delay_value: bool = True,
    ) -> None:
        if loss_function not in ("l2", "l1", "smooth_l1"):
            raise ValueError(
                f"loss_function={loss_function!r} is invalid: expected 'l2', 'l1' or 'smooth_l1'"
            )
        if lagrange is not None and cost_network is None:
            raise ValueError(
                "lagrange given without a cost_network: the multiplier weighs the "
                "cost critic, pass both or neither"
            )
        super().__init__()
        self.loss_function = loss_function
        self.use_cost = cost_network is not None
        self.convert_to_functional(actor_network, "actor_network", create_target_params=delay_actor)
        self.convert_to_functional(value_network, "value_network", create_target_params=delay_value)
        if self.use_cost:
            self.convert_to_functional(
                cost_network, "cost_network", create_target_params=delay_value
            )
            self.lagrange = lagrange if lagrange is not None else LagrangeMultiplier()
        else:
            self.lagrange = None
        self.gamma = 0.99
        self._in_keys = None
        self._value_estimator = None
        self._cost_estimator = None

    # ------------------------------------------------------------------ keys / estimator
    def _forward_value_estimator_keys(self, **kwargs) -> None:
        # set_keys reaches the estimators: the reward (or cost) they read and the value key
        k = self.tensor_keys
        flags = dict(done=k.done, terminated=k.terminated, steps_to_next_obs=k.steps_to_next_obs)
        if self._value_estimator is not None:
            self._value_estimator.set_keys(value=k.state_action_value, reward=k.reward, **flags)
        if self._cost_estimator is not None:
            self._cost_estimator.set_keys(value=k.cost_value, reward=k.cost, **flags)
        self._in_keys = None

    @property
    def in_keys(self):
        if self._in_keys is None:
            k = self.tensor_keys
            nets = [self.actor_network, self.value_network]
            if self.use_cost:
                nets.append(self.cost_network)
            keys = {k.active, k.steps_to_next_obs, k.loss_weight}
            for net in nets:
                keys.update(net.in_keys)
                keys.update(
                    ("next", *((key,) if isinstance(key, str) else key)) for key in net.in_keys
                )
            for key in (k.reward, k.done, k.terminated) + ((k.cost,) if self.use_cost else ()):
                keys.add(("next", *key) if isinstance(key, tuple) else ("next", key))
            self._in_keys = sorted(keys, key=str)
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    def make_value_estimator(self, value_type: ValueEstimators | None = None, **hyperparams):
        """A TorchRL :class:`~torchrl.objectives.value.TD0Estimator` for each critic (the
        cost critic's reads the cost as its reward); only TD(0) is supported (off-policy
        one-step targets), ``gamma`` is its argument. Keys set later with ``set_keys`` reach
        the estimators."""
        value_type = value_type or ValueEstimators.TD0
        if value_type != ValueEstimators.TD0:
            raise ValueError(
                f"value_type={value_type!r} is invalid: DDPGLagrangianLoss "
                "supports ValueEstimators.TD0 only"
            )
        bad = set(hyperparams) - {"gamma"}
        if bad:
            raise ValueError(f"unknown TD0 hyperparameters {sorted(bad)}; allowed: ['gamma']")
        gamma = float(hyperparams.get("gamma", self.gamma))
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma={gamma!r} is invalid: expected 0 <= gamma <= 1")
        self.gamma = gamma
        self.value_type = value_type
        # the loss computes the next values itself (_targets), on the keys the networks read
        self._value_estimator = TD0Estimator(gamma=gamma, value_network=None)
        if self.use_cost:
            self._cost_estimator = TD0Estimator(gamma=gamma, value_network=None)
        self._forward_value_estimator_keys()

    # ------------------------------------------------------------------ bound networks
    def _net(self, name: str, which: str = "online") -> TensorDictModule:
        """The module ``name`` bound to its ``online``, ``target`` or ``frozen`` parameters
        (frozen: the online ones, detached: the actor loss reads the critics so).

        TorchRL's losses swap each parameter set into one module per call (``to_module``),
        eight swaps per update here, which cost about as much as the networks' forward
        passes at the trained sizes. This loss keeps one copy of the module per parameter
        set instead, bound once to those tensors: the optimisers, the soft update and
        ``load_state_dict`` write into them in place, so the copies stay current. ``to``,
        ``cuda`` or ``double`` replace the tensors (``_apply``) and drop the copies.
        """
        cache = self.__dict__.setdefault("_bound_nets", {})
        net = cache.get((name, which))
        if net is None:
            module = getattr(self, name)
            params = getattr(self, f"{name}_params")
            if which == "online":
                params.to_module(module)  # the module's own tensors: a no-op unless moved
                net = module
            else:
                net = copy.deepcopy(module)
                bound = getattr(self, f"target_{name}_params") if which == "target" else None
                (params.detach() if bound is None else bound).to_module(net)
            cache[(name, which)] = net
        return net

    def _apply(self, fn, *args, **kwargs):
        self.__dict__.pop("_bound_nets", None)
        return super()._apply(fn, *args, **kwargs)

    # ------------------------------------------------------------------ loss terms
    @property
    def lagrangian(self) -> torch.Tensor:
        """Current lambda (0 when the cost term is off), detached."""
        if self.lagrange is None:
            return torch.zeros(())
        return self.lagrange.value

    def network_in_keys(self) -> set[NestedKey]:
        """The keys the actor and the critics read (of a state: prefix ``"next"`` for the
        next one's)."""
        keys = set(self.actor_network.in_keys) | set(self.value_network.in_keys)
        if self.use_cost:
            keys |= set(self.cost_network.in_keys)
        return keys

    def next_values(self, next_td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The target networks' ``Q_r`` and ``Q_c`` (None without a cost critic) of the next
        state and the target actor's action there, without gradient: the values the TD(0)
        targets bootstrap from. A variant of the targets (TD3's twin minimum and smoothed
        target action) overrides this."""
        k = self.tensor_keys
        # the keys the networks read only (cheaper than the estimator's own step_mdp of the
        # whole batch)
        keys = self.network_in_keys()
        td = self._net("actor_network", "target")(next_td.select(*keys, strict=False).copy())
        q_r = self._net("value_network", "target")(td).get(k.state_action_value)
        q_c = None
        if self.use_cost:
            q_c = self._net("cost_network", "target")(td).get(k.cost_value)
        return q_r, q_c

    def _targets(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor | None]:
        if self._value_estimator is None:
            self.make_value_estimator(gamma=self.gamma)
        with torch.no_grad():
            q_r, q_c = self.next_values(tensordict.get("next"))
            y_r = self._value_estimator.value_estimate(tensordict, next_value=q_r)
            y_c = None
            if self.use_cost:
                y_c = self._cost_estimator.value_estimate(tensordict, next_value=q_c)
        return y_r, y_c

    def critic_loss(
        self,
        name: str,
        key: NestedKey,
        tensordict: TensorDictBase,
        target: torch.Tensor,
        mask: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Critic ``name``'s (``value_network`` or ``cost_network``) masked regression loss
        on ``target``, and its prediction at ``key`` (for the diagnostics)."""
        net = self._net(name)
        pred = net(tensordict.select(*net.in_keys, strict=False).copy()).get(key)
        err = distance_loss(pred, target, loss_function=self.loss_function)
        return masked_mean(err, mask), pred

    def _weights(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The loss mask: the active flags, times ``loss_weight`` when the batch has one."""
        k = self.tensor_keys
        return loss_mask(tensordict, active_key=k.active, weight_key=k.loss_weight)

    def loss_value(self, tensordict: TensorDictBase) -> dict[str, torch.Tensor]:
        """The reward-critic loss (and the cost-critic loss when enabled)."""
        k = self.tensor_keys
        mask = self._weights(tensordict)
        y_r, y_c = self._targets(tensordict)
        loss_r, pred_r = self.critic_loss(
            "value_network", k.state_action_value, tensordict, y_r, mask
        )
        out = {
            "loss_value": loss_r,
            "pred_value": masked_mean(pred_r.detach(), mask),
            "target_value": masked_mean(y_r, mask),
        }
        if self.use_cost:
            loss_c, pred_c = self.critic_loss("cost_network", k.cost_value, tensordict, y_c, mask)
            out.update(
                loss_cost_value=loss_c,
                pred_cost_value=masked_mean(pred_c.detach(), mask),
                target_cost_value=masked_mean(y_c, mask),
            )
        return out

    def loss_actor(self, tensordict: TensorDictBase) -> dict[str, torch.Tensor]:
        """The actor loss (``loss_actor``): -Q_r, or the normalised Lagrangian with the cost
        critic (then also ``actor_cost_value``, Q_c of the policy's action)."""
        k = self.tensor_keys
        mask = self._weights(tensordict)
        keys = self.network_in_keys()
        td = self._net("actor_network")(tensordict.select(*keys, strict=False).detach().copy())
        # critics are read with detached parameters: the actor loss trains the actor only
        q_r = self._net("value_network", "frozen")(td).get(k.state_action_value)
        if not self.use_cost:
            return {"loss_actor": masked_mean(-q_r, mask)}
        q_c = self._net("cost_network", "frozen")(td).get(k.cost_value)
        lam = self.lagrangian.to(q_r.dtype)
        loss = masked_mean((-q_r + lam * q_c) / (1.0 + lam), mask)
        return {"loss_actor": loss, "actor_cost_value": masked_mean(q_c.detach(), mask)}

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """All loss terms and diagnostics (:attr:`out_keys`), as a TensorDict of scalars."""
        out = {**self.loss_value(tensordict), **self.loss_actor(tensordict)}
        out["lagrangian"] = self.lagrangian.clone()
        return TensorDict(out, batch_size=[])

    @property
    def out_keys(self) -> list[str]:
        """The entries of :meth:`forward`'s output: the losses (``loss_*``, to sum and
        backpropagate) and their diagnostics."""
        keys = ["loss_value", "pred_value", "target_value"]
        if self.use_cost:
            keys += ["loss_cost_value", "pred_cost_value", "target_cost_value"]
            keys += ["actor_cost_value"]
        return [*keys, "loss_actor", "lagrangian"]
