"""The evaluation protocol: score any policy the way the paper scores (per-aircraft outcomes).

``evaluate`` runs ``n_runs`` scenarios side by side in one :class:`StormAirspaceEnv`, steps
them without resets until every aircraft has an outcome, and reads the per-aircraft metrics
of the simulator. The outcome of an aircraft is exactly one of ``reached``,
``aircraft_los``, ``storm_los``, ``left_airspace``, ``timeout``: the five rates partition the
``n_runs * n_aircraft`` aircraft-runs, as the paper's triples (aircraft LOS / storm LOS / goal
reach) do.

Seeding: the scenarios of a seed are the ones ``StormAirspaceEnv(num_envs=n_runs,
seed=seed)`` draws on its first reset, whatever the method, ``sigma``, ``max_batch`` or
``workers`` (the scenario generator reads one stream that nothing else touches); position
noise comes from a second stream per chunk of runs, seeded from ``(seed, first run of the
chunk)``, so at ``sigma > 0`` the noise a run sees depends on the chunking.

Identity across chunk sizes: the scenarios of a seed never depend on the chunking; at
``sigma = 0`` nothing else is random, so the outcomes agree across chunk sizes as far as the
policy's own arithmetic does not depend on the batch size (the planners and the shipped
policies agree in the tests); at ``sigma > 0`` another chunk size flies other noise.

Workers: ``workers > 1`` flies the chunks in a pool of processes (``fork`` where the
platform has it, else ``spawn``; one torch thread each) and merges them in chunk order; for
the same seed and chunk size the result (counts, rates, episode counts, distance ratio,
heading changes, reward, steps, trajectories) is the one of ``workers=1``; only ``timing``
differs (it records ``workers``), as each chunk gets the scenario stream's state at its
first run and its own noise stream. The policy reaches the workers as it is with ``fork``;
``spawn`` pickles it, so a lambda or closure then raises ValueError (pass a module-level
factory or an nn.Module). A policy object (not a factory) must not carry state from one
chunk to the next, as each worker has its own copy.

Size: runs are flown in chunks of at most :func:`default_max_batch` runs unless ``max_batch``
says otherwise (a chunk's estimated memory, :func:`run_bytes`, within
:data:`DEFAULT_CHUNK_BYTES`: 4596 runs of paper-n8, 476 of scale-600), so memory does not
grow with ``n_runs`` but by the few hundred bytes per run the result keeps
(:func:`kept_bytes`: its outcome string, its return, its aircraft's heading changes and
distance ratios);
an evaluation of at most one default chunk is flown in one batch, as before chunking became
the default. A request whose estimate exceeds the memory available (:func:`available_memory`)
is refused before any run (:func:`plan_evaluation`). With ``workers > 1`` the default chunk
is at most ``ceil(n_runs / workers)`` runs, so that each worker gets one.

This module holds :func:`evaluate` and its plan (chunk size, memory check, progress, the
collection of a chunk's garbage); the parts it calls each have a module of their own, and
every name is re-exported here: the result schema, its checks and its file
(:mod:`.result`), the rollout :func:`fly` and a chunk's flight (:mod:`.rollout`), the merge of
the chunks into a result (:mod:`.tally`), the process pool (:mod:`.pool`), the statistics
(:mod:`.stats`: :func:`wilson_interval`, :func:`distance_ratios`, the per-run outcomes) and
the memory estimates (:mod:`.memory`).
"""

from __future__ import annotations

import contextlib
import gc
import inspect
import math
import multiprocessing
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from storm_airspace import AirspaceConfig, as_scenario

from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.envs.storm_airspace_env import make_config

# the parts of the protocol, each in its own module; re-exported so that
# ``from torchrl_maf.evaluation.protocol import X`` keeps working for every name it had
from .memory import available_memory, kept_bytes, run_bytes
from .pool import _fly_in_pool
from .result import (
    EPISODE_KEYS,
    FORMAT,
    MAX_RESULT_BYTES,
    OUTCOME_KEYS,
    EvaluationResult,
    result_file_bytes,
)
from .result import FORMAT_VERSION as FORMAT_VERSION
from .result import RATE_TOLERANCE as RATE_TOLERANCE
from .result import _dumps as _dumps
from .rollout import Flight, _chunk_env, _fly_chunk, fly
from .stats import distance_ratios, episode_outcomes, outcome_strings, wilson_interval
from .tally import _Tally

