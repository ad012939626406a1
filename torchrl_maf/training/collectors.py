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

**Failures.** :func:`make_collector` returns a :class:`SupervisedCollector`: every wait on a
worker (start-up, a batch, the weight-sync acknowledgement, shutdown) is bounded by
``timeout`` seconds, a dead worker ends the wait within about a second, and either raises one
:class:`CollectorError` whose message names the worker, its pid, its exit status and the phase.
TorchRL's own waits on a batch and at start-up poll the workers' health; its weight-sync
acknowledgement (``SharedMemWeightSyncScheme._wait_for_ack``) is a ``Queue.get`` without a
timeout, which :class:`SupervisedCollector` replaces by a polling wait of its own. A worker
alive but silent past ``timeout`` is killed, which turns the wait into the dead-worker case.
Used as a context manager, the collector and its workers are shut down however the block ends.
Workers ignore SIGINT and SIGTERM: the trainer owns their lifetime (a Ctrl-C in a terminal
reaches the whole process group, and the trainer's stop at the next iteration needs them).
"""

from __future__ import annotations

import contextlib
import functools
import multiprocessing
import queue
import signal
import threading
from collections.abc import Callable, Iterator

import torch
from storm_airspace import AirspaceConfig
from storm_airspace._limits import one_line
from tensordict import TensorDictBase
from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector

from torchrl_maf.envs import StormAirspaceEnv

from . import _ray

__all__ = [
    "COLLECTOR_BACKENDS",
    "ITERATION_SEED_STRIDE",
    "CollectorError",
    "SupervisedCollector",
    "check_collector",
    "make_collector",
    "sync_policy",
    "worker_seed",
]

#: where the collecting workers run (the recipe's ``collector.backend``)
COLLECTOR_BACKENDS = ("local", "ray")

#: Seed offsets of the scenarios a run draws: per collecting worker, and per training iteration
#: (a resumed run's workers; the recipe's deterministic J_c scenarios of each iteration), so a
#: resumed run draws what the uninterrupted one would. Both are primes: no worker's offset
#: equals an iteration's below 104,729 iterations.
WORKER_SEED_STRIDE = 104729
ITERATION_SEED_STRIDE = 7919


def worker_seed(seed: int, worker: int, start_iteration: int = 0) -> int:
    """The scenario seed of worker ``worker`` for a run (or a resumed part of it) that starts
    at ``start_iteration``: distinct per worker and per resumption point.

    Example:
        >>> worker_seed(0, 0), worker_seed(0, 1), worker_seed(1, 0)
        (104729, 209458, 104730)
    """
    return (
        int(seed)
        + WORKER_SEED_STRIDE * (int(worker) + 1)
        + ITERATION_SEED_STRIDE * int(start_iteration)
    )


def _worker_env(config: dict, *, num_envs: int, seed: int) -> StormAirspaceEnv:
    """A worker's env; it also seeds the worker's torch generator (the exploration noise),
    which a fresh worker process would otherwise draw at random. In a worker process it also
    ignores SIGINT and SIGTERM: the trainer stops at a safe point and shuts its workers down
    itself (a Ctrl-C reaches every process of the terminal's process group)."""
    if multiprocessing.parent_process() is not None and threading.current_thread() is (
        threading.main_thread()
    ):
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)
    torch.manual_seed(seed)
    return StormAirspaceEnv(config, num_envs=num_envs, seed=seed)


def check_collector(*, workers, backend: str, n_envs: int, sync=True, timeout=60.0) -> None:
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
    if isinstance(timeout, bool) or not isinstance(timeout, int | float) or not timeout > 0:
        raise ValueError(
            f"collector.timeout={timeout!r} is invalid: expected a number of seconds > 0"
        )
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
    timeout: float = 300.0,
) -> SupervisedCollector:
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
        timeout: the most seconds any wait on a worker may last (start-up, one batch, one
            weight sync); past it the worker is killed and :class:`CollectorError` raised.

    Returns:
        A :class:`SupervisedCollector` around TorchRL's collector (iterate it, call
        :func:`sync_policy` on it, use it as a context manager to shut it down).

    Raises:
        CollectorError: a worker failed or timed out during start-up (the workers already
            started are shut down).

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
    check_collector(workers=workers, backend=backend, n_envs=n_envs, sync=sync, timeout=timeout)
    started: list = []  # a RayCollector being built: the start-up deadline reaches its actors
    build = functools.partial(
        _build_collector, env=env, policy=policy, frames_per_batch=frames_per_batch,
        total_frames=total_frames, postproc=postproc, workers=workers, backend=backend,
        ray_init=ray_init, seed=seed, start_iteration=start_iteration, sync=sync,
        started=started,
    )  # fmt: skip
    return SupervisedCollector.start(build, timeout=timeout, started=started)


