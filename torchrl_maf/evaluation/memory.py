"""Memory estimates of an evaluation: per run while it flies, per run the result keeps,
and what this machine has available.

:func:`~.protocol.plan_evaluation` sizes the chunks from these estimates and refuses, before
any run, an evaluation the machine cannot hold.
"""

from __future__ import annotations

import os

__all__ = ["available_memory", "kept_bytes", "run_bytes"]

#: bytes one run takes while it flies, per aircraft, aircraft pair and aircraft-storm pair:
#: an envelope (about 20 % over) of the peak memory per run measured for the shipped methods
#: (straight 2.7 KB per aircraft, learned policies 7 to 10 KB, MVP's pairwise terms 0.2 KB
#: per pair, 0.16 KB per aircraft-storm pair; docs/benchmarks.md, "Evaluation at any size")
_BYTES_PER_AIRCRAFT = 12_000
_BYTES_PER_PAIR = 250
_BYTES_PER_AIRCRAFT_STORM = 200


def run_bytes(n_aircraft: int, n_storms: int) -> int:
    """The estimated peak memory (bytes) of one run while it flies: the simulator's state,
    the TensorDicts of a step and the policy's work, for any shipped method.

    Example:
        >>> run_bytes(8, 3)  # paper-n8
        116800
    """
    n, s = int(n_aircraft), int(n_storms)
    return _BYTES_PER_AIRCRAFT * n + _BYTES_PER_PAIR * n * n + _BYTES_PER_AIRCRAFT_STORM * n * s


def kept_bytes(n_aircraft: int) -> int:
    """The memory (bytes, at most) the result keeps of each run until it is built and saved.

    A run's outcome string (``n_aircraft`` digits, 49 + N bytes where no other run shares it)
    and its list slot, its return (4 bytes), its heading changes (1 or 2 bytes per aircraft)
    and distance ratios (8 bytes per reached aircraft), the float64 copies the means and SDs
    of both take at the end, and the outcome list's JSON text when it is saved.

    Example:
        >>> kept_bytes(8)
        352
    """
    return 96 + 32 * int(n_aircraft)


def _read_int(path: str) -> int | None:
    try:
        with open(path) as f:
            text = f.read(64).strip()
    except (OSError, ValueError):
        return None
    return int(text) if text.isdigit() else None


def available_memory() -> int | None:
    """The memory (bytes) this process may still take: ``MemAvailable`` of /proc/meminfo,
    lowered to what a cgroup limit leaves (v2 ``memory.max``, v1 ``memory.limit_in_bytes``);
    where there is no /proc, the physical memory (``os.sysconf``); None where neither is known.
    """
    avail = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        avail = None
    if avail is None:
        try:
            avail = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (AttributeError, ValueError, OSError):
            return None
    for limit, used in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        (
            "/sys/fs/cgroup/memory/memory.limit_in_bytes",
            "/sys/fs/cgroup/memory/memory.usage_in_bytes",
        ),
    ):
        lim, cur = _read_int(limit), _read_int(used)
        if lim is not None and cur is not None and lim < 2**60:  # v1 writes 2**63 for none
            avail = min(avail, max(lim - cur, 0))
    return avail
