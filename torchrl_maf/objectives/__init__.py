"""Losses, Lagrange multipliers and n-step targets for safe multi-agent DDPG."""

from .ddpg_lagrangian import DDPGLagrangianLoss
from .lagrange import LagrangeMultiplier, PIDLagrangeMultiplier
from .multistep import STEPS_TO_NEXT_OBS, NStepReturns

__all__ = [
    "DDPGLagrangianLoss",
    "LagrangeMultiplier",
    "NStepReturns",
    "PIDLagrangeMultiplier",
    "STEPS_TO_NEXT_OBS",
]
