"""The compiled kernels on several threads: the scenarios cut into contiguous chunks.

Every kernel treats its E scenarios independently, so a call on the rows ``lo:hi`` of each
per-scenario array computes exactly those rows of the whole call (the kernels release the
GIL, ``nogil=True``). The action mask's pruning bound (the largest exit look-ahead) is then
taken per chunk instead of over all scenarios: it only decides which pairs are tested, never
a result (tests/test_threads.py checks the bytes). One pool per thread count, shared by every
simulator of the process, so that a simulator stays picklable and deep-copyable.
"""

from __future__ import annotations

import atexit
import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from typing import Any

import numpy as np

__all__ = ["THREADS_ENV", "MIN_PAIRS_PER_THREAD", "chunks_for", "resolve_threads", "run_chunked"]

#: environment variable read when a simulator is built without ``threads``
THREADS_ENV = "STORM_AIRSPACE_THREADS"
#: the longest a chunk may take (seconds): a kernel call is pure computation, milliseconds
#: at the sizes a machine holds, so waiting longer means something is wrong
CHUNK_TIMEOUT_S = 600.0

#: aircraft pairs (E * N * N) a chunk must hold to be worth a thread of its own: handing a
#: chunk to a thread and waiting for it costs about 0.1 ms a kernel call on a 2-core machine,
#: more than it saves below this (measured: 64 x 16 and 256 x 8 aircraft were slower on two
#: threads, 64 x 45 and up faster; docs/benchmarks.md)
MIN_PAIRS_PER_THREAD = 50_000

_POOLS: dict[int, ThreadPoolExecutor] = {}
_LOCK = threading.Lock()


def resolve_threads(threads: int | None = None) -> int:
    """The number of kernel threads: ``threads``, else :data:`THREADS_ENV`, else 1.

    Raises:
        ValueError: not an integer >= 1.

    Example:
        >>> resolve_threads(2)
        2
    """
    src, value = "threads", threads
    if threads is None:
        src, value = THREADS_ENV, os.environ.get(THREADS_ENV, "").strip() or "1"
        try:
            value = int(value)
        except ValueError:
            raise ValueError(
                f"{THREADS_ENV}={os.environ.get(THREADS_ENV)!r} is invalid: expected an "
                "integer >= 1"
            ) from None
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{src}={value!r} is invalid: expected an integer >= 1")
    return int(value)


def chunks_for(threads: int, num_envs: int, n_aircraft: int) -> int:
    """How many chunks a kernel call of ``num_envs`` scenarios of ``n_aircraft`` runs in:
    at most ``threads``, at most one per scenario, and each with at least
    :data:`MIN_PAIRS_PER_THREAD` aircraft pairs.

    Example:
        >>> chunks_for(2, 64, 200), chunks_for(2, 64, 8), chunks_for(8, 3, 300)
        (2, 1, 3)
    """
    pairs = num_envs * n_aircraft * n_aircraft
    return max(1, min(threads, num_envs, pairs // MIN_PAIRS_PER_THREAD))


def _pool(n: int) -> ThreadPoolExecutor:
    with _LOCK:
        pool = _POOLS.get(n)
        if pool is None:
            pool = _POOLS[n] = ThreadPoolExecutor(n, thread_name_prefix="storm-airspace")
        return pool


@atexit.register
def _shutdown() -> None:  # idle workers only: nothing is running at exit
    for pool in _POOLS.values():
        pool.shutdown(wait=False)


def _forget_pools() -> None:
    # a forked child (collector or evaluation workers) inherits the pools without their
    # threads: a task put in one would never run, so the child starts its own
    global _LOCK
    _POOLS.clear()
    _LOCK = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pools)


def run_chunked(
    kernel: Callable[..., Any],
    args: Sequence[Any],
    per_env: Sequence[int],
    num_envs: int,
    threads: int,
    *,
    stack: bool = False,
) -> Any:
    """``kernel(*args)``, on ``threads`` chunks of the scenarios at once.

    Args:
        kernel: a compiled kernel that releases the GIL.
        args: its arguments.
        per_env: the positions in ``args`` of the per-scenario arrays (first axis E): each
            chunk gets the rows ``lo:hi`` of those (views, so the kernel's in-place writes
            land in the whole arrays), the other arguments whole.
        num_envs: E.
        threads: chunks (at most E; 1 calls the kernel directly).
        stack: the kernel returns an array with first axis E: return the chunks' results
            concatenated (else None).

    Raises:
        TimeoutError: a chunk ran for more than :data:`CHUNK_TIMEOUT_S`.
    """
    n = min(threads, num_envs)
    if n <= 1:
        return kernel(*args)
    cuts = np.linspace(0, num_envs, n + 1).round().astype(np.int64)
    per = frozenset(per_env)
    futures = [
        _pool(n).submit(kernel, *[a[lo:hi] if i in per else a for i, a in enumerate(args)])
        for lo, hi in zip(cuts[:-1], cuts[1:], strict=True)
    ]
    try:
        results = [f.result(timeout=CHUNK_TIMEOUT_S) for f in futures]
    except FutureTimeout:
        raise TimeoutError(
            f"a storm_airspace kernel chunk ran for more than {CHUNK_TIMEOUT_S:.0f} s"
        ) from None
    return np.concatenate(results) if stack else None
