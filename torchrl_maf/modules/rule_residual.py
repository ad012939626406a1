"""A goal-naming actor: a learned offset from the safe-bin rule's target heading.

The paper's actor asks for a heading change of at most ``max_turn_deg`` and the filter judges
it on the bins one turn reaches, so no policy can ask for "the long way round". This actor
sees the whole 12-bin mask beside its observation and names a target heading instead: the
safe-bin rule's target (:func:`~torchrl_maf.filters.geometry.safe_bin_target`) plus
``intent * residual_deg``. :class:`RuleResidualHead` turns that target into the env's
turn-limited action, outside the actor's gradient: the critics read the intent itself
(``("agents", "intent")``), so the filter behind the head can neither flatten nor alias the
actor's gradient. The network's last layer starts at zero, so an untrained actor flies the
rule exactly.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

from torchrl_maf.filters.geometry import safe_bin_target, wrap_deg
from torchrl_maf.keys import ACTION, ACTION_MASK, INTENT
from torchrl_maf.keys import OBSERVATION as OBS

__all__ = ["MaskedInput", "RuleResidualHead", "rule_residual_actor"]


class MaskedInput(nn.Module):
    """``inner(cat(obs, mask), *rest)``: a network that also sees the action mask."""

    def __init__(self, inner: nn.Module) -> None:
        super().__init__()
        self.inner = inner

    def forward(self, obs: torch.Tensor, mask: torch.Tensor, *rest: torch.Tensor):
        return self.inner(torch.cat([obs, mask.to(obs.dtype)], -1), *rest)


class RuleResidualHead(nn.Module):
    """(observation, mask, intent) -> the heading change that turns toward the target.

    Args:
        heading_index: where ``(sin h, cos h)`` is in the observation.
        exit_index: where the exit's relative bearing ``(sin, cos)`` is.
        max_turn_deg: the env's largest turn per step (action 1).
        residual_deg: the offset of intent 1 from the rule's target.

    Example:
        >>> head = RuleResidualHead(heading_index=0, exit_index=2, max_turn_deg=30.0,
        ...                         residual_deg=180.0)
        >>> obs = torch.tensor([[[0.0, 1.0, 0.0, 1.0]]])  # heading 0, exit dead ahead
        >>> mask = torch.ones(1, 1, 12)
        >>> head(obs, mask, torch.zeros(1, 1, 1)).item()  # the rule: straight on
        0.0
        >>> round(head(obs, mask, torch.full((1, 1, 1), 0.1)).item(), 4)  # 18 deg right
        0.6
    """

    def __init__(
        self, *, heading_index: int, exit_index: int, max_turn_deg: float, residual_deg: float
    ) -> None:
        super().__init__()
        self.h, self.e = int(heading_index), int(exit_index)
        self.max_turn, self.residual = float(max_turn_deg), float(residual_deg)

    def forward(self, obs: torch.Tensor, mask: torch.Tensor, intent: torch.Tensor):
        h = torch.rad2deg(torch.atan2(obs[..., self.h], obs[..., self.h + 1])) % 360.0
        rel = torch.rad2deg(torch.atan2(obs[..., self.e], obs[..., self.e + 1]))
        target = safe_bin_target(mask, h, h + rel) + intent[..., 0] * self.residual
        turn = wrap_deg(target - h) / self.max_turn
        return turn.clamp(-1.0, 1.0).unsqueeze(-1).to(obs.dtype)


def rule_residual_actor(
    mlp: nn.Module,
    *,
    heading_index: int,
    exit_index: int,
    max_turn_deg: float,
    residual_deg: float,
    action_key=ACTION,
) -> TensorDictSequential:
    """``(observation, mask) -> intent -> action``: ``mlp`` sees both and writes the intent
    (tanh), the head turns it into the action. ``mlp``'s last linear layer is zeroed."""
    with torch.no_grad():  # the output layer's weight and bias: the last two parameters
        for p in list(mlp.parameters())[-2:]:
            p.zero_()
    intent = TensorDictModule(
        MaskedInput(nn.Sequential(mlp, nn.Tanh())), in_keys=[OBS, ACTION_MASK], out_keys=[INTENT]
    )
    head = RuleResidualHead(
        heading_index=heading_index,
        exit_index=exit_index,
        max_turn_deg=max_turn_deg,
        residual_deg=residual_deg,
    )
    return TensorDictSequential(
        intent, TensorDictModule(head, in_keys=[OBS, ACTION_MASK, INTENT], out_keys=[action_key])
    )
