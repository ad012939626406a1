"""Atomic checkpoints: write to a temporary file in the same folder, then rename.

``os.replace`` is atomic on POSIX and Windows when source and target are on the same file
system, so a run killed mid-save leaves the previous checkpoint intact.
"""

from __future__ import annotations

import os
import random
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["save_checkpoint", "load_checkpoint", "rng_state", "set_rng_state"]


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> Path:
    """Save ``state`` (anything torch.save takes) atomically to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    os.fchmod(fd, 0o666 & ~umask)  # mkstemp makes 0600 files; keep the usual permissions
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint`; a clear error if it is missing."""
    path = Path(path)
    if path.is_dir():
        path = path / "checkpoint.pt"
    if not path.is_file():
        raise ValueError(
            f"resume={str(path)!r}: no such checkpoint file (expected a "
            "checkpoint.pt written by torchrl-maf train, or its run folder)"
        )
    return torch.load(path, map_location="cpu", weights_only=False)


def rng_state(env_sim=None) -> dict[str, Any]:
    """Every random state a run draws from: torch, numpy, python, and the simulator's."""
    state = {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }
    if env_sim is not None:
        state["sim"] = env_sim.rng.bit_generator.state
    return state


def set_rng_state(state: dict[str, Any], env_sim=None) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if env_sim is not None and "sim" in state:
        env_sim.rng.bit_generator.state = state["sim"]
