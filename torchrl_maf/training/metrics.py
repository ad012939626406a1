"""Episode statistics from collected batches, and a deterministic evaluation rollout.

Outcome counting follows the paper: each aircraft ends in exactly one outcome, and the rates
are fractions of finished aircraft (docs/training.md).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from storm_airspace import METRICS, Metric
from tensordict import TensorDictBase

from torchrl_maf import keys
from torchrl_maf.evaluation import evaluate
from torchrl_maf.evaluation.protocol import fly

__all__ = ["EpisodeTracker", "final_evaluation", "rollout_rates"]

#: the rates of the training log and of the rates dicts here (``storm_airspace.METRICS``
#: marked ``logged``): goal reach, aircraft LOS, storm LOS and LOS (the cost measure J_c)
RATES: tuple[Metric, ...] = tuple(m for m in METRICS if m.logged)


def _rates(outcomes: np.ndarray) -> dict[str, float]:
    if outcomes.size == 0:
        return {m.key: math.nan for m in RATES}
    return {m.key: m.rate(outcomes) for m in RATES}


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
        reward = nxt.get(keys.REWARD).squeeze(-1)  # [E, T, N]
        n_agents = reward.shape[-1]
        a_done0 = batch.get(keys.AGENT_DONE).squeeze(-1)
        a_done1 = nxt.get(keys.AGENT_DONE).squeeze(-1)
        finished = a_done1 & ~a_done0
        outcomes = nxt.get(keys.OUTCOME).squeeze(-1)[finished].cpu().numpy()
        active = batch.get(keys.ACTIVE).squeeze(-1)
        cost = nxt.get(keys.COST).squeeze(-1)
        step_r = reward.sum(-1).cpu() / n_agents  # [E, T] (the running returns: on the CPU)
        done = nxt.get(keys.DONE).squeeze(-1).cpu()  # [E, T]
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
    decides the scenarios) and stepped until every aircraft has an outcome: the evaluation
    protocol (:func:`torchrl_maf.evaluation.evaluate` with ``env=``) on the env's own
    scenarios. ``max_steps`` stops earlier (aircraft still flying then count in the
    denominator of the rates, as no outcome).
    """
    if max_steps is not None and max_steps < env.config.episode_steps:
        # a cut-short flight has aircraft without an outcome: not the protocol's partition
        flight = fly(policy, env, max_steps=max_steps)
        out = _rates(env.outcomes().reshape(-1))
        out["episode_reward"] = float(flight.returns.mean())
        return out
    res = evaluate(policy, env=env, record_runs=(), method="rollout_rates")
    n = res.n_aircraft_runs
    out = _rates_from_counts(res.counts, n)
    out["episode_reward"] = res.reward["mean"]
    return out


def _rates_from_counts(counts: dict[str, int], n: int) -> dict[str, float]:
    # the floats of _rates exactly: a count over n, and LOS as the sum of the two rates
    return {m.key: m.rate_from_counts(counts, n) for m in RATES}


def final_evaluation(
    policy, *, config, n_runs: int, seed: int, method: str, out_dir=None, device="cpu"
):
    """The paper's protocol (torchrl_maf.evaluation.evaluate) on ``n_runs`` fixed scenarios.

    Returns ``(rates, result)``: the rates dict of :func:`rollout_rates` form and the
    :class:`~torchrl_maf.evaluation.EvaluationResult` (also written to ``out_dir/eval.json``).
    """
    import json
    from pathlib import Path

    res = evaluate(
        policy, config=config, n_runs=n_runs, seed=seed, method=method, record_runs=(),
        device=device,
    )  # fmt: skip
    rates = {m.key: res.rates[m.result_key]["rate"] for m in RATES}
    if out_dir is not None:
        Path(out_dir, "eval.json").write_text(json.dumps(res.to_dict(), indent=1))
    return rates, res


def batch_outcomes(batch: TensorDictBase) -> dict[str, float]:
    """Mean reward and the outcome rates of the aircraft that finished within ``batch``.

    An aircraft finished in a transition when its ``("agents","done")`` flips to True; rates
    are NaN when none did. Used by the library-baseline recipes' progress lines.
    """
    nxt = batch["next"]
    fin = nxt[keys.AGENT_DONE] & ~batch[keys.AGENT_DONE]
    oc = nxt[keys.OUTCOME][fin]
    nan = float("nan")
    out = {"reward": float(nxt[keys.REWARD].mean()), "finished": int(fin.sum())}
    for m in _BATCH_RATES:
        out[m.key] = float(m.hits(oc).float().mean()) if oc.numel() else nan
    return out


#: the rates of :func:`batch_outcomes` (fractions of the finished aircraft, in float32)
_BATCH_RATES = tuple(Metric.from_key(k) for k in ("reached", "los"))
