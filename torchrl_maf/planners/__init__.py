"""Classical baselines: straight line, MVP, space-time FMT*."""

from ._common import PlannerPolicy, TrafficPicture, decode_state
from .fmt import FMTPolicy, FMTStarPlanner, Plan, StormForecast, fmt_radius
from .mvp import MVPPolicy
from .straight import StraightLinePolicy

__all__ = [
    "FMTPolicy",
    "FMTStarPlanner",
    "MVPPolicy",
    "Plan",
    "StormForecast",
    "fmt_radius",
    "PlannerPolicy",
    "StraightLinePolicy",
    "TrafficPicture",
    "decode_state",
]
