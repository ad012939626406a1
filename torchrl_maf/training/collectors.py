"""The training collector: one TorchRL Collector, a MultiSyncCollector over worker processes, or
a RayCollector over the actors of a Ray cluster.

With ``workers = 1`` the recipe's env is stepped in the trainer's process (TorchRL's
:class:`~torchrl.collectors.Collector`), as before. With ``workers = W > 1`` TorchRL's
:class:`~torchrl.collectors.MultiSyncCollector` runs ``W`` processes, each with its own
:class:`~torchrl_maf.envs.StormAirspaceEnv` of ``n_envs / W`` scenarios; their batches are
concatenated along the scenario axis (``cat_results=0``), so the recipe sees the same
``[n_envs, T]`` batch either way. After each round of updates the trainer sends the new policy
weights to the workers (:func:`sync_policy`), which TorchRL's collector does for the
parameters and buffers of the policy (the exploration noise's annealed sigma included).

``sync=False`` (``collector.sync=false``) uses TorchRL's
:class:`~torchrl.collectors.MultiAsyncCollector` instead: each of the ``W`` workers (one is
allowed) flies whole batches of ``n_envs`` scenarios and starts its next batch as soon as it
has handed one over, so collection overlaps the trainer's updates on a free core. The policy
a batch flies is then one round of updates older (it starts before the trainer has sent the
weights of the batch before), and when the new weights reach a worker depends on timing, so
asynchronous runs do not repeat bit for bit.

``backend="ray"`` runs the same workers as Ray actors (TorchRL's ``RayCollector``, synchronous),
on a local Ray instance or on a cluster's nodes (docs/training.md has the commands).

Each worker draws its own scenarios and exploration noise (seed :func:`worker_seed`), so a
run with ``W`` workers trains on other scenarios than the same run with one; with W and the
seed fixed, the collected batches repeat (tested).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import torch
from storm_airspace import AirspaceConfig
from tensordict import TensorDictBase
from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector

from torchrl_maf.envs import StormAirspaceEnv

__all__ = ["COLLECTOR_BACKENDS", "check_collector", "make_collector", "sync_policy", "worker_seed"]

#: where the collecting workers run (the recipe's ``collector.backend``)
COLLECTOR_BACKENDS = ("local", "ray")


def worker_seed(seed: int, worker: int, start_iteration: int = 0) -> int:
    """The scenario seed of worker ``worker`` for a run (or a resumed part of it) that starts
    at ``start_iteration``: distinct per worker and per resumption point.

    Example:
        >>> worker_seed(0, 0), worker_seed(0, 1), worker_seed(1, 0)
        (104729, 209458, 104730)
    """
    return int(seed) + 104729 * (int(worker) + 1) + 7919 * int(start_iteration)


def _worker_env(config: dict, *, num_envs: int, seed: int) -> StormAirspaceEnv:
    """A worker's env; it also seeds the worker's torch generator (the exploration noise),
    which a fresh worker process would otherwise draw at random."""
    torch.manual_seed(seed)
    return StormAirspaceEnv(config, num_envs=num_envs, seed=seed)


def check_collector(*, workers, backend: str, n_envs: int, sync=True) -> None:
    """Raise a one-line ``ValueError`` naming a bad ``collector.*`` setting (the recipe's
    config check and :func:`make_collector` share it)."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"collector.workers={workers!r} is invalid: expected an integer >= 1")
    if backend not in COLLECTOR_BACKENDS:
        raise ValueError(
            f"collector.backend={backend!r} is invalid; allowed: {list(COLLECTOR_BACKENDS)}"
        )
    if not isinstance(sync, bool):
        raise ValueError(f"collector.sync={sync!r} is invalid: expected true or false")
    if not sync:
        if backend != "local":
            raise ValueError(
                f"collector.sync=false is invalid with collector.backend={backend!r}: "
                "asynchronous collection runs on local worker processes only (backend=local)"
            )
        return  # each asynchronous worker flies whole batches of n_envs scenarios
    if n_envs % workers:
        raise ValueError(
            f"collector.workers={workers} is invalid: schedule.n_envs={n_envs} must be a "
            "multiple of it (each worker flies n_envs / workers scenarios)"
        )


