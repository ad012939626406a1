"""Actor and critic builders on TorchRL's MultiAgentMLP.

The actor is decentralised: each aircraft maps its own local observation to a heading change
in [-1, 1] (tanh). Critics come in two forms:

* centralised (CTDE): each aircraft's Q value sees its own observation and action, the global
  ``"state"`` and every aircraft's action. The network is shared across aircraft (the aircraft
  are interchangeable), and the own observation tells it whose value it is computing.
* local: each aircraft's Q value sees only its own observation and action (independent
  learners, the paper's DDPG baseline uses these with no parameter sharing).

Actions of inactive aircraft (waiting or finished) are zeroed in a centralised critic's input:
the environment ignores them, so they would only be noise to the critic.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MultiAgentMLP

__all__ = [
    "make_actor",
    "make_critic",
    "AgentMLP",
    "AnyAgentCountMLP",
    "ExitPriorHead",
    "CentralCriticInput",
    "LocalCriticInput",
]

from torchrl_maf.keys import ACTION, ACTION_MASK, ACTIVE, STATE, STATE_ACTION_VALUE
from torchrl_maf.keys import OBSERVATION as OBS


def _check_positive(name: str, value: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name}={value!r} is invalid: expected an integer >= 1")


class AgentMLP(MultiAgentMLP):
    """TorchRL's MultiAgentMLP, with a direct forward when the parameters are shared.

    MultiAgentMLP's shared-parameter forward swaps its parameters into a stateless copy of
    the network on every call (``to_module``); at the sizes trained here that costs about as
    much as the layers. This subclass runs the same layers on the same parameters directly
    (``F.linear``, then each parameter-free layer), so outputs are bit for bit those of
    MultiAgentMLP and the state dict is the same. Independent parameters
    (``share_params=False``), ``centralized=True`` and networks with layers other than
    linear ones and activations use MultiAgentMLP's own forward.

    Example:
        >>> mlp = AgentMLP(n_agent_inputs=5, n_agent_outputs=1, n_agents=3,
        ...                centralized=False, share_params=True, num_cells=8, depth=1)
        >>> x = torch.randn(2, 3, 5)
        >>> bool((mlp(x) == MultiAgentMLP.forward(mlp, x)).all())
        True
    """

    def _direct_layers(self) -> list[tuple[int, bool]] | None:
        # [(index, is_linear)] of the stateless net when a direct forward reproduces it
        layers = self.__dict__.get("_direct")
        if layers is None:
            net = self._empty_net
            names = set(self.params.keys(True, True))
            linear = {str(i) for i, m in enumerate(net) if isinstance(m, nn.Linear)}
            ok = (
                isinstance(net, nn.Sequential)
                and self.share_params
                and not self.centralized
                and self.agent_dim == -2
                and all(
                    len(k) == 2 and k[0] in linear and k[1] in ("weight", "bias") for k in names
                )
                and all(isinstance(m, nn.Linear) or not m._modules for m in net)
            )
            layers = [(i, isinstance(m, nn.Linear)) for i, m in enumerate(net)] if ok else []
            self.__dict__["_direct"] = layers
        return layers or None

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        layers = self._direct_layers()
        if layers is None:
            return super().forward(*inputs)
        x = torch.cat(inputs, -1) if len(inputs) > 1 else inputs[0]
        self._pre_forward_check(x)  # MultiAgentMLP's shape error
        return self.run_layers(x, layers)

    def run_layers(self, x: torch.Tensor, layers: list[tuple[int, bool]]) -> torch.Tensor:
        """The stateless net's ``layers`` (from :meth:`_direct_layers`, or a tail of them)
        applied to ``x`` with the current parameters."""
        # read at call time: a loss may have swapped other (target) parameters in
        params, net = self.params, self._empty_net
        for i, is_linear in layers:
            if is_linear:
                key = str(i)
                x = F.linear(x, params.get((key, "weight")), params.get((key, "bias"), None))
            else:
                x = net[i](x)
        return x


class AnyAgentCountMLP(AgentMLP):
    """A shared-parameter, decentralised MultiAgentMLP that takes any number of agents.

    With ``share_params=True`` and ``centralized=False`` the network is one per-agent MLP
    applied to every agent alike, so the agent count only enters MultiAgentMLP's shape
    checks. This module folds the agent dimension into the batch and runs the same network
    with ``n_agents=1``: outputs equal those of a MultiAgentMLP built for the input's agent
    count (same weights), and its state dict has the same keys and shapes, so the weights of
    a shared actor trained with 8 aircraft load into it and fly any count.

    Args:
        **kwargs: MultiAgentMLP's arguments other than ``n_agents``, ``centralized`` and
            ``share_params`` (fixed to 1, False and True).

    Example:
        >>> mlp = AnyAgentCountMLP(n_agent_inputs=5, n_agent_outputs=1, num_cells=8, depth=1)
        >>> mlp(torch.zeros(2, 3, 5)).shape, mlp(torch.zeros(4, 12, 5)).shape
        (torch.Size([2, 3, 1]), torch.Size([4, 12, 1]))
    """

    def __init__(self, **kwargs) -> None:
        super().__init__(n_agents=1, centralized=False, share_params=True, **kwargs)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        x = torch.cat(inputs, -1) if len(inputs) > 1 else inputs[0]
        if x.ndim < 2:
            raise ValueError(
                f"AnyAgentCountMLP input has shape {tuple(x.shape)}: expected [..., n_agents, "
                f"{self.n_agent_inputs}]"
            )
        lead = x.shape[:-1]
        # math.prod, not -1: an empty batch must keep its shape instead of failing to reshape
        out = super().forward(x.reshape(math.prod(lead), 1, x.shape[-1]))
        return out.reshape(*lead, out.shape[-1])

    def __repr__(self) -> str:
        return super().__repr__().replace("n_agents=1", "n_agents=any")


class LocalCriticInput(nn.Module):
    """Concatenate an aircraft's observation and action: [..., N, obs + 1]."""

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return torch.cat([obs, action], -1)


