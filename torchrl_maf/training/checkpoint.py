"""Training checkpoints and the run folders they live in: atomic writes, safe loading.

Writes go through :mod:`torchrl_maf._io` (``write_text_atomic`` is re-exported from it): a
temporary file in the same folder (``.NAME.XXXXXXXX.tmp``), fsynced, then renamed over the
target with ``os.replace``, which is atomic on POSIX and Windows when both
are on the same file system: a run killed mid-save leaves the previous file intact, and the
next start of that run folder removes the temporary file
(:func:`~.rundir.remove_stale_tmp`).

Loading uses ``torch.load(weights_only=True)``: a checkpoint may hold only tensors and plain
containers and scalars (dict, list, tuple, str, int, float, bool, None), so a file from
elsewhere cannot run code when it is read. :func:`save_training_checkpoint` refuses anything
else at save time, so that a checkpoint that was written can also be resumed.

This module holds the checkpoint format (save, safe load, checks); the run's random state
(:mod:`.rng`), the resumed config (:mod:`.resume`) and the run folders (:mod:`.rundir`)
have modules of their own, whose names are re-exported here.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import torch

from torchrl_maf._io import write_atomic, write_text_atomic

# the parts a run's checkpointing needs besides the format, re-exported so that
# ``from torchrl_maf.training.checkpoint import X`` keeps working for every name it had
from .resume import INVOCATION_KEYS as INVOCATION_KEYS
from .resume import RESUME_OVERRIDABLE, resume_config
from .rng import rng_state, set_rng_state
from .rundir import ATOMIC_FILES as ATOMIC_FILES
from .rundir import RUN_FILES as RUN_FILES
from .rundir import claim_run_dir, new_run_dir, remove_stale_tmp

__all__ = [
    "ALGORITHM_KEYS",
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "RESUME_OVERRIDABLE",
    "claim_run_dir",
    "load_checkpoint",
    "load_safely",
    "new_run_dir",
    "remove_stale_tmp",
    "resume_config",
    "rng_state",
    "save_checkpoint",
    "save_training_checkpoint",
    "set_rng_state",
    "write_text_atomic",
]

CHECKPOINT_FORMAT = "torchrl-maf-train-checkpoint"
CHECKPOINT_VERSION = 1
#: the algorithm's entries of a ``torchrl-maf train`` checkpoint (the default ``keys`` of
#: :func:`save_training_checkpoint` / :func:`load_checkpoint`; another recipe names its own)
ALGORITHM_KEYS = ("loss", "opt_actor", "opt_critic", "noise")
#: the entries every training checkpoint holds besides the algorithm's ("buffer" may be None)
COMMON_KEYS = ("counters", "rng", "buffer", "config")
#: what a ``torchrl-maf train`` checkpoint holds besides its format marker
CHECKPOINT_KEYS = ALGORITHM_KEYS + COMMON_KEYS
#: the recipe a checkpoint without a ``recipe`` entry belongs to (the first to write them)
DEFAULT_RECIPE = "train"
COUNTER_KEYS = ("iteration", "frames", "episodes", "updates", "wall_s")
_SAFE_LEAVES = (torch.Tensor, torch.nn.Parameter, str, int, float, bool, type(None))
_KNOWN_FORMATS = {  # what a foreign file is, for the error message
    1: "a policy file (torchrl_maf.policies.load_policy reads it)",
    "torchrl_maf.mafnet": "a MAF-Net filter checkpoint",
}


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> Path:
    """Save ``state`` (anything ``torch.save`` takes) atomically to ``path``."""
    return write_atomic(path, lambda f: torch.save(state, f))


def _unsafe_entry(obj: Any, where: str = "") -> tuple[str, str] | None:
    """The first entry of ``obj`` that the weights-only unpickler would refuse, if any."""
    if isinstance(obj, dict):  # OrderedDict included
        for k, v in obj.items():
            if not isinstance(k, (str, int)):
                return f"{where}[{k!r}]", f"key of type {type(k).__name__}"
            bad = _unsafe_entry(v, f"{where}[{k!r}]")
            if bad:
                return bad
        return None
    if type(obj) in (list, tuple):
        for i, v in enumerate(obj):
            bad = _unsafe_entry(v, f"{where}[{i}]")
            if bad:
                return bad
        return None
    if type(obj) in _SAFE_LEAVES:
        return None
    return where, type(obj).__name__


def save_training_checkpoint(
    path: str | Path,
    state: dict[str, Any],
    *,
    recipe: str = DEFAULT_RECIPE,
    keys: tuple[str, ...] = ALGORITHM_KEYS,
) -> Path:
    """Save the state of a training run atomically, stamped with the checkpoint format.

    Args:
        path: the checkpoint file (``RUN_DIR/checkpoint.pt``).
        state: every entry of ``keys`` and :data:`COMMON_KEYS`, made of tensors and plain
            python values only (what :func:`load_checkpoint` can read back without running
            code).
        recipe: the command that trains it (``train``, ``train-mappo``, ...), stored as
            ``recipe``: only that command resumes it.
        keys: the algorithm's entries of ``state`` (default: ``torchrl-maf train``'s).

    Raises:
        TypeError: an entry that safe loading would refuse (it would be written and then
            refused on resume; better to fail while the run that holds it is still alive).
    """
    missing = [k for k in (*keys, *COMMON_KEYS) if k not in state]
    if missing:
        raise ValueError(f"a training checkpoint needs {missing}")
    bad = _unsafe_entry(state)
    if bad:
        raise TypeError(
            f"checkpoint entry {bad[0]} is a {bad[1]}: a checkpoint may hold only tensors, "
            "dict, list, tuple, str, int, float, bool and None (weights-only loading)"
        )
    full = {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, **state}
    full["recipe"] = str(recipe)
    return save_checkpoint(path, full)


def load_safely(path: str | Path, *, expected: str) -> Any:
    """``torch.load(path, weights_only=True)``; a one-line ValueError for an unreadable file.

    Args:
        path: the file.
        expected: what the file should be, for the message (``"a training checkpoint"``).

    A pickled object that would run code (anything but tensors and plain values) is refused
    by the unpickler before it is built; the error names the global it asked for.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as err:
        raise ValueError(
            f"{str(path)!r} cannot be read ({err.strerror}): expected {expected}"
        ) from None
    if size == 0:
        raise ValueError(f"{str(path)!r} is empty: expected {expected}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # every way a file can fail to unpickle: one line, no traceback
        text = str(err)
        m = re.search(r"Unsupported global: GLOBAL (\S+)", text)
        detail = re.search(r"WeightsUnpickler error:\s*([^\n]+)", text)
        if m:
            why = f"it holds a pickled object ({m.group(1)}) that could run code; not loaded"
        elif "zip archive" in text or "central directory" in text or isinstance(err, EOFError):
            why = "truncated or not a torch.save file"
        elif detail:  # torch's own text around it is advice to load without weights_only
            why = f"not a torch.save file ({detail.group(1).strip()[:120]})"
        else:
            one = " ".join(text.split())[:120]
            why = f"not a torch.save file ({type(err).__name__}: {one})"
        raise ValueError(f"{str(path)!r} is not {expected}: {why}") from None


def load_checkpoint(
    path: str | Path, *, recipe: str = DEFAULT_RECIPE, keys: tuple[str, ...] = ALGORITHM_KEYS
) -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_training_checkpoint`, safely and checked.

    Args:
        path: the checkpoint file, or the run folder that holds ``checkpoint.pt``.
        recipe: the command that resumes it (``train``, ``train-mappo``, ...): a checkpoint
            of another recipe is refused (one without a ``recipe`` entry is ``train``'s).
        keys: the algorithm's entries the checkpoint must hold (default: ``train``'s).

    Raises:
        ValueError: (one line, naming the file) a missing, empty, truncated or foreign file, a
            pickled payload, another format version, another recipe's checkpoint, or a
            checkpoint that lacks an entry.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "checkpoint.pt"
    expected = (
        f"a torchrl-maf training checkpoint (the checkpoint.pt of a torchrl-maf {recipe} run)"
    )
    if not path.is_file():
        raise ValueError(
            f"resume={str(path)!r}: no such checkpoint file (expected a "
            f"checkpoint.pt written by torchrl-maf {recipe}, or its run folder)"
        )
    state = load_safely(path, expected=expected)
    if not isinstance(state, dict):
        raise ValueError(f"{str(path)!r} is not {expected} (it holds a {type(state).__name__})")
    fmt = state.get("format")
    if fmt != CHECKPOINT_FORMAT:
        if isinstance(fmt, (str, int)) and fmt in _KNOWN_FORMATS:
            what = _KNOWN_FORMATS[fmt]
        elif fmt is None:
            what = "no format marker; checkpoints of torchrl-maf before format 1 cannot be resumed"
        else:
            what = f"format {fmt!r}"
        raise ValueError(f"{str(path)!r} is not {expected}: it is {what}")
    version = state.get("format_version")
    if version != CHECKPOINT_VERSION:
        raise ValueError(
            f"{str(path)!r} is training checkpoint format_version {version!r}; this torchrl-maf "
            f"reads format_version {CHECKPOINT_VERSION}"
        )
    other = state.get("recipe", DEFAULT_RECIPE)
    if other != recipe:
        raise ValueError(
            f"{str(path)!r} is a checkpoint of torchrl-maf {other}, not of torchrl-maf "
            f"{recipe}: resume it with torchrl-maf {other} resume=..."
        )
    missing = [k for k in (*keys, *COMMON_KEYS) if k not in state]
    counters = state.get("counters")
    if isinstance(counters, dict):
        missing += [f"counters.{k}" for k in COUNTER_KEYS if k not in counters]
    rng = state.get("rng")
    if isinstance(rng, dict):
        missing += [f"rng.{k}" for k in ("torch", "numpy", "python") if k not in rng]
    if missing:
        raise ValueError(f"{str(path)!r} is an incomplete training checkpoint: it lacks {missing}")
    for key in (*keys, "counters", "rng", "config"):
        if not isinstance(state[key], dict):
            raise ValueError(
                f"{str(path)!r} is a damaged training checkpoint: {key!r} is a "
                f"{type(state[key]).__name__}, expected a dict"
            )
    return state
