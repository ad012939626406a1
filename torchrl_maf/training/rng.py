"""The random state of a training run: every stream it draws from, as plain values that a
weights-only checkpoint can hold, and its restoration on resume."""

from __future__ import annotations

import random
from typing import Any

import numpy as np
import torch

__all__ = ["rng_state", "set_rng_state"]


def rng_state(env=None) -> dict[str, Any]:
    """Every random state a run draws from: torch, numpy, python, and the env's scenario
    stream (``env.rng_state()`` of a :class:`~torchrl_maf.envs.StormAirspaceEnv`).

    Plain values only (numpy's key array becomes a tensor), so that the checkpoint loads with
    ``weights_only=True``. The simulator's PCG64 state is a dict of a name and python ints.
    """
    name, key, pos, has_gauss, cached = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "bit_generator": str(name),
            "key": torch.from_numpy(key.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": random.getstate(),
    }
    if env is not None:
        state["sim"] = env.rng_state()
    return state


def set_rng_state(state: dict[str, Any], env=None) -> None:
    """Restore what :func:`rng_state` returned."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    key = np.asarray(n["key"].numpy(), dtype=np.uint32)
    np.random.set_state((n["bit_generator"], key, n["pos"], n["has_gauss"], n["cached_gaussian"]))
    random.setstate(state["python"])
    if env is not None and "sim" in state:
        env.set_rng_state(state["sim"])
