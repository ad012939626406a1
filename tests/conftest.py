"""Shared helpers for the simulator and environment tests.

Hand-made scenes are built with :func:`scene`, a thin wrapper of the scenario file format, so
each test states its geometry in NM (x east, y north, origin south-west).
"""

from __future__ import annotations

import numpy as np
import pytest
from storm_airspace import AirspaceConfig, AirspaceSim, Scenario

#: overrides that make ``torchrl-maf train`` a seconds-long smoke run (tests only)
TINY_TRAIN = [
    "schedule=tiny",
    "env.preset=paper-n4",
    "eval.runs=2",
    "eval.final_runs=2",
    "progress_bar=false",
    "logger.backend=none",
    "figures=false",
    "network.num_cells=16",
]


def scene(aircraft, storms=(), size=(200.0, 200.0)) -> Scenario:
    """A Scenario from ``(entry, exit[, entry_step])`` tuples and storm dicts."""
    ac = []
    for a in aircraft:
        entry, exit_ = a[0], a[1]
        step = a[2] if len(a) > 2 else 0
        ac.append({"entry": list(entry), "exit": list(exit_), "entry_step": step})
    return Scenario.from_dict({"size_nm": list(size), "aircraft": ac, "storms": list(storms)})


def storm(center, a, b=None, velocity_kt=(0.0, 0.0), angle_deg=0.0) -> dict:
    """A storm entry of the scenario file format (semi-axes in NM)."""
    return {
        "center": list(center),
        "velocity_kt": list(velocity_kt),
        "semi_major_nm": a,
        "semi_minor_nm": a if b is None else b,
        "angle_deg": angle_deg,
    }


def scene_sim(aircraft, storms=(), size=(200.0, 200.0), num_envs=1, **cfg) -> AirspaceSim:
    """A reset AirspaceSim replaying a hand-made scene."""
    sim = AirspaceSim(
        AirspaceConfig(**cfg), num_envs=num_envs, scenario=scene(aircraft, storms, size)
    )
    sim.reset()
    return sim


def zeros(sim: AirspaceSim) -> np.ndarray:
    return np.zeros((sim.E, sim.N))


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