class CentralCriticInput(nn.Module):
    """Per-aircraft input of a centralised critic: own obs, own action, state, all actions.

    Shapes: obs [..., N, O], action [..., N, 1], active [..., N, 1], state [..., S]; output
    [..., N, O + 1 + S + N].
    """

    def forward(
        self, obs: torch.Tensor, action: torch.Tensor, active: torch.Tensor, state: torch.Tensor
    ) -> torch.Tensor:
        n = obs.shape[-2]
        action = action * active.to(action.dtype)  # inactive aircraft's actions carry no signal
        joint = action.squeeze(-1).unsqueeze(-2).expand(*action.shape[:-2], n, n)
        state = state.unsqueeze(-2).expand(*state.shape[:-1], n, state.shape[-1])
        return torch.cat([obs, action, state, joint], -1)


def make_actor(
    *,
    obs_dim: int,
    n_agents: int,
    share_params: bool = True,
    num_cells: int = 256,
    depth: int = 2,
    device: str | torch.device = "cpu",
    action_key=ACTION,
    any_agent_count: bool = False,
    exit_prior_index: int | None = None,
    max_turn_deg: float = 30.0,
    mask_bins: int = 0,
    rule_residual_deg: float | None = None,
    heading_index: int = 2,
    exit_index: int | None = None,
) -> TensorDictModule:
    """The deterministic actor: local observation -> tanh-bounded heading change.

    Args:
        obs_dim: length of ``("agents", "observation")``.
        n_agents: aircraft per scenario.
        share_params: one network for all aircraft (IDDPG) or one each (DDPG).
        num_cells: hidden width.
        depth: hidden layers.
        device: parameter device.
        action_key: where the action is written.
        any_agent_count: with ``share_params``, accept observations of any number of
            aircraft (:class:`AnyAgentCountMLP`; same outputs, same state dict); the policy
            files' loader uses it so a shared actor flies scenarios of any size.
        exit_prior_index: if given, the index of the ``(sin, cos)`` pair of the exit's
            relative bearing in the observation (``obs_layout(cfg)["exit_bearing_rel"]``):
            the network then learns a correction to turning straight at the exit
            (:class:`ExitPriorHead`) instead of the whole heading change.
        max_turn_deg: the env's ``max_turn_deg`` (action 1), used by the exit prior and
            the rule residual only.
        mask_bins: with ``rule_residual_deg``, the mask's length (the network also reads
            ``("agents", "action_mask")``).
        rule_residual_deg: if given, the goal-naming actor of :mod:`.rule_residual`: the
            network writes an intent (an offset from the safe-bin rule's target heading,
            intent 1 = this many degrees) and a head turns it into the action.
        heading_index, exit_index: with ``rule_residual_deg``, where ``(sin h, cos h)`` and
            the exit's relative bearing are in the observation.

    Example:
        >>> actor = make_actor(obs_dim=5, n_agents=3)
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("agents", "observation"): torch.zeros(2, 3, 5)}, [2])
        >>> actor(td)["agents", "action"].shape
        torch.Size([2, 3, 1])
    """
    _check_actor_args(obs_dim, n_agents, num_cells, depth, rule_residual_deg, exit_index, mask_bins)
    n_in = obs_dim + (mask_bins if rule_residual_deg is not None else 0)
    mlp = _actor_mlp(n_in, n_agents, share_params, num_cells, depth, device, any_agent_count)
    if rule_residual_deg is not None:
        from .rule_residual import rule_residual_actor

        return rule_residual_actor(
            mlp,
            heading_index=heading_index,
            exit_index=exit_index,
            max_turn_deg=max_turn_deg,
            residual_deg=float(rule_residual_deg),
            action_key=action_key,
        )
    if exit_prior_index is not None:
        return _exit_prior_actor(mlp, exit_prior_index, obs_dim, max_turn_deg, action_key)
    return TensorDictModule(nn.Sequential(mlp, nn.Tanh()), in_keys=[OBS], out_keys=[action_key])