def make_collector(
    *,
    env: StormAirspaceEnv,
    policy: Callable[[TensorDictBase], TensorDictBase],
    frames_per_batch: int,
    total_frames: int,
    postproc: Callable[[TensorDictBase], TensorDictBase] | None = None,
    workers: int = 1,
    backend: str = "local",
    ray_init: dict | None = None,
    seed: int = 0,
    start_iteration: int = 0,
    sync: bool = True,
):
    """A collector whose every batch is ``env.num_envs`` fresh scenarios flown for one cap.

    Args:
        env: the training env (``workers = 1``: stepped in this process; otherwise its config
            and batch size are what each worker's env is built from).
        policy: the exploring policy.
        frames_per_batch: frames per batch, all workers together (``num_envs * cap``).
        total_frames: frames of the whole run.
        postproc: applied to each batch (e.g. :class:`~torchrl_maf.training.LeavePenalty`).
        workers: collecting processes (Ray actors with ``backend="ray"``);
            ``env.num_envs`` must be a multiple of it.
        backend: ``local`` (this machine: :class:`~torchrl.collectors.Collector`, or
            :class:`~torchrl.collectors.MultiSyncCollector` when ``workers > 1``) or ``ray``
            (TorchRL's :class:`~torchrl.collectors.distributed.RayCollector`, synchronous:
            one rollout per actor per batch; needs the ``ray`` extra).
        ray_init: keyword arguments of ``ray.init`` (``{}``: join the cluster of
            ``RAY_ADDRESS`` if set, else start a local Ray instance; ``{"address": "auto"}``:
            the running cluster).
        seed: the run's seed (the workers' scenario seeds derive from it).
        start_iteration: the iteration this collector starts at (a resumed run's workers draw
            other scenarios than the interrupted run's first ones).
        sync: ``False``: :class:`~torchrl.collectors.MultiAsyncCollector`, ``workers``
            background processes that each fly whole batches of ``env.num_envs`` scenarios
            and collect the next batch while the trainer updates (``workers = 1`` allowed;
            local backend only; runs do not repeat bit for bit).

    Example:
        >>> from torchrl_maf.envs import StormAirspaceEnv
        >>> env = StormAirspaceEnv(preset="paper-n4", num_envs=2, seed=0)
        >>> col = make_collector(env=env, policy=None, frames_per_batch=2 * 150,
        ...                      total_frames=2 * 150)
        >>> next(iter(col)).batch_size
        torch.Size([2, 150])
        >>> col.shutdown()
    """
    n_envs = int(env.num_envs)
    check_collector(workers=workers, backend=backend, n_envs=n_envs, sync=sync)
    common = dict(
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        reset_at_each_iter=True,
        postproc=postproc,
        auto_register_policy_transforms=False,
    )
    if workers == 1 and backend == "local" and sync:
        return Collector(env, policy, **common)
    config: AirspaceConfig = env.config
    fns = [
        functools.partial(
            _worker_env,
            config.to_dict(),
            num_envs=n_envs // workers if sync else n_envs,
            seed=worker_seed(seed, w, start_iteration),
        )
        for w in range(workers)
    ]
    if not sync:
        return MultiAsyncCollector(fns, policy, **common)
    if backend == "local":
        return MultiSyncCollector(fns, policy, cat_results=0, **common)
    try:
        import ray  # noqa: F401 - RayCollector imports it lazily; fail here with the fix
        from torchrl.collectors.distributed import RayCollector
    except ImportError:
        raise ValueError(
            "collector.backend='ray' needs Ray: pip install 'ray>=2.40' (the ray extra)"
        ) from None
    # sync: every batch holds one [n_envs / W, T] rollout per Ray actor, stacked; the
    # postproc flattens them to the recipe's [n_envs, T] before the user's postproc
    user_postproc = common.pop("postproc")
    return RayCollector(
        fns,
        policy,
        sync=True,
        num_collectors=workers,
        ray_init_config=dict(ray_init or {}),
        remote_configs={"num_cpus": 1, "num_gpus": 0, "memory": 2 * 1024**3},
        postproc=_FlattenWorkers(user_postproc),
        collector_kwargs={"auto_register_policy_transforms": False},
        frames_per_batch=common["frames_per_batch"],
        total_frames=common["total_frames"],
        reset_at_each_iter=True,
    )


class _FlattenWorkers:
    """``[W, n_envs / W, T]`` -> ``[n_envs, T]``, then an optional further postproc."""

    def __init__(self, then=None) -> None:
        self.then = then

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        if batch.ndim == 3:
            batch = batch.reshape(-1, batch.shape[-1])
        return self.then(batch) if self.then is not None else batch


def sync_policy(collector) -> None:
    """Send the trainer's policy weights to the collector's workers (nothing to do in-process:
    the single collector steps the trainer's own policy object)."""
    if not isinstance(collector, Collector):
        collector.update_policy_weights_()
