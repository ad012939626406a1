"""Ray for the collector (``collector.backend=ray``): the runtime, and whether the cluster can
place the actors at all (TorchRL's RayCollector waits without a bound for one it cannot)."""

from __future__ import annotations

import contextlib

__all__ = ["ACTOR_RESOURCES", "check_resources", "ray_runtime"]

#: what each Ray collection actor asks the cluster for
ACTOR_RESOURCES = {"num_cpus": 1, "num_gpus": 0, "memory": 2 * 1024**3}


@contextlib.contextmanager
def ray_runtime(ray_init: dict):
    """Ray initialised with ``ray_init`` while inside, through TorchRL's own runtime lease
    where this TorchRL has it, so that the RayCollector built inside still owns (and shuts
    down) the runtime it would have started itself."""
    try:
        from torchrl._comm.ray_runtime import _RayRuntimeLease
    except ImportError:  # another TorchRL: initialise Ray directly
        import ray

        if not ray.is_initialized():
            ray.init(**ray_init)
        yield
        return
    lease = _RayRuntimeLease.acquire(ray_init)
    try:
        yield
    finally:
        lease.release()


def check_resources(workers: int) -> None:
    """A one-line error when the Ray cluster cannot place ``workers`` actors now: TorchRL's
    RayCollector would wait without a bound for an actor that is never scheduled."""
    import ray

    free = ray.available_resources()
    need = {
        "CPU": workers * ACTOR_RESOURCES["num_cpus"],
        "memory": workers * ACTOR_RESOURCES["memory"],
    }
    short = {k: v for k, v in need.items() if free.get(k, 0.0) < v}
    if short:
        have = ", ".join(_amount(k, free.get(k, 0.0)) for k in need)
        want = ", ".join(_amount(k, v) for k, v in need.items())
        raise ValueError(
            f"the Ray cluster has {have} free; collector.workers={workers} needs {want} "
            "(one actor each): start Ray with more (ray_init num_cpus / memory) or use fewer "
            "workers"
        )


def _amount(key: str, value: float) -> str:
    return f"{value / 1024**3:.1f} GiB memory" if key == "memory" else f"{value:g} {key}"