def _check_actor_args(
    obs_dim: int,
    n_agents: int,
    num_cells: int,
    depth: int,
    rule_residual_deg: float | None,
    exit_index: int | None,
    mask_bins: int,
) -> None:
    """The sizes of :func:`make_actor` are integers >= 1; a rule residual has its inputs."""
    for name, v in (
        ("obs_dim", obs_dim),
        ("n_agents", n_agents),
        ("num_cells", num_cells),
        ("depth", depth),
    ):
        _check_positive(name, v)
    if rule_residual_deg is not None and (exit_index is None or mask_bins < 1):
        raise ValueError(
            f"rule_residual_deg={rule_residual_deg!r} needs exit_index (got {exit_index!r}) "
            f"and mask_bins >= 1 (got {mask_bins!r})"
        )


def _actor_mlp(
    n_in: int,
    n_agents: int,
    share_params: bool,
    num_cells: int,
    depth: int,
    device: str | torch.device,
    any_agent_count: bool,
) -> AgentMLP:
    """The actor's per-aircraft network, ``n_in`` inputs to 1 output (before any head)."""
    kwargs = dict(
        n_agent_inputs=n_in,
        n_agent_outputs=1,
        depth=depth,
        num_cells=num_cells,
        activation_class=nn.ReLU,
        device=device,
    )
    if any_agent_count:
        if not share_params:
            raise ValueError(
                "any_agent_count=True needs share_params=True: independent actors (one "
                "network per aircraft) exist for a fixed aircraft count only"
            )
        return AnyAgentCountMLP(**kwargs)
    return AgentMLP(n_agents=n_agents, centralized=False, share_params=share_params, **kwargs)


def _exit_prior_actor(
    mlp: nn.Module, index: int, obs_dim: int, max_turn_deg: float, action_key
) -> TensorDictModule:
    """The actor with :class:`ExitPriorHead` on ``mlp``, the exit bearing's sin at ``index``."""
    if not isinstance(index, int) or not 0 <= index <= obs_dim - 2:
        raise ValueError(
            f"exit_prior_index={index!r} is invalid: expected an integer in "
            f"[0, {obs_dim - 2}] (the sin of the exit bearing in a {obs_dim}-long observation)"
        )
    head = ExitPriorHead(mlp, index=index, max_turn_deg=float(max_turn_deg))
    return TensorDictModule(head, in_keys=[OBS], out_keys=[action_key])


