"""Losses, Lagrange multipliers, n-step targets and the soft target update for safe
multi-agent DDPG."""

from .ddpg_lagrangian import DDPGLagrangianLoss
from .lagrange import LagrangeMultiplier, PIDLagrangeMultiplier
from .multistep import STEPS_TO_NEXT_OBS, NStepReturns
from .target_update import ForeachSoftUpdate

__all__ = [
    "DDPGLagrangianLoss",
    "ForeachSoftUpdate",
    "LagrangeMultiplier",
    "NStepReturns",
    "PIDLagrangeMultiplier",
    "STEPS_TO_NEXT_OBS",
]
