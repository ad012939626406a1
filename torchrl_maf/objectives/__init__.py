"""Losses, Lagrange multipliers, n-step targets, the masked means over the active aircraft
(:mod:`~torchrl_maf.objectives.masked`) and the soft target update for safe multi-agent DDPG,
and the Lagrangian PPO of the library baselines."""

from .ddpg_lagrangian import DDPGLagrangianLoss
from .lagrange import LagrangeMultiplier, PIDLagrangeMultiplier
from .masked import loss_mask, masked_mean
from .multistep import STEPS_TO_NEXT_OBS, NStepReturns
from .ppo_lagrangian import PPOLagrangianLoss
from .target_update import ForeachSoftUpdate

__all__ = [
    "DDPGLagrangianLoss",
    "ForeachSoftUpdate",
    "LagrangeMultiplier",
    "NStepReturns",
    "PIDLagrangeMultiplier",
    "PPOLagrangianLoss",
    "STEPS_TO_NEXT_OBS",
    "loss_mask",
    "masked_mean",
]
