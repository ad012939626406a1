"""Atomic file writes: the one helper every file the package writes goes through.

A write goes to a temporary file in the target's folder (``.NAME.XXXXXXXX.tmp``, the name
:data:`TMP_NAME` matches), is flushed and fsynced, then renamed over the target with
``os.replace``, which is atomic on POSIX and Windows when both are on one filesystem: a kill
at any moment leaves the old file or the new one, never a truncated one (at worst a stray
temporary file, which :func:`torchrl_maf.training.checkpoint.remove_stale_tmp` cleans up).

A leaf module (standard library only, nothing of ours), so every layer may use it::

    write_atomic(path, lambda f: torch.save(state, f))   # any writer of a binary file
    write_text_atomic(path, json.dumps(result))

A write the operating system refuses (no space left, a read-only or foreign folder) raises
:class:`WriteError`, an ``OSError`` whose message is one line naming the file and the cause,
even where the writer hides the cause (``torch.save`` turns a full disk into "[enforce fail at
inline_container.cc] unexpected pos"); the temporary file is removed and the old file stays.
"""

from __future__ import annotations

import errno as _errno
import os
import re
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

__all__ = ["TMP_NAME", "WriteError", "write_atomic", "write_text_atomic"]

#: the temporary file of a write to NAME: ``tempfile.mkstemp(prefix=".NAME.", suffix=".tmp")``
#: puts 8 characters of this alphabet between them
TMP_NAME = re.compile(r"\.(?P<target>.+)\.[a-z0-9_]{8}\.tmp")


class WriteError(OSError):
    """A file could not be written; ``str()`` is one line naming the file and the OS's cause.

    Example:
        >>> import errno
        >>> str(WriteError("runs/a/checkpoint.pt", OSError(errno.ENOSPC, "No space left on device")))
        "could not write 'runs/a/checkpoint.pt': No space left on device (ENOSPC); the previous file, if any, is unchanged"
    """

    def __init__(self, path: str | os.PathLike, cause: OSError) -> None:
        code = cause.errno
        name = _errno.errorcode.get(code, "") if code is not None else ""
        why = cause.strerror or str(cause) or type(cause).__name__
        super().__init__(code, f"{why}{f' ({name})' if name else ''}")
        self.filename = str(path)

    def __str__(self) -> str:
        return (
            f"could not write {self.filename!r}: {self.strerror}; the previous file, if any, "
            "is unchanged"
        )


class _Recorded:
    """A file that remembers the first ``OSError`` of its writes (``torch.save`` replaces it by
    a RuntimeError that does not say what happened)."""

    def __init__(self, f: IO[bytes]) -> None:
        self._f, self.error = f, None

    def write(self, data) -> int:
        try:
            return self._f.write(data)
        except OSError as err:
            self.error = self.error or err
            raise

    def __getattr__(self, name: str):
        return getattr(self._f, name)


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
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as err:
        raise WriteError(path, err) from None
    umask = os.umask(0)
    os.umask(umask)
    recorded = None
    try:
        os.fchmod(fd, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as f:
            recorded = _Recorded(f)
            write(recorded)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        try:
            if os.path.exists(tmp):
                os.unlink(tmp)
        except OSError:
            pass  # the folder turned read-only meanwhile: remove_stale_tmp cleans up later
        cause = recorded.error if recorded is not None else None
        if cause is None and isinstance(err, OSError) and not isinstance(err, WriteError):
            cause = err
        if cause is not None:
            raise WriteError(path, cause) from None
        raise
    return path


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically: a kill leaves the old file or the new one."""
    return write_atomic(path, lambda f: f.write(text.encode()))
