"""The statistics of an evaluation: Wilson intervals, distance ratios, per-run outcomes.

Pure functions of counts and of the simulator's per-aircraft metrics: the result schema
(:mod:`.result`) checks its rates with :func:`wilson_interval`, the rollout (:mod:`.rollout`)
reads :func:`distance_ratios` and the tally (:mod:`.tally`) :func:`episode_outcomes`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from storm_airspace import METRICS, AirspaceConfig, Outcome

__all__ = ["distance_ratios", "episode_outcomes", "outcome_strings", "wilson_interval"]


def wilson_interval(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion ``k / n`` (95 % by default).

    Example:
        >>> lo, hi = wilson_interval(5, 100)
        >>> round(lo, 4), round(hi, 4)
        (0.0215, 0.1118)
    """
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"wilson_interval n={n!r} is invalid: expected an integer >= 1")
    if not (0 <= k <= n):
        raise ValueError(f"wilson_interval k={k!r} is invalid: expected 0 <= k <= n={n}")
    p = k / n
    z2 = z * z
    den = 1 + z2 / n
    centre = (p + z2 / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / den
    # exact ends at k = 0 and k = n (the formula gives them up to rounding)
    lo = 0.0 if k == 0 else max(0.0, centre - half)
    hi = 1.0 if k == n else min(1.0, centre + half)
    return lo, hi


def distance_ratios(metrics: Mapping[str, np.ndarray], config: AirspaceConfig) -> np.ndarray:
    """Flown / needed distance of every aircraft that reached its exit (the paper's distance
    ratio; 1 is a straight flight), from per-aircraft ``metrics`` (``env.metrics()``).

    The simulator takes an aircraft out within ``exit_radius_nm`` of its exit, so the
    distance a straight flight needs is the straight entry-to-exit distance minus that
    radius. The published tables use this definition.

    Example:
        >>> from storm_airspace import AirspaceConfig
        >>> m = {"outcome": np.array([[1, 2]]), "flown_nm": np.array([[95.0, 10.0]]),
        ...      "straight_nm": np.array([[100.0, 100.0]])}
        >>> distance_ratios(m, AirspaceConfig(exit_radius_nm=5.0)).tolist()
        [1.0]
    """
    reached = np.asarray(metrics["outcome"]).reshape(-1) == Outcome.REACHED
    need = np.maximum(np.asarray(metrics["straight_nm"]).reshape(-1) - config.exit_radius_nm, 1e-9)
    return (np.asarray(metrics["flown_nm"]).reshape(-1) / need)[reached]


def outcome_strings(outcome: np.ndarray) -> list[str]:
    """Per-aircraft outcome codes [runs, aircraft] as one digit string per run (compact in
    JSON; ``result.extra["outcomes"]``, what paired comparisons between methods read).

    Example:
        >>> outcome_strings(np.array([[1, 1, 5], [2, 1, 1]]))
        ['115', '211']
    """
    o = np.asarray(outcome).reshape(np.shape(outcome)[0], -1)
    return ["".join(str(int(c)) for c in row) for row in o]


def episode_outcomes(outcome: np.ndarray) -> dict[str, int]:
    """Runs per :data:`~.result.EPISODE_KEYS` key, from per-aircraft outcome codes [runs, aircraft].

    The keys and their order are ``storm_airspace.METRICS``' episode keys: a run counts for a
    metric when every aircraft (``episode_all``) or any one has one of its outcomes.

    Example:
        >>> episode_outcomes(np.array([[1, 1, 1], [1, 2, 2], [3, 1, 5], [1, 1, 1]]))
        {'all_reached': 2, 'any_aircraft_los': 1, 'any_storm_los': 1, 'any_los': 2}
    """
    o = np.asarray(outcome)
    if o.ndim != 2:
        raise ValueError(f"outcome of shape {o.shape} is invalid: expected [runs, aircraft]")
    out = {}
    for m in METRICS:
        if m.episode_key:
            hit = m.hits(o)
            out[m.episode_key] = int((hit.all(-1) if m.episode_all else hit.any(-1)).sum())
    return out
