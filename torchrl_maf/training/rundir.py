"""Run folders: a fresh one per run, held by one process at a time (an flock on the folder),
refused when it already holds another run, and cleared of the temporary files of a killed
save."""

from __future__ import annotations

import contextlib
import itertools
import os
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path

from torchrl_maf._io import TMP_NAME

__all__ = ["ATOMIC_FILES", "RUN_FILES", "claim_run_dir", "new_run_dir", "remove_stale_tmp"]

#: files that mark a folder as holding a run (a new run refuses to start there)
RUN_FILES = ("progress.csv", "checkpoint.pt", "policy.pt")
#: files of a run folder written through :func:`~.checkpoint.save_checkpoint` /
#: :func:`~torchrl_maf._io.write_text_atomic`
ATOMIC_FILES = ("checkpoint.pt", "policy.pt", "progress.csv", "config.yaml")
# the temporary files of torchrl_maf._io's atomic writes
_TMP = TMP_NAME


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

    Only names of the form ``.NAME.XXXXXXXX.tmp`` (what :func:`~.checkpoint.save_checkpoint`
    and :func:`~torchrl_maf._io.write_text_atomic` create) for the files a run writes atomically: the run folder's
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
