"""Time to quality: when a run's periodic evaluation first reaches a stated goal reach.

The target (``eval.target_reach`` of ``recipes/conf/train.yaml``) is a goal-reach rate in
[0, 1] or the name of a reference method (``straight+maf``, ``safe-bin+maf``, ...). A method
is flown once, at the start, on the very scenarios of the periodic evaluation (``eval.runs``
scenarios of ``eval.seed``, the training env's config), so the run is compared with the
reference on the same 20 scenarios, as ``experiments/learning_curves.py`` draws them.

The hit records the run's counters at the first periodic evaluation whose goal reach is at
or above the target: the iteration, the environment frames (scenario steps) and the minutes
of the counters' ``wall_s`` (the time of the training iterations themselves: collection and
updates; the periodic evaluations and checkpoints are not counted, so a run with evaluations
every iteration is not charged for its own measuring).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

__all__ = [
    "TTQ_COLUMNS",
    "check_target_reach",
    "first_hit",
    "hit_line",
    "read_time_to_quality",
    "resolve_target",
]

#: the log row's columns of the hit (only in the row of the first evaluation at the target)
TTQ_COLUMNS = ("ttq_iteration", "ttq_frames", "ttq_minutes")


def check_target_reach(value: Any, *, key: str = "eval.target_reach") -> None:
    """Raise a one-line ``ValueError`` unless ``value`` is null, a rate in [0, 1] or a method.

    Args:
        value: the configured target.
        key: the name the message gives it.

    Example:
        >>> check_target_reach(0.5); check_target_reach("straight+maf"); check_target_reach(None)
        >>> check_target_reach(1.5)
        Traceback (most recent call last):
        ...
        ValueError: eval.target_reach=1.5 is invalid: expected null, a goal-reach rate in [0, 1] or a method name such as 'straight+maf'
    """
    if value is None:
        return
    if isinstance(value, str):
        from torchrl_maf.evaluation.methods import resolve_method

        try:
            resolve_method(value)  # a name only: nothing is built or flown yet
        except ValueError as err:
            raise ValueError(f"{key}={value!r} is invalid: {err}") from None
        return
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
    if not ok or not 0.0 <= float(value) <= 1.0:  # NaN fails the comparison too
        raise ValueError(
            f"{key}={value!r} is invalid: expected null, a goal-reach rate in [0, 1] or a "
            "method name such as 'straight+maf'"
        )


def resolve_target(value: Any, *, config, runs: int, seed: int) -> float | None:
    """The goal-reach rate a target stands for (None for no target).

    Args:
        value: a rate in [0, 1], a method name, or None.
        config: the training env's AirspaceConfig.
        runs: the periodic evaluation's scenarios (``eval.runs``).
        seed: their seed (``eval.seed``).

    Returns:
        The rate itself, or the method's goal reach on exactly the periodic evaluation's
        scenarios (an env of ``runs`` scenarios seeded ``seed``, flown as the recipe does).
    """
    check_target_reach(value)
    if value is None:
        return None
    if not isinstance(value, str):
        return float(value)
    from torchrl_maf.envs import StormAirspaceEnv
    from torchrl_maf.evaluation.methods import resolve_method

    from .metrics import rollout_rates

    env = StormAirspaceEnv(config, num_envs=int(runs), seed=int(seed))
    env.set_seed(int(seed))  # as the recipe before each periodic evaluation
    return float(rollout_rates(resolve_method(value)(env), env)["reached"])


def first_hit(rows: Iterable[Mapping[str, Any]], target: float) -> dict[str, float] | None:
    """The first periodic evaluation at or above ``target``: its counters, or None.

    Args:
        rows: progress.csv rows (:func:`~torchrl_maf.training.read_progress`) or log rows;
            those without an ``eval_reached`` value (NaN or absent) are skipped.
        target: the goal-reach rate.

    Example:
        >>> rows = [{"iteration": 20, "frames": 48000, "wall_s": 60.0, "eval_reached": 0.5},
        ...         {"iteration": 40, "frames": 96000, "wall_s": 120.0, "eval_reached": 0.8}]
        >>> first_hit(rows, 0.8)
        {'target': 0.8, 'iteration': 40, 'frames': 96000, 'minutes': 2.0, 'eval_reached': 0.8}
    """
    for r in rows:
        reach = r.get("eval_reached")
        if reach is None or (isinstance(reach, float) and math.isnan(reach)):
            continue
        if float(reach) >= target:
            return {
                "target": float(target),
                "iteration": int(r["iteration"]),
                "frames": int(r["frames"]),
                "minutes": round(float(r["wall_s"]) / 60.0, 3),
                "eval_reached": float(reach),
            }
    return None


def hit_line(hit: Mapping[str, float] | None, *, target: float, label: str = "") -> str:
    """One line for a hit (or for none)."""
    what = f"goal reach {target:.3f}" + (f" ({label})" if label else "")
    if hit is None:
        return f"time to quality: {what} not reached by any periodic evaluation"
    return (
        f"time to quality: {what} first reached at iteration {hit['iteration']}, "
        f"{hit['frames']} env frames, {hit['minutes']:.2f} min of training "
        f"(evaluation goal reach {hit['eval_reached']:.3f})"
    )


def read_time_to_quality(run_dir: str | Path, target: float) -> dict[str, Any]:
    """A finished (or stopped) run's time to quality, from its progress.csv.

    Args:
        run_dir: the run folder, or a progress.csv file itself (a copy under another name).
        target: the goal-reach rate.

    Returns:
        ``first_hit``'s dict, or ``{"target": target, "iteration": None}`` when no periodic
        evaluation reached it; with ``evaluations`` (how many were logged) and
        ``iterations`` (the last logged iteration) added.
    """
    from .logging import read_progress

    path = Path(run_dir)
    if path.is_file():  # a progress.csv kept under its own name (docs/results/training/)
        tmp = path.parent / "progress.csv"
        rows = read_progress(path.parent) if tmp == path else _read_csv(path)
    else:
        rows = read_progress(path)
    hit = first_hit(rows, target) or {"target": float(target), "iteration": None}
    n_eval = sum(1 for r in rows if not math.isnan(r.get("eval_reached", math.nan)))
    last = int(rows[-1]["iteration"]) if rows else 0
    return hit | {"evaluations": n_eval, "iterations": last}


def _read_csv(path: Path) -> list[dict[str, float]]:
    import csv

    with path.open() as f:  # read_progress's conversion: empty cells become NaN
        return [
            {k: float(v) if v not in ("", None) else math.nan for k, v in r.items()}
            for r in csv.DictReader(f)
        ]
