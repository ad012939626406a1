"""Paired comparisons of two methods flown on the same runs, with a bootstrap over runs.

Two results of the same setting (preset or config, seed, run count) flew the same scenarios,
so their difference is best judged run by run: each run gives the difference of the two
methods' rates over its aircraft, and resampling runs (not aircraft: the aircraft of one run
share its storms and traffic) gives the interval. Both results must carry their per-run
outcomes (``result.extra["outcomes"]``, written by :func:`~.protocol.evaluate`).
"""

from __future__ import annotations

import numpy as np
from storm_airspace import METRICS

from .protocol import EvaluationResult

__all__ = ["per_run_rates", "paired_difference"]


def per_run_rates(result: EvaluationResult, key: str = "reached") -> np.ndarray:
    """The fraction of each run's aircraft with outcome ``key`` (``"total_los"``: either
    LOS), ``[n_runs]``. ``key`` is a result rate key, a ``result_key`` of
    ``storm_airspace.METRICS``.

    Raises:
        ValueError: the result has no per-run outcomes, or ``key`` is unknown.
    """
    runs = result.extra.get("outcomes")
    if not runs:
        raise ValueError(
            f"result of {result.method!r} has no per-run outcomes (extra['outcomes']): "
            "evaluate it again with this version"
        )
    o = np.array([[int(c) for c in r] for r in runs])
    metric = next((m for m in METRICS if m.result_key == key), None)
    if metric is None:
        raise ValueError(f"unknown key {key!r}; allowed: {sorted(m.result_key for m in METRICS)}")
    return metric.hits(o).mean(-1)


def paired_difference(
    a: EvaluationResult,
    b: EvaluationResult,
    key: str = "reached",
    *,
    n_boot: int = 10_000,
    seed: int = 0,
    level: float = 0.95,
) -> dict[str, float]:
    """``a``'s rate minus ``b``'s, per aircraft-run, with a paired bootstrap interval.

    Returns:
        ``{"diff", "ci_low", "ci_high", "n_runs"}`` (rates as fractions).

    Raises:
        ValueError: the two results did not fly the same runs.

    Example:
        >>> from torchrl_maf.evaluation import evaluate
        >>> a = evaluate(lambda env: __import__("torchrl_maf").planners.StraightLinePolicy(
        ...     config=env.config), preset="paper-n4", n_runs=4, seed=3, method="s")
        >>> paired_difference(a, a)["diff"]
        0.0
    """
    same = (a.seed, a.n_runs, a.preset, a.n_aircraft, a.sigma) == (
        b.seed,
        b.n_runs,
        b.preset,
        b.n_aircraft,
        b.sigma,
    )
    if not same or (a.preset is None and a.config != b.config):
        raise ValueError(
            f"{a.method!r} and {b.method!r} did not fly the same runs (seed, runs, preset, "
            f"aircraft, sigma: {a.seed, a.n_runs, a.preset, a.n_aircraft, a.sigma} vs "
            f"{b.seed, b.n_runs, b.preset, b.n_aircraft, b.sigma})"
        )
    d = per_run_rates(a, key) - per_run_rates(b, key)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, d.size, size=(int(n_boot), d.size))
    boot = d[idx].mean(-1)
    lo, hi = np.quantile(boot, [(1 - level) / 2, (1 + level) / 2])
    return {"diff": float(d.mean()), "ci_low": float(lo), "ci_high": float(hi), "n_runs": d.size}
