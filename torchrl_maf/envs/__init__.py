"""TorchRL environments: StormAirspaceEnv over the storm_airspace simulator."""

from .storm_airspace_env import GROUP, StormAirspaceEnv, make_config

__all__ = ["GROUP", "StormAirspaceEnv", "make_config"]
