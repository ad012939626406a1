"""Classical baselines: straight line, MVP, space-time FMT*, the safe-bin rule."""

from ._common import PlannerPolicy, TrafficPicture, decode_state
from .fmt_star import FMTPolicy, FMTStarPlanner, Plan, StormForecast, fmt_radius
from .mvp import MVPPolicy
from .safe_bin import SafeBinPolicy, safe_bin_target
from .straight import StraightLinePolicy

__all__ = [
    "FMTPolicy",
    "FMTStarPlanner",
    "MVPPolicy",
    "Plan",
    "StormForecast",
    "fmt_radius",
    "PlannerPolicy",
    "SafeBinPolicy",
    "StraightLinePolicy",
    "TrafficPicture",
    "decode_state",
    "safe_bin_target",
]
