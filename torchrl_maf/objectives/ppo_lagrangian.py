"""PPOLagrangianLoss: TorchRL's ClipPPOLoss with a cost critic and a Lagrange multiplier.

The Lagrangian PPO of the safe-RL literature (OmniSafe's ``PPOLag``): a second value head
``V_c`` estimates the discounted cost, its GAE gives a cost advantage ``A_c``, and the clipped
surrogate is taken on the combined advantage

    A = (A_r - lambda A_c) / (1 + lambda)

(the same normalisation as :class:`~torchrl_maf.objectives.DDPGLagrangianLoss`: the step size
stays bounded as lambda grows). lambda is held inside the loss (``loss.lagrange``, checkpointed
with it) and is detached: it moves by dual ascent on the measured cost J_c once per collected
batch (``loss.lagrange.update(J_c)``), never by the policy's gradient. The reward critic,
the clipping, the entropy bonus and the keys are ClipPPOLoss's own.

Multi-agent data: the cost, the cost value and the cost advantage are per aircraft
(``[..., n_agents, 1]``), like TorchRL's multi-agent reward and value.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.objectives import ClipPPOLoss, ValueEstimators
from torchrl.objectives.utils import distance_loss
from torchrl.objectives.value import GAE

from torchrl_maf import keys

from .lagrange import LagrangeMultiplier, PIDLagrangeMultiplier

__all__ = ["PPOLagrangianLoss"]


class PPOLagrangianLoss(ClipPPOLoss):
    """Clipped PPO on ``(A_r - lambda A_c) / (1 + lambda)``, with a cost critic.

    Args:
        actor_network: the stochastic policy (a ``ProbabilisticActor``), as ClipPPOLoss's.
        critic_network: the reward value ``V_r``, writing ``tensor_keys.value``.
        cost_network: the cost value ``V_c``, writing ``tensor_keys.cost_value``; trained on
            its GAE target with ClipPPOLoss's ``loss_critic_type`` and ``critic_coeff``.
        lagrange: a :class:`LagrangeMultiplier` or :class:`PIDLagrangeMultiplier` (default:
            dual ascent with the paper's cost limit 0.01).
        **kwargs: ClipPPOLoss's keyword arguments (``clip_epsilon``, ``entropy_coeff``, ...).

    Keys (``set_keys``): ClipPPOLoss's, plus ``cost`` (per-aircraft cost, read under
    ``"next"``), ``cost_value``, ``cost_advantage`` and ``cost_value_target``.

    Call :meth:`estimate` on each collected batch (both GAEs, without gradient) before
    sampling minibatches from it, as the reward GAE alone is called for ClipPPOLoss.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import ProbabilisticActor, TanhNormal
        >>> from tensordict.nn import NormalParamExtractor
        >>> net = torch.nn.Sequential(torch.nn.Linear(3, 2), NormalParamExtractor())
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(net, in_keys=["obs"], out_keys=["loc", "scale"]),
        ...     in_keys=["loc", "scale"], distribution_class=TanhNormal, return_log_prob=True)
        >>> v_r = TensorDictModule(torch.nn.Linear(3, 1), ["obs"], ["state_value"])
        >>> v_c = TensorDictModule(torch.nn.Linear(3, 1), ["obs"], ["state_cost_value"])
        >>> loss = PPOLagrangianLoss(actor, v_r, v_c)
        >>> loss.set_keys(cost="cost", cost_value="state_cost_value")
        >>> _ = loss.make_value_estimator(ValueEstimators.GAE, gamma=0.95, lmbda=0.9)
        >>> flag = torch.zeros(6, 1, dtype=torch.bool)
        >>> with torch.no_grad():  # as a collector samples
        ...     td = actor(TensorDict({"obs": torch.randn(6, 3)}, [6]))
        >>> td["next"] = TensorDict({"obs": torch.randn(6, 3), "reward": torch.randn(6, 1),
        ...     "cost": torch.ones(6, 1), "done": flag, "terminated": flag}, [6])
        >>> td = loss.estimate(td)
        >>> _ = loss.lagrange.update(0.51)  # J_c above the limit: lambda rises to 0.025
        >>> sorted(k for k in loss(td).keys() if k.startswith("loss"))
        ['loss_cost_critic', 'loss_critic', 'loss_entropy', 'loss_objective']
    """

    @dataclass
    class _AcceptedKeys(ClipPPOLoss._AcceptedKeys):
        """ClipPPOLoss's keys, plus the cost's.

        Attributes:
            cost: per-aircraft cost (1 in a step with a loss of separation), under ``"next"``.
            cost_value: the cost critic's output.
            cost_advantage: the cost GAE's advantage.
            cost_value_target: the cost GAE's value target (the cost critic's regression
                target).
        """

        cost: NestedKey = keys.COST
        cost_value: NestedKey = keys.agents("state_cost_value")
        cost_advantage: NestedKey = "cost_advantage"
        cost_value_target: NestedKey = "cost_value_target"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(
        self,
        actor_network: TensorDictModule,
        critic_network: TensorDictModule,
        cost_network: TensorDictModule,
        *,
        lagrange: LagrangeMultiplier | PIDLagrangeMultiplier | None = None,
        **kwargs,
    ) -> None:
        super().__init__(actor_network, critic_network, **kwargs)
        # a plain submodule (not functional): loss.parameters() trains it, state_dict saves it
        self.cost_critic = cost_network
        self.lagrange = lagrange if lagrange is not None else LagrangeMultiplier()
        self._cost_estimator = None

    # ------------------------------------------------------------------ keys / estimators
    def _forward_value_estimator_keys(self, **kwargs) -> None:
        super()._forward_value_estimator_keys(**kwargs)
        k = self.tensor_keys
        if getattr(self, "_cost_estimator", None) is not None:
            self._cost_estimator.set_keys(
                advantage=k.cost_advantage, value_target=k.cost_value_target,
                value=k.cost_value, reward=k.cost, done=k.done, terminated=k.terminated,
            )  # fmt: skip

    def make_value_estimator(self, value_type: ValueEstimators | None = None, **hyperparams):
        """ClipPPOLoss's estimator for the reward, and a GAE of the same ``gamma`` and
        ``lmbda`` for the cost (only ``ValueEstimators.GAE`` is supported)."""
        value_type = value_type or ValueEstimators.GAE
        if value_type != ValueEstimators.GAE:
            raise ValueError(
                f"value_type={value_type!r} is invalid: PPOLagrangianLoss supports "
                "ValueEstimators.GAE only (the cost advantage is a GAE too)"
            )
        super().make_value_estimator(value_type, **hyperparams)
        reward_gae = self._value_estimator  # its gamma and lmbda (the given or the defaults)
        self._cost_estimator = GAE(
            gamma=float(reward_gae.gamma), lmbda=float(reward_gae.lmbda),
            value_network=self.cost_critic,
        )  # fmt: skip
        self._forward_value_estimator_keys()
        return self

    @property
    def cost_estimator(self) -> GAE:
        """The cost GAE (writes ``cost_advantage`` and ``cost_value_target``)."""
        if self._cost_estimator is None:
            self.make_value_estimator()
        return self._cost_estimator

    @torch.no_grad()
    def estimate(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Both GAEs on a collected batch (in place, no gradient): ``advantage`` and
        ``value_target`` of the reward, ``cost_advantage`` and ``cost_value_target``."""
        self.value_estimator(
            tensordict,
            params=self.critic_network_params,
            target_params=self.target_critic_network_params,
        )
        self.cost_estimator(tensordict)
        return tensordict

    # ------------------------------------------------------------------ loss
    @property
    def lagrangian(self) -> torch.Tensor:
        """Current lambda, detached."""
        return self.lagrange.value

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """ClipPPOLoss's terms on the combined advantage, plus ``loss_cost_critic`` and the
        diagnostics ``lagrangian`` and ``cost_advantage`` (the minibatch's mean A_c)."""
        k = self.tensor_keys
        td = tensordict.clone(False)
        adv_c = td.get(k.cost_advantage, None)
        if adv_c is None:
            raise KeyError(
                f"no {k.cost_advantage!r} in the batch: call loss.estimate(batch) on each "
                "collected batch before sampling minibatches from it"
            )
        lam = self.lagrangian.to(adv_c.dtype)
        td.set(k.advantage, (td.get(k.advantage) - lam * adv_c) / (1.0 + lam))
        out = super().forward(td)
        v_c = self.cost_critic(td.select(*self.cost_critic.in_keys)).get(k.cost_value)
        err = distance_loss(td.get(k.cost_value_target), v_c, loss_function=self.loss_critic_type)
        coeff = 1.0 if self.critic_coeff is None else self.critic_coeff
        out.set("loss_cost_critic", coeff * err.mean())
        out.set("lagrangian", lam.clone())
        out.set("cost_advantage", adv_c.mean().detach())
        return out

    @property
    def out_keys(self) -> list[str]:
        """ClipPPOLoss's entries, then ``loss_cost_critic``, ``lagrangian`` and
        ``cost_advantage``."""
        return [*super().out_keys, "loss_cost_critic", "lagrangian", "cost_advantage"]

    @out_keys.setter
    def out_keys(self, values) -> None:
        self._out_keys = values