class ExitPriorHead(nn.Module):
    """``tanh(atanh(prior) + mlp(obs))``: a learned correction to flying straight at the exit.

    ``prior`` is the straight-line policy's action (the exit's relative bearing over the
    largest turn, clipped inside (-1, 1)), so an untrained network already flies close to
    straight-to-exit and exploration starts from that baseline instead of from random
    headings. The output stays in (-1, 1) and differentiable everywhere.

    Args:
        mlp: the per-aircraft network, ``[..., N, obs_dim] -> [..., N, 1]``.
        index: position of the exit bearing's sin in the observation (cos follows it).
        max_turn_deg: the env's largest heading change per step.

    Example:
        >>> head = ExitPriorHead(lambda x: torch.zeros(*x.shape[:-1], 1), index=0,
        ...                      max_turn_deg=30.0)
        >>> obs = torch.tensor([[[0.5, 0.866]]])  # exit 30 deg to the right
        >>> round(float(head(obs)), 3)
        0.999
    """

    def __init__(self, mlp: nn.Module, *, index: int, max_turn_deg: float) -> None:
        super().__init__()
        self.mlp = mlp
        self.index = int(index)
        self.max_turn = math.radians(max_turn_deg)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        i = self.index
        turn = torch.atan2(obs[..., i : i + 1], obs[..., i + 1 : i + 2])
        prior = (turn / self.max_turn).clamp(-0.999, 0.999)
        return torch.tanh(torch.atanh(prior) + self.mlp(obs))


def make_critic(
    *,
    obs_dim: int,
    n_agents: int,
    state_dim: int | None = None,
    centralised: bool = True,
    share_params: bool = True,
    num_cells: int = 256,
    depth: int = 2,
    device: str | torch.device = "cpu",
    out_key=STATE_ACTION_VALUE,
    action_key=ACTION,
    mask_bins: int = 0,
) -> TensorDictModule:
    """A per-aircraft Q(s, a) critic, centralised (CTDE) or local.

    Args:
        obs_dim: length of ``("agents", "observation")``.
        n_agents: aircraft per scenario.
        state_dim: length of the global ``"state"`` (needed when ``centralised``).
        centralised: read the global state and all aircraft's actions.
        share_params: one network for all aircraft, or one each.
        num_cells: hidden width.
        depth: hidden layers.
        device: parameter device.
        out_key: where Q is written, ``[..., N, 1]``.
        action_key: the action it judges (``("agents", "intent")`` for a goal-naming actor).
        mask_bins: if > 0, the critic also reads ``("agents", "action_mask")`` of this
            length, beside the observation.

    Example:
        >>> critic = make_critic(obs_dim=5, n_agents=3, state_dim=7)
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("agents", "observation"): torch.zeros(2, 3, 5),
        ...                  ("agents", "action"): torch.zeros(2, 3, 1),
        ...                  ("agents", "active"): torch.ones(2, 3, 1, dtype=torch.bool),
        ...                  "state": torch.zeros(2, 7)}, [2])
        >>> critic(td)["agents", "state_action_value"].shape
        torch.Size([2, 3, 1])
    """
    for name, v in (
        ("obs_dim", obs_dim),
        ("n_agents", n_agents),
        ("num_cells", num_cells),
        ("depth", depth),
    ):
        _check_positive(name, v)
    if centralised:
        if state_dim is None:
            raise ValueError(
                "state_dim=None is invalid for a centralised critic: pass the "
                "length of the global 'state'"
            )
        _check_positive("state_dim", state_dim)
        n_in = obs_dim + 1 + state_dim + n_agents
        prep, in_keys = CentralCriticInput(), [OBS, action_key, ACTIVE, STATE]
    else:
        n_in = obs_dim + 1
        prep, in_keys = LocalCriticInput(), [OBS, action_key]
    if mask_bins > 0:
        from .rule_residual import MaskedInput

        n_in += mask_bins
        prep, in_keys = MaskedInput(prep), [OBS, ACTION_MASK, *in_keys[1:]]
    mlp = AgentMLP(
        n_agent_inputs=n_in,
        n_agent_outputs=1,
        n_agents=n_agents,
        centralized=False,
        share_params=share_params,
        depth=depth,
        num_cells=num_cells,
        activation_class=nn.ReLU,
        device=device,
    )
    return TensorDictModule(_Chain(prep, mlp), in_keys=in_keys, out_keys=[out_key])


class _Chain(nn.Module):
    """prep(*inputs) then mlp: nn.Sequential takes a single input only."""

    def __init__(self, prep: nn.Module, mlp: nn.Module) -> None:
        super().__init__()
        self.prep = prep
        self.mlp = mlp

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.prep(*inputs))
