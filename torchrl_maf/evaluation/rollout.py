"""The rollout: :func:`fly`, the one loop that steps a policy through an env, and the
flight of one chunk of runs of an evaluation (its env, its compact outcome data).

Training's periodic evaluation and the demonstrations fly through :func:`fly` too.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from storm_airspace import AirspaceConfig, Outcome
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.envs.utils import step_mdp

from torchrl_maf import keys
from torchrl_maf.envs import StormAirspaceEnv

from .stats import distance_ratios

__all__ = ["Flight", "fly"]


@dataclass
class Flight:
    """What :func:`fly` saw: steps taken and the return of each run ([E], float32: the
    per-step reward averaged over the run's aircraft, summed over the steps)."""

    steps: int
    returns: torch.Tensor


def fly(
    policy: Any,
    env: StormAirspaceEnv,
    td: TensorDictBase | None = None,
    *,
    max_steps: int | None = None,
    recorders: list | tuple = (),
    decision_ms: list[float] | None = None,
    progress: Callable[[int], None] | None = None,
) -> Flight:
    """The one rollout loop: step every scenario of ``env`` with ``policy`` until every
    aircraft has an outcome (or ``max_steps``), deterministically and without gradients.

    No reset in between, so a finished scenario waits for the others (TorchRL's
    ``env.rollout`` would reset it). ``td`` is the reset TensorDict (``env.reset()`` if
    None); each recorder (``env.recorder(i)``) is called after the reset and every step;
    ``decision_ms`` collects the policy's time per deciding aircraft of each step;
    ``progress`` is called after the reset and every step with the number of scenarios done.

    Example:
        >>> from torchrl_maf.envs import StormAirspaceEnv
        >>> from torchrl_maf.planners import StraightLinePolicy
        >>> env = StormAirspaceEnv(num_envs=2, n_aircraft=3, seed=0)
        >>> flight = fly(StraightLinePolicy(config=env.config), env)
        >>> env.all_done, flight.returns.shape
        (True, torch.Size([2]))
    """
    if td is None:
        td = env.reset()
    cap = env.config.episode_steps + 1 if max_steps is None else max_steps
    ret = torch.zeros(env.num_envs)
    steps = 0
    with torch.no_grad(), set_interaction_type(InteractionType.DETERMINISTIC):
        while True:
            for rec in recorders:
                rec()
            done = td[keys.DONE]
            if progress is not None:
                progress(int(done.reshape(env.num_envs, -1).all(-1).sum()))
            if bool(done.all()) or steps >= cap:
                break
            n_dec = int(td[keys.ACTIVE].sum())
            t0 = time.perf_counter()
            out = policy(td)
            dt = time.perf_counter() - t0
            if isinstance(out, TensorDictBase):
                td = out
            if n_dec and decision_ms is not None:
                decision_ms.append(1e3 * dt / n_dec)
            td = env.step(td)
            ret += td.get(("next", *keys.REWARD)).squeeze(-1).mean(-1).cpu()
            td = step_mdp(td)
            steps += 1
    if max_steps is None and not env.all_done:  # pragma: no cover - the sim caps episodes
        raise RuntimeError("evaluation did not terminate within the step cap")
    return Flight(steps=steps, returns=ret)


def _chunk_env(cfg, sc, device, b: int, scen_rng: np.random.Generator, seed, start: int):
    """The env of the ``b`` runs from ``start``: its scenarios drawn from ``scen_rng`` (the one
    stream of the seed, advanced past them), its noise from the stream ``(seed, start)``."""
    e = StormAirspaceEnv(cfg, num_envs=b, scenario=sc, device=device)
    e.rng = scen_rng
    td = e.reset()
    e.rng = np.random.default_rng([int(seed), start])
    return e, td


def _small_counts(a: np.ndarray) -> np.ndarray:
    """Non-negative integer counts in the smallest unsigned dtype that holds them (the
    heading changes of an aircraft fit a byte or two; float64 copies give the same means)."""
    a = np.asarray(a).reshape(-1)
    if a.size == 0 or a.min() < 0:
        return a
    top = int(a.max())
    for dt in (np.uint8, np.uint16, np.uint32):
        if top <= np.iinfo(dt).max:
            return a.astype(dt)
    return a


def _fly_chunk(
    policy,
    factory: bool,
    e: StormAirspaceEnv,
    td,
    start: int,
    record,
    cfg: AirspaceConfig,
    progress: Callable[[int], None] | None = None,
) -> dict:
    """Fly one chunk (runs ``start`` .. ``start + e.num_envs - 1``); a picklable dict back of
    what the result keeps, compact: outcome codes (int8), distance ratios of the reached
    aircraft, heading changes (:func:`_small_counts`), returns (float32)."""
    pol = policy(e) if factory else policy
    if hasattr(pol, "reset_stats"):
        pol.reset_stats()
    b = e.num_envs
    recorders = {r: e.recorder(r - start) for r in record if start <= r < start + b}
    decision_ms: list[float] = []
    flight = fly(
        pol,
        e,
        td,
        recorders=list(recorders.values()),
        decision_ms=decision_ms,
        progress=progress,
    )
    m = e.metrics()
    outcome = np.asarray(m["outcome"])
    if (outcome == Outcome.FLYING).any():  # pragma: no cover - the step cap ends every aircraft
        raise RuntimeError("some aircraft have no outcome at the end of the evaluation")
    return {
        "outcome": outcome.reshape(b, -1).astype(np.int8),  # codes 0 to 5
        "ratio": distance_ratios(m, cfg),
        "heading_changes": _small_counts(m["heading_changes"]),
        "returns": flight.returns.numpy(),  # numpy: tensors would travel by shared memory
        "steps": flight.steps,
        "decision_ms": np.asarray(decision_ms, dtype=np.float64),
        "trajectories": {str(r): rec.recording.to_dict() for r, rec in recorders.items()},
        "stats": pol.evaluation_stats() if hasattr(pol, "evaluation_stats") else None,
    }