__all__ = [
    "evaluate",
    "EvaluationResult",
    "wilson_interval",
    "episode_outcomes",
    "outcome_strings",
    "distance_ratios",
    "fly",
    "Flight",
    "OUTCOME_KEYS",
    "EPISODE_KEYS",
    "FORMAT",
    "DEFAULT_CHUNK_BYTES",
    "MAX_RESULT_BYTES",
    "EvaluationPlan",
    "plan_evaluation",
    "default_max_batch",
    "run_bytes",
    "kept_bytes",
    "result_file_bytes",
    "available_memory",
]

# the chunk size and its memory check stay with evaluate (not in .memory): they decide how it
# flies, and tests and callers set DEFAULT_CHUNK_BYTES / available_memory on this module
#: the estimated memory of one chunk of runs when ``max_batch`` is not given: 4596 runs of
#: paper-n8, 476 of scale-600, so every published evaluation (at most 300 runs) is one batch
DEFAULT_CHUNK_BYTES = 512 * 2**20


def default_max_batch(config: AirspaceConfig) -> int:
    """The chunk size when ``max_batch`` is not given: the most runs whose estimated memory
    (:func:`run_bytes`) fits :data:`DEFAULT_CHUNK_BYTES`, at least 1.

    A function of the config alone, never of the machine, so that a seed gives the same
    numbers everywhere (at ``sigma > 0`` the chunk size decides the noise).

    Example:
        >>> from storm_airspace import preset_config
        >>> default_max_batch(preset_config("paper-n8")), default_max_batch(preset_config("scale-600"))
        (4596, 476)
    """
    return max(1, DEFAULT_CHUNK_BYTES // run_bytes(config.n_aircraft, config.n_storms))


def _magnitude(n: int) -> str:
    """``1eK`` for a huge integer: ``float()`` overflows past 1e308 and ``str()`` refuses more
    than 4300 digits, but a message needs only the order of magnitude."""
    return f"1e{int(n.bit_length() * math.log10(2))}"


def _size(n: int) -> str:
    if n >= 10**18:
        return f"{_magnitude(n)} bytes"
    for unit, scale in (("TB", 10**12), ("GB", 10**9), ("MB", 10**6), ("KB", 10**3)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{n} bytes"


def _count_text(n: int, noun: str = "") -> str:
    """``n`` for a message, an order of magnitude where it is huge (``--runs 1e300``)."""
    text = str(n) if n < 10**15 else _magnitude(n)
    if not noun:
        return text
    return f"{text} {noun}" if n == 1 else f"{text} {noun}s"


@dataclass(frozen=True)
class EvaluationPlan:
    """How an evaluation will fly, and what it is estimated to take (:func:`plan_evaluation`).

    Attributes:
        config: the AirspaceConfig flown (preset, overrides, scenario and sigma applied).
        n_runs: runs; chunk: runs side by side at most; chunks: their number.
        workers: processes that fly the chunks (at most ``chunks``).
        run_bytes: estimated peak memory of one run while it flies (:func:`run_bytes`).
        memory_bytes: the estimate of the whole evaluation: the chunks in memory at once
            (one, or ``workers`` plus the one this process draws scenarios in) and what the
            result keeps of every run (:func:`kept_bytes`).
        available_bytes: :func:`available_memory` when planned (None: not known).
    """

    config: AirspaceConfig
    n_runs: int
    chunk: int
    chunks: int
    workers: int
    run_bytes: int
    memory_bytes: int
    available_bytes: int | None


def plan_evaluation(
    *,
    scenario: Any = None,
    preset: str | None = None,
    config: AirspaceConfig | Mapping | None = None,
    n_runs: int = 100,
    sigma: float | None = None,
    max_batch: int | None = None,
    workers: int = 1,
    check_memory: bool = True,
) -> EvaluationPlan:
    """The chunking of an evaluation and its memory estimate; refuses one the machine cannot
    hold, before anything is built (the arguments are those of :func:`evaluate`).

    Raises:
        ValueError: (one line, the estimate and the limit) the estimated memory exceeds
            :func:`available_memory` (with ``check_memory``), or a bad argument.

    Example:
        >>> plan = plan_evaluation(preset="paper-n8", n_runs=10_000)
        >>> plan.chunk, plan.chunks
        (4596, 3)
    """
    _check_positive_int("n_runs", n_runs)
    _check_positive_int("max_batch", max_batch, allow_none=True)
    _check_positive_int("workers", workers)
    sc = as_scenario(scenario)
    overrides = {} if sigma is None else {"sigma": float(sigma)}
    cfg = make_config(config, preset=preset, **overrides)
    if sc is not None:
        cfg = sc.config(cfg)
    return _plan(cfg, n_runs, max_batch, workers, check_memory=check_memory)


def _plan(
    cfg: AirspaceConfig,
    n_runs: int,
    max_batch: int | None,
    workers: int,
    *,
    check_memory: bool = True,
    env: bool = False,
) -> EvaluationPlan:
    if env:  # the env's own runs, in one batch that already exists
        chunk = n_runs
    elif max_batch is not None:
        chunk = min(max_batch, n_runs)
    else:  # the default chunk, or an equal share per worker where that is smaller
        chunk = min(default_max_batch(cfg), -(-n_runs // workers))
    chunks = -(-n_runs // chunk)
    n_proc = 1 if env else min(workers, chunks)
    per_run = run_bytes(cfg.n_aircraft, cfg.n_storms)
    in_memory = 1 if n_proc == 1 else n_proc + 1  # the pool's, and the scenarios drawn here
    flying = in_memory * chunk * per_run
    kept = n_runs * kept_bytes(cfg.n_aircraft)
    plan = EvaluationPlan(
        config=cfg,
        n_runs=n_runs,
        chunk=chunk,
        chunks=chunks,
        workers=n_proc,
        run_bytes=per_run,
        memory_bytes=flying + kept,
        available_bytes=available_memory() if check_memory and not env else None,
    )
    avail = plan.available_bytes
    if avail is not None and plan.memory_bytes > avail:
        n, s = cfg.n_aircraft, cfg.n_storms
        if per_run > avail:
            fix = "fly fewer aircraft or storms"
        elif flying >= kept and chunk > 1:
            most = max(1, (avail - kept) // (in_memory * per_run))
            fix = f"pass a smaller max_batch (at most {most})"
        else:
            fix = f"fly fewer runs (at most about {max(avail - flying, 0) // kept_bytes(n)})"
        at_once = f"{in_memory} chunks" if in_memory > 1 else "a chunk"
        raise ValueError(
            f"evaluate: {_count_text(n_runs)} runs of {n} aircraft and {s} storms need about "
            f"{_size(plan.memory_bytes)} of memory by the estimate ({_size(flying)} for "
            f"{at_once} of {_count_text(chunk, 'run')} at {_size(per_run)} a run, "
            f"{_size(kept)} for the {kept_bytes(n)} bytes a run the result keeps), more than "
            f"the {_size(avail)} available on this machine; {fix}"
        )
    return plan


def _is_factory(policy: Any) -> bool:
    """A policy factory is a callable (not a module) whose first parameter is named ``env``."""
    if isinstance(policy, torch.nn.Module) or not callable(policy):
        return False
    try:
        params = list(inspect.signature(policy).parameters)
    except (TypeError, ValueError):
        return False
    return bool(params) and params[0] == "env"


def _check_positive_int(name: str, v: Any, allow_none: bool = False) -> None:
    if v is None and allow_none:
        return
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ValueError(
            f"evaluate {name}={v!r} is invalid: expected an integer >= 1"
            + (" or None" if allow_none else "")
        )


def evaluate(
    policy: Any,
    *,
    scenario: Any = None,
    preset: str | None = None,
    config: AirspaceConfig | Mapping | None = None,
    n_runs: int = 100,
    seed: int = 0,
    sigma: float | None = None,
    max_batch: int | None = None,
    method: str | None = None,
    record_runs: tuple[int, ...] = (0,),
    device: str | torch.device = "cpu",
    env: StormAirspaceEnv | None = None,
    workers: int = 1,
    progress: bool = False,
    check_memory: bool = True,
) -> EvaluationResult:
    """Score a policy over ``n_runs`` scenarios with the paper's per-aircraft protocol.

    Args:
        policy: anything that maps a TensorDict of the env to one with
            ``("agents", "action")``: a TensorDictModule, a TensorDictSequential with a
            filter on it, a planner. Or a factory ``policy(env)`` (a callable whose first
            parameter is named ``env``), called once per chunk with the env it will drive.
        scenario: replay this scenario in every run (path, file-format dict or Scenario);
            with ``sigma = 0`` all runs are then identical.
        preset: a scenario family of ``storm_airspace.PRESETS`` (``"paper-n8"``, ...).
        config: an AirspaceConfig or a dict of its fields (applied on top of ``preset``).
        n_runs: scenarios (runs).
        seed: fixes the scenarios (the same for every method) and the position noise.
        sigma: position noise (overrides the config's).
        max_batch: the chunk size, at most this many runs side by side (None:
            :func:`default_max_batch`, module docstring "Size"; each worker gets a chunk).
        method: name stored in the result (default: the policy's class name).
        record_runs: runs whose trajectories are stored in ``result.extra["trajectories"]``
            (for the report's trajectory plots); ``()`` for none.
        device: torch device of the env's tensors.
        env: fly the scenarios of this env instead, as its own random stream draws them on
            its next reset (its ``num_envs`` runs; ``n_runs``, ``seed``, ``sigma``,
            ``max_batch`` and ``device`` are not used, ``scenario``, ``preset`` and
            ``config`` must be None). Training's periodic evaluation uses it.
        workers: fly the chunks in this many processes (CPU only; not with ``env``), with
            the result of ``workers=1`` but for ``timing`` (module docstring, "Workers":
            ``spawn`` pickles the policy, and a policy object must not carry state from one
            chunk to the next).
        progress: show a progress bar of the runs done on stderr (tqdm).
        check_memory: refuse, before any run, an evaluation whose estimated memory exceeds
            what the machine has available (:func:`plan_evaluation`); False flies it anyway.

    Seeding across chunk sizes and workers, and memory: the module docstring.

    Returns:
        The :class:`EvaluationResult`.

    Raises:
        ValueError: a bad argument, or (one line, before any run) an evaluation whose
            estimated memory exceeds what is available.

    Example:
        >>> from torchrl_maf.planners import StraightLinePolicy
        >>> res = evaluate(lambda env: StraightLinePolicy(config=env.config),
        ...                preset="paper-n4", n_runs=4, seed=0)
        >>> sum(res.counts.values()) == 4 * 4
        True
    """
    sc, cfg, n_runs = _setting(
        policy, scenario=scenario, preset=preset, config=config, n_runs=n_runs, seed=seed,
        sigma=sigma, max_batch=max_batch, device=device, env=env, workers=workers,
    )  # fmt: skip
    # before anything is built: a request the machine cannot hold is one line, not a crash
    plan = _plan(cfg, n_runs, max_batch, workers, check_memory=check_memory, env=env is not None)
    record = sorted({int(r) for r in record_runs if 0 <= int(r) < n_runs})
    name = method or _method_name(policy)
    bar = _progress_bar(progress, n_runs, name)
    tic = time.perf_counter()
    with contextlib.closing(bar):
        tally = _fly_runs(policy, plan, sc, env, device, seed, record, name, bar)
    wall = time.perf_counter() - tic
    return _result(tally, plan, method=name, preset=preset, sc=sc, seed=seed, wall=wall)


def _fly_runs(policy, plan: EvaluationPlan, sc, env, device, seed, record, name, bar) -> _Tally:
    """The tally of every run of ``plan``, merged in chunk order: the env's own runs (with
    ``env``), else the chunks flown here one after the other, or in a pool of processes."""
    factory = _is_factory(policy)
    tally = _Tally(plan.config)
    if env is not None:
        td = env.reset()
        tally.add(_fly_chunk(policy, factory, env, td, 0, record, plan.config, bar.at(0)))
    elif plan.workers == 1:
        _fly_here(tally, policy, factory, plan, sc, device, seed, record, bar)
    else:
        _fly_pooled(tally, policy, factory, plan, sc, seed, record, name, bar)
    return tally


def _fly_here(
    tally: _Tally, policy, factory: bool, plan: EvaluationPlan, sc, device, seed, record, bar
) -> None:
    """Fly the chunks of ``plan`` one after the other in this process into ``tally``."""
    cfg, chunk, n_runs = plan.config, plan.chunk, plan.n_runs
    scen_rng = np.random.default_rng(int(seed))
    with _garbage_collector(plan) as collect:
        for start in range(0, n_runs, chunk):
            b = min(chunk, n_runs - start)
            e, td = _chunk_env(cfg, sc, device, b, scen_rng, seed, start)
            c = _fly_chunk(policy, factory, e, td, start, record, cfg, bar.at(start))
            tally.add(c)
            del e, td, c  # before the next chunk's env: one chunk in memory at a time
            collect()


def _fly_pooled(
    tally: _Tally, policy, factory: bool, plan: EvaluationPlan, sc, seed, record, name, bar
) -> None:
    """Fly the chunks of ``plan`` in a pool of ``plan.workers`` processes into ``tally``."""
    chunk, n_runs = plan.chunk, plan.n_runs
    label = repr(name) if name != "policy" else repr(policy)
    scen_rng = np.random.default_rng(int(seed))
    pool = _fly_in_pool(
        policy, label, factory, plan.config, sc, seed, n_runs, chunk, range(0, n_runs, chunk),
        record, plan.workers, scen_rng, _start_method(),
    )  # fmt: skip
    with _garbage_collector(plan) as collect:  # this process builds envs too
        for start, c in pool:
            tally.add(c)
            bar.reach(start + min(chunk, n_runs - start))
            collect()


def _result(
    tally: _Tally, plan: EvaluationPlan, *, method: str, preset, sc, seed, wall: float
) -> EvaluationResult:
    """The :class:`EvaluationResult` of an evaluation's tally, with its setting and timing."""
    return tally.result(
        method=method,
        preset=preset,
        scenario=None if sc is None else sc.to_dict(),
        seed=int(seed),
        n_runs=plan.n_runs,
        wall=wall,
        workers=plan.workers,
        torch_threads=1 if plan.workers > 1 else torch.get_num_threads(),
    )


def _setting(
    policy: Any,
    *,
    scenario: Any,
    preset: str | None,
    config: AirspaceConfig | Mapping | None,
    n_runs: int,
    seed: int,
    sigma: float | None,
    max_batch: int | None,
    device: str | torch.device,
    env: StormAirspaceEnv | None,
    workers: int,
) -> tuple[Any, AirspaceConfig, int]:
    """Check the arguments of :func:`evaluate` (a bad one raises ValueError, one line) and
    resolve what it flies: ``(scenario or None, config, n_runs)``, the env's own with ``env``."""
    _check_positive_int("n_runs", n_runs)
    _check_positive_int("max_batch", max_batch, allow_none=True)
    _check_positive_int("workers", workers)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"evaluate seed={seed!r} is invalid: expected an integer >= 0")
    if sigma is not None and not (
        isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma >= 0
    ):
        raise ValueError(f"evaluate sigma={sigma!r} is invalid: expected a number >= 0 or None")
    if not (isinstance(policy, torch.nn.Module) or callable(policy)):
        raise ValueError(
            f"evaluate policy={policy!r} is invalid: expected a TensorDictModule, "
            "a callable on a TensorDict, or a factory policy(env)"
        )
    if env is not None:
        if not isinstance(env, StormAirspaceEnv):
            raise ValueError(f"evaluate env={env!r} is invalid: expected a StormAirspaceEnv")
        given = {"scenario": scenario, "preset": preset, "config": config}
        clash = [k for k, v in given.items() if v is not None]
        if clash:
            raise ValueError(f"evaluate: env= flies the env's own scenarios; drop {clash}")
        if workers > 1:
            raise ValueError(
                f"evaluate workers={workers}: env= flies one env in this process; "
                "drop env or use workers=1"
            )
        sc, cfg, n_runs = None, env.config, env.num_envs
    else:
        sc = as_scenario(scenario)
        overrides = {} if sigma is None else {"sigma": float(sigma)}
        cfg = make_config(config, preset=preset, **overrides)
        if sc is not None:
            cfg = sc.config(cfg)
    if workers > 1 and torch.device(device).type != "cpu":
        raise ValueError(
            f"evaluate workers={workers} with device={str(device)!r}: worker processes fly "
            "on the CPU only; use device='cpu' or workers=1"
        )
    return sc, cfg, n_runs


@contextlib.contextmanager
def _garbage_collector(plan: EvaluationPlan) -> Iterator[Callable[[], None]]:
    """A callback to call after each chunk: it frees the garbage the chunk left.

    The env of a chunk sits in reference cycles (TorchRL's specs and bound methods), so
    part of it is freed only by a full collection, which the interpreter runs rarely among
    the ~450,000 long-lived objects torch brings (about 170 ms each): without one, the RSS
    of 30 chunks of 1000 runs of paper-n8 grew by 2.5 MB a chunk. With several chunks the
    objects alive at the start are frozen (``gc.freeze``) for the evaluation, so that each
    collection looks only at what the chunks made (0.1 ms). Where something else has frozen
    objects already (``unfreeze`` would thaw them too), a full collection runs instead once
    the chunks flown since the last one reach :data:`DEFAULT_CHUNK_BYTES` by the estimate.
    """
    if plan.chunks == 1:
        yield lambda: None
        return
    if gc.get_freeze_count() == 0:
        gc.freeze()
        try:
            yield gc.collect
        finally:
            gc.unfreeze()
        return
    flown = [0]

    def collect() -> None:
        flown[0] += plan.chunk * plan.run_bytes
        if flown[0] >= DEFAULT_CHUNK_BYTES:
            flown[0] = 0
            gc.collect()

    yield collect


class _Bar:
    """A tqdm bar of the runs done (or nothing): ``at(start)`` is the callback of the chunk
    from run ``start``, called with the runs of that chunk done so far."""

    def __init__(self, bar: Any = None) -> None:
        self._bar = bar

    def at(self, start: int) -> Callable[[int], None] | None:
        if self._bar is None:
            return None
        return lambda k: self.reach(start + k)

    def reach(self, n: int) -> None:
        """Show ``n`` runs done (chunks are merged in order, so ``n`` only grows)."""
        if self._bar is not None and n > self._bar.n:
            self._bar.update(n - self._bar.n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def _progress_bar(progress: bool, n_runs: int, name: str) -> _Bar:
    if not progress:
        return _Bar()
    from tqdm import tqdm

    bar = tqdm(total=n_runs, desc=str(name), unit="run", file=sys.stderr, mininterval=0.5)
    return _Bar(bar)


# read here and handed to the pool (.pool), so that setting it on this module takes effect
#: start method of the worker pool; None: ``fork`` where the platform has it, else ``spawn``
_START_METHOD: str | None = None


def _start_method() -> str:
    if _START_METHOD is not None:
        return _START_METHOD
    return "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"


def _method_name(policy: Any) -> str:
    """The default method label: a factory's or function's name, else the class name.

    Anonymous callables (lambdas, partials) get ``"policy"``, as ``<lambda>`` in a table says
    nothing; pass ``method=`` to name them.
    """
    if _is_factory(policy) or inspect.isfunction(policy) or inspect.ismethod(policy):
        name = getattr(policy, "__name__", None)
    elif isinstance(policy, torch.nn.Module) or not callable(policy):
        name = type(policy).__name__
    else:
        name = getattr(policy, "__name__", None) or type(policy).__name__
    if not name or name.startswith("<") or name == "partial":
        return "policy"
    return name
