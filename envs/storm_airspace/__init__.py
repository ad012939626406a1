"""storm_airspace: a vectorised numpy simulator of aircraft rerouting around moving storm cells.

Imports no torch. See docs/environment.md for units, conventions, the reward and the mask.
"""

from .bluesky import (
    BlueSkyImportError,
    LatLonMapping,
    preset_scenarios,
    scenario_to_scn,
    scn_to_scenario,
    write_scn,
)
from .config import (
    OUTCOMES,
    PAPER_FAMILY,
    PRESETS,
    SCENARIO_FAMILIES,
    STORM_TESTS,
    STRESS_FAMILY,
    AirspaceConfig,
    Preset,
    config_family,
    make_config,
    parse_overrides,
    preset_config,
)
from .metrics import METRICS, Metric
from .outcomes import FINAL_OUTCOMES, Outcome
from .scenario import Scenario, as_scenario, generate_scenario, load_scenario
from .sim import AIRCRAFT_LOS, FLYING, LEFT, REACHED, STORM_LOS, TIMEOUT, AirspaceSim, obs_layout

__all__ = [
    "AirspaceConfig",
    "AirspaceSim",
    "OUTCOMES",
    "Outcome",
    "FINAL_OUTCOMES",
    "METRICS",
    "Metric",
    "PRESETS",
    "Preset",
    "SCENARIO_FAMILIES",
    "PAPER_FAMILY",
    "STRESS_FAMILY",
    "STORM_TESTS",
    "Scenario",
    "as_scenario",
    "generate_scenario",
    "load_scenario",
    "obs_layout",
    "preset_config",
    "make_config",
    "config_family",
    "parse_overrides",
    "parallel_env",
    "BlueSkyImportError",
    "LatLonMapping",
    "preset_scenarios",
    "scenario_to_scn",
    "scn_to_scenario",
    "write_scn",
    "FLYING",
    "REACHED",
    "AIRCRAFT_LOS",
    "STORM_LOS",
    "LEFT",
    "TIMEOUT",
]


def parallel_env(**kwargs):
    """The PettingZoo ParallelEnv (imported lazily so the core stays light)."""
    from .pettingzoo_env import parallel_env as _pe

    return _pe(**kwargs)
