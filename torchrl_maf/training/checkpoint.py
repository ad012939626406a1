"""Training checkpoints and the run folders they live in: atomic writes, safe loading.

Writes go through :mod:`torchrl_maf._io` (``write_text_atomic`` is re-exported from it): a
temporary file in the same folder (``.NAME.XXXXXXXX.tmp``), fsynced, then renamed over the
target with ``os.replace``, which is atomic on POSIX and Windows when both
are on the same file system: a run killed mid-save leaves the previous file intact, and the
next start of that run folder removes the temporary file (:func:`remove_stale_tmp`).

Loading uses ``torch.load(weights_only=True)``: a checkpoint may hold only tensors and plain
containers and scalars (dict, list, tuple, str, int, float, bool, None), so a file from
elsewhere cannot run code when it is read. :func:`save_training_checkpoint` refuses anything
else at save time, so that a checkpoint that was written can also be resumed.
"""

from __future__ import annotations

import contextlib
import copy
import itertools
import os
import random
import re
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchrl_maf._io import TMP_NAME, write_atomic, write_text_atomic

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
#: config keys of one invocation: a resumed run takes them from this one, never from the stored
INVOCATION_KEYS = ("resume", "run_dir", "stop_after")
#: config keys a resumed run may change (how it runs now, not what it trains); set on the
#: command line they win over the stored values, otherwise the stored values stay
RESUME_OVERRIDABLE = (
    "resume",
    "run_dir",
    "stop_after",
    "progress_bar",
    "figures",
    "torch_threads",
    "collector",
    "logger",
    "checkpoint",
    "eval.every",
    "eval.final_runs",
)
#: files that mark a folder as holding a run (a new run refuses to start there)
RUN_FILES = ("progress.csv", "checkpoint.pt", "policy.pt")
#: files of a run folder written through :func:`save_checkpoint` / :func:`write_text_atomic`
ATOMIC_FILES = ("checkpoint.pt", "policy.pt", "progress.csv", "config.yaml")
# the temporary files of torchrl_maf._io's atomic writes
_TMP = TMP_NAME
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