def _build_collector(
    *, env, policy, frames_per_batch, total_frames, postproc, workers, backend, ray_init, seed,
    start_iteration, sync, started=None,
):  # fmt: skip
    """TorchRL's collector for :func:`make_collector`'s arguments (checked there)."""
    n_envs = int(env.num_envs)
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

    class _Started(RayCollector):  # known to the start-up deadline before __init__ returns
        def __init__(self, *args, **kwargs):
            if started is not None:
                started.append(self)
            super().__init__(*args, **kwargs)

    with _ray.ray_runtime(dict(ray_init or {})):
        _ray.check_resources(workers)
        return _Started(
            fns,
            policy,
            sync=True,
            num_collectors=workers,
            ray_init_config=dict(ray_init or {}),
            remote_configs=_ray.ACTOR_RESOURCES,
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
    the single collector steps the trainer's own policy object). On a
    :class:`SupervisedCollector` the wait for the workers' acknowledgement is bounded."""
    if isinstance(collector, SupervisedCollector):
        collector.sync_policy()
    elif not isinstance(collector, Collector):
        collector.update_policy_weights_()


class CollectorError(RuntimeError):
    """A collecting worker died, failed or stopped answering; the message is one line naming
    the worker, its pid, its exit status and what the trainer was waiting for (``phase``:
    ``start-up``, ``a batch`` or ``the weight-sync acknowledgement``)."""

    def __init__(self, message: str, *, phase: str = "") -> None:
        super().__init__(message)
        self.phase = phase


def _exit_status(code: int | None) -> str:
    if code is None:
        return "still running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit status {code}"


class SupervisedCollector:
    """A TorchRL collector whose waits on workers are bounded and whose workers are always shut
    down (``with`` block); any failure of a worker is one :class:`CollectorError` line.

    Made by :func:`make_collector`; iterate it like the collector it wraps (``.collector``),
    whose other attributes it passes through.

    Args:
        collector: TorchRL's collector (``Collector``, ``MultiSyncCollector``,
            ``MultiAsyncCollector`` or ``RayCollector``).
        timeout: the most seconds one wait on the workers may last.

    Example:
        >>> from torchrl_maf.envs import StormAirspaceEnv
        >>> env = StormAirspaceEnv(preset="paper-n4", num_envs=2, seed=0)
        >>> with make_collector(env=env, policy=None, frames_per_batch=2 * 150,
        ...                     total_frames=2 * 150, timeout=30) as col:
        ...     [batch.batch_size for batch in col]
        [torch.Size([2, 150])]
    """

    def __init__(self, collector, *, timeout: float = 300.0) -> None:
        self.collector = collector
        self.timeout = float(timeout)
        self._expired: str | None = None  # the phase a deadline ran out in
        self._closed = False
        self._bound_weight_acks()

    @classmethod
    def start(
        cls, build: Callable[[], object], *, timeout: float, started: list | None = None
    ) -> SupervisedCollector:
        """Build a collector (``build()``) within ``timeout`` seconds; on any failure the worker
        processes it started are killed and a one-line :class:`CollectorError` raised.
        ``started``: where ``build`` puts a RayCollector as soon as it exists, so that the
        deadline can ``ray.kill`` the actors it waits on."""
        before = set(multiprocessing.active_children())
        seen: list = []  # the workers started so far (a dead one leaves active_children())
        done = threading.Event()

        def watch() -> None:
            while not done.wait(0.05):
                seen.extend(p for p in multiprocessing.active_children()
                            if p not in before and p not in seen)  # fmt: skip

        watcher = threading.Thread(target=watch, daemon=True)
        watcher.start()
        probe = cls.__new__(cls)  # a deadline before the object exists
        probe._expired, probe.timeout = None, float(timeout)
        probe._starting = started if started is not None else []
        try:
            with probe._deadline("start-up", lambda: seen):
                collector = build()
        except (Exception, KeyboardInterrupt) as err:
            done.set()
            watcher.join()
            seen.extend(p for p in multiprocessing.active_children()
                        if p not in before and p not in seen)  # fmt: skip
            dead = [(i, p) for i, p in enumerate(sorted(seen, key=lambda p: p.pid))
                    if not p.is_alive()]  # fmt: skip
            for p in seen:
                if p.is_alive():
                    p.kill()
                p.join(timeout=5)
            if isinstance(err, KeyboardInterrupt):
                raise
            if probe._expired:
                why = f"did not start within collector.timeout={timeout:g} s"
            elif dead:  # the first that failed (the others may have exited after it)
                i, p = min(dead, key=lambda ip: (ip[1].exitcode == 0, ip[0]))
                why = f"worker {i} (pid {p.pid}) {_exit_status(p.exitcode)} during start-up"
            else:
                why = f"start-up failed: {_first_line(err)}"
            raise CollectorError(f"collector {why}", phase="start-up") from None
        finally:
            done.set()
        return cls(collector, timeout=timeout)

    # -- what the recipe calls

    def __iter__(self) -> Iterator:
        it = iter(self.collector)
        while True:
            try:
                with self._deadline("a batch"):
                    data = next(it)
            except StopIteration:
                return
            except Exception as err:
                if isinstance(self.collector, Collector) and not self._expired:
                    raise  # in-process: the policy's or env's own error, not a worker's
                raise self._failure("a batch", err) from None
            yield data

    def sync_policy(self) -> None:
        """Send the policy weights to the workers, waiting at most ``timeout`` seconds."""
        if isinstance(self.collector, Collector):
            return  # in-process: the collector steps the trainer's own policy
        try:
            with self._deadline("the weight-sync acknowledgement"):
                self.collector.update_policy_weights_()
        except Exception as err:  # noqa: BLE001 - whatever a worker's death raises in TorchRL
            raise self._failure("the weight-sync acknowledgement", err) from None

    def shutdown(self) -> None:
        """Stop the workers: TorchRL's shutdown (bounded), then a kill of any worker left."""
        if self._closed:
            return
        self._closed = True
        procs = self.procs
        try:
            if procs:
                self.collector.shutdown(timeout=min(self.timeout, 10.0))
            else:
                self.collector.shutdown()
        except Exception:  # noqa: BLE001 - a worker already dead; the kills below finish it
            pass
        for p in procs:
            with contextlib.suppress(ValueError):  # a process TorchRL closed already
                if p.is_alive():
                    p.kill()
                p.join(timeout=5)

    def __enter__(self) -> SupervisedCollector:
        return self

    def __exit__(self, *exc) -> None:
        self.shutdown()

    def __getattr__(self, name: str):  # only for names this class does not define
        if name == "collector":
            raise AttributeError(name)
        return getattr(self.collector, name)

    # -- how

    @property
    def procs(self) -> list:
        """The worker processes (none for the in-process collector and for Ray actors)."""
        return list(getattr(self.collector, "procs", None) or [])

    def _dead(self):
        """The worker that failed: the first dead one, one that failed before those that
        exited cleanly (TorchRL stops the others once it sees one dead)."""
        dead = []
        for i, p in enumerate(self.procs):
            with contextlib.suppress(ValueError):  # closed by TorchRL after a failure
                if not p.is_alive():
                    dead.append((p.exitcode == 0, i, p))
        return min(dead, key=lambda d: d[:2])[1:] if dead else None

    def _failure(self, phase: str, err: BaseException) -> CollectorError:
        if self._expired:
            msg = (
                f"collector worker timed out: no answer within collector.timeout="
                f"{self.timeout:g} s while the trainer waited for {self._expired}"
            )
        elif isinstance(err, CollectorError):
            return err
        else:
            dead = getattr(err, "dead_worker", None) or self._dead()
            if dead is not None:
                i, p = dead
                msg = (
                    f"collector worker {i} (pid {p.pid}) {_exit_status(p.exitcode)} while the "
                    f"trainer waited for {phase}"
                )
            else:
                msg = f"collector failed while the trainer waited for {phase}: {_first_line(err)}"
        self.shutdown()  # the other workers too, now
        return CollectorError(msg, phase=phase)

    @contextlib.contextmanager
    def _deadline(self, phase: str, procs: Callable[[], list] | None = None):
        """Kill the workers if the block outlasts ``timeout``: every TorchRL wait then sees a
        dead worker and returns, so no wait outlives its bound by more than its poll period."""

        def expire() -> None:
            self._expired = phase
            for p in (procs or (lambda: self.procs))():
                with contextlib.suppress(ValueError, OSError):
                    if p.is_alive():
                        p.kill()
            self._kill_ray_actors()

        timer = threading.Timer(self.timeout, expire)
        timer.daemon = True
        timer.start()
        try:
            yield
        finally:
            timer.cancel()

    def _kill_ray_actors(self) -> None:
        """Ray actors are not processes of ours: ``ray.kill`` them, so the ``ray.wait`` of
        TorchRL's RayCollector (which has no timeout) returns with their error."""
        collectors = [getattr(self, "collector", None), *getattr(self, "_starting", [])]
        actors = [
            a for c in collectors for a in (getattr(c, "_remote_collectors", None) or [])
        ]  # (the attribute, not the property: it may not exist yet during start-up)
        if not actors:
            return
        import ray

        for actor in list(actors):
            with contextlib.suppress(Exception):  # an actor already gone with its node
                ray.kill(actor)

    def _bound_weight_acks(self) -> None:
        """Replace the weight-sync scheme's unbounded acknowledgement wait by one that polls
        the workers' health every second (TorchRL 0.14's ``_wait_for_ack`` blocks forever on a
        worker that died)."""
        schemes = getattr(self.collector, "_weight_sync_schemes", None) or {}
        for scheme in schemes.values():
            if isinstance(getattr(scheme, "_ack_queues", None), dict):
                scheme._wait_for_ack = functools.partial(self._wait_for_ack, scheme)

    def _wait_for_ack(self, scheme, worker_ids=None, timeout=None) -> None:
        queues = scheme._ack_queues
        if worker_ids is None:
            worker_ids = list(queues)
        elif isinstance(worker_ids, int):
            worker_ids = [worker_ids]
        for w in worker_ids:
            while True:
                try:
                    queues[w].get(timeout=1.0)
                    break
                except queue.Empty:
                    dead = self._dead()
                    if dead is not None:
                        err = RuntimeError("a worker died")
                        err.dead_worker = dead
                        raise err from None
                    if self._expired:
                        raise TimeoutError("weight sync") from None


def _first_line(err: BaseException) -> str:
    return f"{type(err).__name__}: {one_line(err)}"
