"""Atomic file writes: the one helper every file the package writes goes through.

A write goes to a temporary file in the target's folder (``.NAME.XXXXXXXX.tmp``, the name
:data:`TMP_NAME` matches), is flushed and fsynced, then renamed over the target with
``os.replace``, which is atomic on POSIX and Windows when both are on one filesystem: a kill
at any moment leaves the old file or the new one, never a truncated one (at worst a stray
temporary file, which :func:`torchrl_maf.training.checkpoint.remove_stale_tmp` cleans up).

A leaf module (standard library only, nothing of ours), so every layer may use it::

    write_atomic(path, lambda f: torch.save(state, f))   # any writer of a binary file
    write_text_atomic(path, json.dumps(result))
"""

from __future__ import annotations

import os
import re
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

__all__ = ["TMP_NAME", "write_atomic", "write_text_atomic"]

#: the temporary file of a write to NAME: ``tempfile.mkstemp(prefix=".NAME.", suffix=".tmp")``
#: puts 8 characters of this alphabet between them
TMP_NAME = re.compile(r"\.(?P<target>.+)\.[a-z0-9_]{8}\.tmp")


def write_atomic(path: str | os.PathLike, write: Callable[[IO[bytes]], object]) -> Path:
    """Call ``write(f)`` on a temporary binary file, then move it over ``path`` atomically.

    Parents are created; the file gets the usual permissions (``0o666`` less the umask, where
    ``mkstemp`` alone would make it private). Returns ``path`` as a :class:`~pathlib.Path`.

    Example:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp())
        >>> write_text_atomic(d / "a.txt", "hello").read_text()
        'hello'
        >>> sorted(p.name for p in d.iterdir())  # no temporary file left behind
        ['a.txt']
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    os.fchmod(fd, 0o666 & ~umask)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically: a kill leaves the old file or the new one."""
    return write_atomic(path, lambda f: f.write(text.encode()))
