"""Episode statistics from collected batches, and a deterministic evaluation rollout.

Outcome counting follows the paper: each aircraft ends in exactly one outcome, and the rates
are fractions of finished aircraft (docs/training.md).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from storm_airspace import LEFT, TIMEOUT
from tensordict import TensorDictBase
from torchrl.envs.utils import step_mdp

__all__ = ["EpisodeTracker", "rollout_rates"]

GROUP = "agents"
REACHED, AIRCRAFT_LOS, STORM_LOS = 1, 2, 3


def _rates(outcomes: np.ndarray) -> dict[str, float]:
    n = outcomes.size
    if n == 0:
        return {
            "reached": math.nan,
            "aircraft_los": math.nan,
            "storm_los": math.nan,
            "los": math.nan,
        }
    ac = float((outcomes == AIRCRAFT_LOS).mean())
    st = float((outcomes == STORM_LOS).mean())
    return {
        "reached": float((outcomes == REACHED).mean()),
        "aircraft_los": ac,
        "storm_los": st,
        "los": ac + st,
    }


class EpisodeTracker:
    """Accumulates per-scenario returns across collector batches of shape [E, T].

    ``update(batch)`` returns the statistics of what finished in the batch: aircraft outcome
    rates (the cost measure J_c of the Lagrange multiplier is ``los``, the per-aircraft LOS
    rate), mean episode reward per aircraft, the per-step cost rate of active aircraft and the
    number of finished scenarios. Returns running across batches are kept per scenario slot.

    Args:
        num_envs: E, the collector's batch of scenarios.
    """

    def __init__(self, num_envs: int) -> None:
        self.ret = torch.zeros(num_envs)
        self.episodes = 0

    def reset(self) -> None:
        """Forget partial returns (the collector reset every scenario)."""
        self.ret.zero_()

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        nxt = batch.get("next")
        reward = nxt.get((GROUP, "reward")).squeeze(-1)  # [E, T, N]
        n_agents = reward.shape[-1]
        a_done0 = batch.get((GROUP, "done")).squeeze(-1)
        a_done1 = nxt.get((GROUP, "done")).squeeze(-1)
        finished = a_done1 & ~a_done0
        outcomes = nxt.get((GROUP, "outcome")).squeeze(-1)[finished].numpy()
        active = batch.get((GROUP, "active")).squeeze(-1)
        cost = nxt.get((GROUP, "cost")).squeeze(-1)
        step_r = reward.sum(-1) / n_agents  # [E, T]
        done = nxt.get("done").squeeze(-1)  # [E, T]
        returns = []
        for t in range(step_r.shape[1]):
            self.ret += step_r[:, t]
            d = done[:, t]
            if d.any():
                returns.extend(self.ret[d].tolist())
                self.ret[d] = 0.0
        self.episodes += len(returns)
        out = _rates(outcomes)
        out["episode_reward"] = float(np.mean(returns)) if returns else math.nan
        out["episodes_done"] = len(returns)
        out["aircraft_done"] = int(outcomes.size)
        n_act = active.sum().item()
        out["cost_rate"] = float((cost * active).sum().item() / n_act) if n_act else math.nan
        return out


@torch.no_grad()
def rollout_rates(policy, env, *, max_steps: int | None = None) -> dict[str, float]:
    """Fly every scenario of ``env`` once with ``policy`` and return the outcome rates.

    ``env`` is a :class:`~torchrl_maf.envs.StormAirspaceEnv`; it is reset first (its seed
    decides the scenarios) and stepped until every aircraft has an outcome.
    """
    td = env.reset()
    steps = max_steps or env.config.episode_steps
    ret = torch.zeros(env.num_envs)
    for _ in range(steps):
        td = policy(td)
        td = env.step(td)
        ret += td.get(("next", GROUP, "reward")).squeeze(-1).mean(-1)
        td = step_mdp(td)
        if bool(env.sim.done.all()):
            break
    out = _rates(env.sim.outcome.reshape(-1))
    out["episode_reward"] = float(ret.mean())
    return out


def final_evaluation(policy, *, config, n_runs: int, seed: int, method: str, out_dir=None):
    """The paper's protocol (torchrl_maf.evaluation.evaluate) on ``n_runs`` fixed scenarios.

    Returns ``(rates, result)``: the rates dict of :func:`rollout_rates` form and the
    :class:`~torchrl_maf.evaluation.EvaluationResult` (also written to ``out_dir/eval.json``).
    """
    import json
    from pathlib import Path

    from torchrl_maf.evaluation import evaluate

    res = evaluate(policy, config=config, n_runs=n_runs, seed=seed, method=method, record_runs=())
    r = res.rates
    rates = {
        "reached": r["reached"]["rate"],
        "aircraft_los": r["aircraft_los"]["rate"],
        "storm_los": r["storm_los"]["rate"],
        "los": r["total_los"]["rate"],
    }
    if out_dir is not None:
        Path(out_dir, "eval.json").write_text(json.dumps(res.to_dict(), indent=1))
    return rates, res


def penalise_leaving(batch: TensorDictBase, penalty: float) -> TensorDictBase:
    """Subtract ``penalty`` from the reward of the step in which an aircraft left the airspace.

    The Eq. 12 reward has no term for leaving the box, so ending the flight there stops the
    per-step costs: a learner discovers that flying out early beats a long detour. The penalty
    (the recipe's ``leave_penalty``, default the LOS weight 10) closes that exit. Applied to
    the replayed data only; logged rewards stay the environment's.
    """
    return _penalise_outcome(batch, LEFT, penalty, terminal=False)


def penalise_timeout(batch: TensorDictBase, penalty: float) -> TensorDictBase:
    """Make the step cap a terminal failure for the learner: subtract ``penalty`` and stop
    the bootstrap at the step in which a flying aircraft timed out.

    The environment flags a timeout as truncated (``("agents","truncated")``), the usual
    time-limit convention, so the critics bootstrap through it as if the flight went on.
    But the 150-step cap is part of the task (an aircraft not at its exit by then has
    failed) and the observation carries the time, so the learner may as well be told: with
    the bootstrap it never sees that a long detour ends in nothing. The recipe's
    ``timeout_penalty`` (0: off, the environment's convention) sets it. Applied to the
    replayed data only; logged rewards and the environment's flags stay as they are.
    """
    return _penalise_outcome(batch, TIMEOUT, penalty, terminal=True)


def _penalise_outcome(batch, outcome: int, penalty: float, *, terminal: bool):
    """Subtract ``penalty`` from the replayed reward of the step in which a flying aircraft
    ended with ``outcome``; with ``terminal`` also stop the bootstrap there."""
    if penalty == 0:
        return batch
    nxt = batch.get("next")
    hit = (nxt.get((GROUP, "outcome")) == outcome) & ~batch.get((GROUP, "done"))
    reward = nxt.get((GROUP, "reward"))
    nxt.set((GROUP, "reward"), reward - penalty * hit.to(reward.dtype))
    if terminal:
        term = nxt.get((GROUP, "terminated"))
        nxt.set((GROUP, "terminated"), term | hit.reshape(term.shape))
    return batch


def batch_outcomes(batch: TensorDictBase) -> dict[str, float]:
    """Mean reward and the outcome rates of the aircraft that finished within ``batch``.

    An aircraft finished in a transition when its ``("agents","done")`` flips to True; rates
    are NaN when none did. Used by the library-baseline recipes' progress lines.
    """
    nxt = batch["next"]
    fin = nxt["agents", "done"] & ~batch["agents", "done"]
    oc = nxt["agents", "outcome"][fin]
    nan = float("nan")
    return {
        "reward": float(nxt["agents", "reward"].mean()),
        "finished": int(fin.sum()),
        "reached": float((oc == 1).float().mean()) if oc.numel() else nan,
        "los": float(((oc == 2) | (oc == 3)).float().mean()) if oc.numel() else nan,
    }
