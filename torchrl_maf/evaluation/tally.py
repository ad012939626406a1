"""The tally: what an evaluation keeps of its chunks, merged in chunk order, and the
:class:`~.result.EvaluationResult` built from it at the end."""

from __future__ import annotations

import platform

import numpy as np
import torch
from storm_airspace import METRICS, AirspaceConfig

import torchrl_maf

from .result import EPISODE_KEYS, OUTCOME_KEYS, EvaluationResult
from .stats import episode_outcomes, wilson_interval

__all__: list[str] = []


class _Tally:
    """What the result keeps of the chunks, merged in chunk order as they come.

    Counts and per-episode counts are summed. The distance ratios, heading changes and
    returns are kept (compactly) and concatenated at the end rather than summed by chunk:
    their means and SDs are then numpy's over the whole array, the numbers of one batch.
    Each run's outcome string is made as its chunk arrives; runs with the same outcomes
    share one string object (1107 of 2000 runs of straight on paper-n8 did), so such a run
    costs a list slot.
    """

    #: most distinct outcome strings remembered for sharing (a bound on the cache alone)
    _CACHE = 1 << 16

    def __init__(self, cfg: AirspaceConfig) -> None:
        self.cfg = cfg
        self.counts = dict.fromkeys(OUTCOME_KEYS, 0)
        self.episodes = dict.fromkeys(EPISODE_KEYS, 0)
        self.outcomes: list[str] = []
        self._strings: dict[bytes, str] = {}
        self.ratios: list[np.ndarray] = []
        self.headings: list[np.ndarray] = []
        self.returns: list[np.ndarray] = []
        self.decision_ms: list[np.ndarray] = []
        self.steps = 0
        self.stats: dict | None = None
        self.trajectories: dict[str, dict] = {}

    def add(self, c: dict) -> None:
        o = c["outcome"]
        codes, n = np.unique(o, return_counts=True)
        by_code = dict(zip(codes.tolist(), n.tolist(), strict=True))
        for k, code in OUTCOME_KEYS.items():
            self.counts[k] += by_code.get(code, 0)
        for k, v in episode_outcomes(o).items():
            self.episodes[k] += v
        self._add_strings(o)
        self.ratios.append(c["ratio"])
        self.headings.append(c["heading_changes"])
        self.returns.append(c["returns"])
        self.decision_ms.append(c["decision_ms"])
        self.steps = max(self.steps, int(c["steps"]))
        self.trajectories.update(c["trajectories"])
        if c["stats"] is not None:
            self.stats = _merge_stats(self.stats, c["stats"])

    def _add_strings(self, o: np.ndarray) -> None:
        # the digit string of a row, as outcome_strings writes it: codes are 0 to 5
        if o.shape[1] == 0:
            self.outcomes += [""] * o.shape[0]
            return
        rows = np.ascontiguousarray(o.astype(np.uint8) + ord("0")).view(f"S{o.shape[1]}")
        uniq, inverse = np.unique(rows.reshape(-1), return_inverse=True)
        if len(self._strings) > self._CACHE:
            self._strings.clear()
        objs = []
        for u in uniq.tolist():
            got = self._strings.get(u)
            if got is None:
                got = self._strings[u] = u.decode("ascii")
            objs.append(got)
        self.outcomes += [objs[i] for i in inverse.reshape(-1).tolist()]

    def result(
        self, *, method, preset, scenario, seed, n_runs, wall, workers, torch_threads
    ) -> EvaluationResult:
        cfg = self.cfg
        n = n_runs * cfg.n_aircraft
        counts = dict(self.counts)
        # one rate per metric of the table, in its order: the outcome partition, then the
        # metrics of several outcomes (their counts summed: total_los)
        rates = {}
        for m in METRICS:
            c = m.count(counts)
            lo, hi = wilson_interval(c, n)
            rates[m.result_key] = {"rate": c / n, "ci_low": lo, "ci_high": hi}
        episode_rates = {}
        for k, c in self.episodes.items():
            lo, hi = wilson_interval(c, n_runs)
            episode_rates[k] = {"rate": c / n_runs, "ci_low": lo, "ci_high": hi}
        # one at a time, each part list freed once joined: the float64 copies stay small
        hc = np.concatenate(self.headings).astype(np.float64)
        self.headings = []
        headings = {"mean": float(hc.mean()), "sd": float(hc.std(ddof=1)) if n > 1 else 0.0}
        del hc
        ratio = np.concatenate(self.ratios)
        self.ratios = []
        distance = {
            "mean": float(ratio.mean()) if ratio.size else float("nan"),
            "sd": float(ratio.std(ddof=1)) if ratio.size > 1 else 0.0,
            "n": int(ratio.size),
        }
        del ratio
        ret = torch.from_numpy(np.concatenate(self.returns))
        self.returns = []
        reward = {"mean": float(ret.mean()), "sd": float(ret.std()) if ret.numel() > 1 else 0.0}
        decision_ms = np.concatenate(self.decision_ms)
        timing = {
            "decision_ms_mean": float(decision_ms.mean()) if decision_ms.size else 0.0,
            "decision_ms_p95": float(np.percentile(decision_ms, 95)) if decision_ms.size else 0.0,
            "wall_s": float(wall),
            "machine": platform.machine(),
            "torch_threads": torch_threads,
            "workers": int(workers),
        }
        if self.stats is not None:
            timing["policy"] = self.stats
        return EvaluationResult(
            method=method,
            preset=preset,
            scenario=scenario,
            config=cfg.to_dict(),
            seed=seed,
            n_runs=n_runs,
            n_aircraft=cfg.n_aircraft,
            sigma=float(cfg.sigma),
            steps=int(self.steps),
            counts=counts,
            rates=rates,
            episode_counts=dict(self.episodes),
            episode_rates=episode_rates,
            distance_ratio=distance,
            heading_changes=headings,
            reward=reward,
            timing=timing,
            version=torchrl_maf.__version__,
            extra=({"trajectories": self.trajectories} if self.trajectories else {})
            | {"outcomes": self.outcomes},
        )


def _merge_stats(old: dict | None, new: dict) -> dict:
    if old is None:
        return dict(new)
    # chunks: counts add up, means are weighted by the plan counts, maxima take the max
    out = dict(new)
    n0, n1 = old.get("plans", 0), new.get("plans", 0)
    for k, v in new.items():
        if k not in old or not isinstance(v, (int, float)):
            continue
        if k.endswith("_mean") and n0 + n1:
            out[k] = (old[k] * n0 + v * n1) / (n0 + n1)
        elif k.endswith(("_max", "_p95")):
            out[k] = max(old[k], v)
        elif isinstance(v, int) and k not in ("n_samples",):
            out[k] = old[k] + v
    if isinstance(new.get("plans_by_reason"), dict):
        out["plans_by_reason"] = {
            k: old.get("plans_by_reason", {}).get(k, 0) + v
            for k, v in new["plans_by_reason"].items()
        }
    return out