def _leaves(node: Any, prefix: str = "") -> dict[str, Any]:
    """``{"a.b": value}`` for every leaf of nested dicts (an empty dict is a leaf)."""
    if isinstance(node, dict) and node:
        out: dict[str, Any] = {}
        for k, v in node.items():
            out.update(_leaves(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: node} if prefix else {}


def _under(key: str, roots) -> bool:
    return any(key == r or key.startswith(r + ".") for r in roots)


_MISSING = object()


def _get(tree: dict, key: str) -> Any:
    node: Any = tree
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return _MISSING
        node = node[part]
    return node


def resume_config(
    stored: dict[str, Any],
    current: dict[str, Any],
    *,
    changed: list[str] | None = None,
    source: str = "the checkpoint",
    groups: tuple[str, ...] = (),
    overridable: tuple[str, ...] = RESUME_OVERRIDABLE,
) -> dict[str, Any]:
    """The config a resumed run continues with: its stored one, bar :data:`RESUME_OVERRIDABLE`.

    Args:
        stored: the checkpoint's config (the run's own).
        current: the config of this invocation.
        changed: the keys this invocation set explicitly (hydra's command-line overrides; a
            config group such as ``algorithm`` stands for its whole subtree): each must agree
            with the stored config unless it is overridable; every other key comes from the
            stored config. None: every key of ``current`` counts as set (``run(cfg)``).
        source: the checkpoint, for the message.
        groups: hydra config groups (``algorithm``, ``filter``) whose stored node is taken
            whole: this invocation's default choice may be another member of the group, whose
            keys the stored run has no place for.
        overridable: the keys that may change (default :data:`RESUME_OVERRIDABLE`, ``train``'s;
            another recipe names its own).

    Returns:
        ``stored``, with :data:`INVOCATION_KEYS` and the overridable keys that were set taken
        from ``current``, plus the keys of ``current`` the stored config has no place for
        (added to the recipe since: their defaults).

    Raises:
        ValueError: one line listing the keys that differ, ``key: old -> new``.
    """
    old, new = _leaves(stored), _leaves(current)
    diffs = []
    for key in sorted(set(old) | set(new)):
        if _under(key, overridable) or (changed is not None and not _under(key, changed)):
            continue
        if changed is None and _under(key, groups) and key not in old:
            continue  # another member's key: the group's own leaves are compared
        a, b = old.get(key, _MISSING), new.get(key, _MISSING)
        if a is _MISSING and b == {} and isinstance(_get(stored, key), dict):
            continue  # an empty group (env.overrides: {}) next to the stored one's entries
        if b is _MISSING and a == {} and isinstance(_get(current, key), dict):
            continue
        if a != b:
            shown = ["(absent)" if v is _MISSING else repr(v) for v in (a, b)]
            diffs.append(f"{key}: {shown[0]} -> {shown[1]}")
    if diffs:
        more = f" and {len(diffs) - 6} more" if len(diffs) > 6 else ""
        free = ", ".join(
            k + (".*" if k in ("logger", "checkpoint") else "")
            for k in overridable
            if k not in ("resume", "run_dir")
        )
        raise ValueError(
            f"resume: {source} was trained with other settings ({'; '.join(diffs[:6])}{more}); "
            f"a resumed run keeps its stored config and only {free} may change: "
            "drop those overrides, or start a new run"
        )

    def take(key: str) -> bool:  # from this invocation rather than the stored config
        return _under(key, INVOCATION_KEYS) or (
            _under(key, overridable) and (changed is None or _under(key, changed))
        )

    out = copy.deepcopy(stored)
    for key, value in new.items():
        if _under(key, groups) and _get(stored, key.split(".")[0]) is not _MISSING:
            continue  # the stored group member, as it was
        if take(key) or _get(stored, key) is _MISSING:
            # set now, or new to the recipe since the run started (its default now); a key
            # below a stored leaf is skipped rather than replacing the leaf
            node = out
            *parents, last = key.split(".")
            for part in parents:
                node = node.setdefault(part, {})
                if not isinstance(node, dict):
                    break
            else:
                node[last] = copy.deepcopy(value)
    for key in old:  # keys set now that this invocation does not have any more
        if take(key) and key not in new:
            *parents, last = key.split(".")
            parent = _get(out, ".".join(parents)) if parents else out
            if isinstance(parent, dict):
                parent.pop(last, None)
    return out


def new_run_dir(base: str | Path, *, now: datetime | None = None) -> Path:
    """Create and return a fresh run folder ``base/YYYYmmdd-HHMMSS``.

    The folder is created exclusively (``mkdir`` fails if it exists), so two runs started in
    the same second, even in two processes, get two folders: ``<stamp>``, ``<stamp>-2``, ...
    """
    base = Path(base)
    base.mkdir(parents=True, exist_ok=True)
    stamp = (now or datetime.now()).strftime("%Y%m%d-%H%M%S")
    for n in itertools.count(1):
        path = base / (stamp if n == 1 else f"{stamp}-{n}")
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path
    raise AssertionError("unreachable")


def remove_stale_tmp(run_dir: str | Path) -> list[Path]:
    """Remove the temporary files a killed save left in a run folder; returns them.

    Only names of the form ``.NAME.XXXXXXXX.tmp`` (what :func:`save_checkpoint` and
    :func:`write_text_atomic` create) for the files a run writes atomically: the run folder's
    :data:`ATOMIC_FILES` and the TorchRL CSV logger's ``logs/*/scalars/*.csv``. Call it only
    while holding the folder (:func:`claim_run_dir`), when no save can be in flight.
    """
    run_dir = Path(run_dir)
    places = [(run_dir, lambda t: t in ATOMIC_FILES)]
    places += [(d, lambda t: t.endswith(".csv")) for d in run_dir.glob("logs/*/scalars")]
    removed = []
    for folder, wanted in places:
        for p in folder.iterdir():
            m = _TMP.fullmatch(p.name)
            if m and wanted(m.group("target")) and p.is_file() and not p.is_symlink():
                p.unlink()
                removed.append(p)
    return removed


def _lock(run_dir: Path, command: str = "torchrl-maf train") -> int | None:
    """An exclusive lock on the folder itself, held until the descriptor is closed.

    flock locks die with their process, SIGKILL included, so a killed run never blocks its
    resume; a second process on a folder that is in use is refused. No lock file is left
    behind. Where ``fcntl`` is missing (Windows) folders are not locked.
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        return None
    fd = os.open(run_dir, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise ValueError(
            f"run folder {str(run_dir)!r} is in use by another running {command}"
        ) from None
    return fd


@contextlib.contextmanager
def claim_run_dir(
    run_dir: str | Path | None = None,
    *,
    base: str | Path = "runs",
    resuming: bool = False,
    command: str = "torchrl-maf train",
) -> Iterator[Path]:
    """Hold a run folder for the duration of a run.

    Args:
        run_dir: the folder; None: a fresh one under ``base`` (:func:`new_run_dir`).
        base: where fresh folders go.
        resuming: the run continues the folder's own checkpoint; otherwise a folder that
            already holds a run (:data:`RUN_FILES`) is refused rather than overwritten.
        command: the command that runs in it, for the message when another one holds it.

    Yields:
        The folder, locked against other processes, with the temporary files of a killed save
        removed. A folder this call created is removed again if the run fails before writing
        anything into it.

    Raises:
        ValueError: the folder holds another run, or another process is using it.
    """
    created = run_dir is None or not Path(run_dir).exists()
    path = new_run_dir(base) if run_dir is None else Path(run_dir)
    path.mkdir(parents=True, exist_ok=True)
    fd = _lock(path, command)
    try:
        held = [n for n in RUN_FILES if (path / n).exists()]
        if held and not resuming:
            hint = (
                f"continue it with resume={path}, "
                if (path / "checkpoint.pt").exists()
                else "delete it, "
            )
            raise ValueError(
                f"run folder {str(path)!r} already holds a run ({', '.join(held)}): "
                f"{hint}or choose another run_dir"
            )
        remove_stale_tmp(path)
        try:
            yield path
        except BaseException:
            if created and not any(path.iterdir()):
                path.rmdir()  # a start that failed before writing anything leaves nothing
            raise
    finally:
        if fd is not None:
            os.close(fd)
