"""The process pool of an evaluation with ``workers > 1``: chunks flown by worker processes,
handed back in chunk order, with the numbers of the one-process loop."""

from __future__ import annotations

import gc
import multiprocessing
import pickle
from collections import deque
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import torch

from .rollout import _chunk_env, _fly_chunk

__all__: list[str] = []

#: what a worker process flies with (set by :func:`_init_worker`)
_WORKER: dict = {}


def _init_worker(policy, factory, cfg, sc, seed, record) -> None:
    torch.set_num_threads(1)
    _WORKER.update(policy=policy, factory=factory, cfg=cfg, sc=sc, seed=seed, record=record)
    gc.freeze()  # a worker's own process: its collections after each chunk stay cheap


def _worker_chunk(start: int, b: int, scen_state: dict) -> dict:
    w = _WORKER
    scen_rng = _generator(scen_state)
    e, td = _chunk_env(w["cfg"], w["sc"], "cpu", b, scen_rng, w["seed"], start)
    out = _fly_chunk(w["policy"], w["factory"], e, td, start, w["record"], w["cfg"])
    del e, td
    gc.collect()  # the chunk's env cycles (see protocol._garbage_collector), before the next chunk
    return out


def _generator(state: dict) -> np.random.Generator:
    bit_generator = getattr(np.random, state["bit_generator"])()
    bit_generator.state = state
    return np.random.Generator(bit_generator)


def _fly_in_pool(
    policy, name, factory, cfg, sc, seed, n_runs, chunk, starts, record, n_proc, scen_rng, method
) -> Iterator[tuple[int, dict]]:
    """The chunks flown by ``n_proc`` processes, ``(start, chunk)`` in chunk order.

    The scenario stream is shared by the chunks in turn, so this process draws the scenarios
    of each chunk first (as the one-process loop does) and hands each worker the stream's
    state at its chunk's first run; the worker draws the same scenarios again. At most
    ``2 * n_proc`` chunks are handed out ahead of the one merged next, so the chunks waiting
    in memory do not grow with the runs. ``method`` is the start method
    (:func:`~.protocol._start_method`).
    """
    if method != "fork":  # fork hands the policy over as it is; spawn pickles it
        try:
            pickle.dumps(policy)
        except Exception as err:  # noqa: BLE001 - any pickling failure means the same
            why = " ".join(str(err).split())
            raise ValueError(
                f"evaluate policy {name} cannot be sent to worker processes "
                f"(start method {method!r} pickles it: {why}); pass a module-level factory "
                "or an nn.Module, or workers=1"
            ) from None

    def jobs() -> Iterator[tuple[int, int, dict]]:
        for start in starts:
            b = min(chunk, n_runs - start)
            state = scen_rng.bit_generator.state
            _chunk_env(cfg, sc, "cpu", b, scen_rng, seed, start)  # advance past its scenarios
            yield start, b, state

    with ProcessPoolExecutor(
        max_workers=n_proc,
        mp_context=multiprocessing.get_context(method),
        initializer=_init_worker,
        initargs=(policy, factory, cfg, sc, int(seed), tuple(record)),
    ) as pool:
        pending: deque = deque()
        try:
            for job in jobs():
                pending.append((job[0], pool.submit(_worker_chunk, *job)))
                if len(pending) >= 2 * n_proc:
                    start, f = pending.popleft()
                    yield start, f.result()
            while pending:
                start, f = pending.popleft()
                yield start, f.result()
        except BaseException:
            for _, f in pending:
                f.cancel()
            raise
