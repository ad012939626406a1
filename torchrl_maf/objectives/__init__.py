"""Losses and Lagrange multipliers for safe multi-agent DDPG."""

from .ddpg_lagrangian import DDPGLagrangianLoss
from .lagrange import LagrangeMultiplier, PIDLagrangeMultiplier

__all__ = ["DDPGLagrangianLoss", "LagrangeMultiplier", "PIDLagrangeMultiplier"]
