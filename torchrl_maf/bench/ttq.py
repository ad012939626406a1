"""``torchrl-maf bench ttq RUN_DIR ...``: time to quality of finished training runs.

Reads each run's progress.csv (its periodic evaluations, ``eval_reached``: ``eval.runs``
scenarios of ``eval.seed``, every ``eval.every`` iterations) and reports the iteration, the
environment frames and the minutes of training (the counters' ``wall_s``: collection and
updates, without the evaluations and checkpoints) at the first evaluation at or above the
target goal reach. ``--target`` is a rate in [0, 1] or a method (``straight+maf``): a method
is flown here on the same scenarios, from the run's own config.yaml (env, ``eval.runs``,
``eval.seed``), as the recipe does with ``eval.target_reach``; a rate needs no config, so a
RUN_DIR may also be a progress.csv kept under another name.

``bench train`` measures throughput on a few short repeats, which says nothing about
quality; this reads what finished runs logged instead. Its resolution is ``eval.every``
iterations (the hit is at most that late), and the minutes are those of the machine and load
the run had.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from torchrl_maf._text import ArgumentParser, plain


def _config(run: Path) -> dict | None:
    """The run's stored config (``config.yaml``), None when there is none."""
    from omegaconf import OmegaConf

    path = (run.parent if run.is_file() else run) / "config.yaml"
    if run.is_file() and run.name != "progress.csv":
        return None  # a renamed copy of a progress.csv: the folder's config is not its own
    return OmegaConf.to_container(OmegaConf.load(path), resolve=True) if path.is_file() else None


def _eval_setting(run: Path) -> tuple[int | None, int | None]:
    """``eval.runs`` and ``eval.seed`` of the run (None, None without its config)."""
    cfg = _config(run)
    return (None, None) if cfg is None else (int(cfg["eval"]["runs"]), int(cfg["eval"]["seed"]))


def _run_eval_setting(run: Path):
    """The run's env config and periodic-evaluation scenarios (``config.yaml``)."""
    from torchrl_maf.training.checks import env_config

    cfg = _config(run)
    if cfg is None:
        raise ValueError(
            f"{str(run)!r}: a method target is flown on the run's own evaluation scenarios "
            "and needs its config.yaml (a run folder of torchrl-maf train); give a rate instead"
        )
    return env_config(cfg), int(cfg["eval"]["runs"]), int(cfg["eval"]["seed"])


def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(
        prog="torchrl-maf bench ttq",
        description=plain(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "runs",
        nargs="+",
        metavar="RUN_DIR",
        help="finished training run folders (or, with a rate as the target, progress CSV files)",
    )
    p.add_argument(
        "--target",
        default="straight+maf",
        help="goal-reach rate in [0, 1], or a method flown on the runs' evaluation scenarios",
    )
    args = p.parse_args(argv)

    from torchrl_maf.training.ttq import (
        check_target_reach,
        read_time_to_quality,
        resolve_target,
    )

    target = args.target
    try:
        target = float(target)
    except ValueError:
        pass  # a method name
    try:
        check_target_reach(target, key="--target")
        targets: dict[tuple, float] = {}  # one flight per distinct evaluation setting
        rows = []
        for run in map(Path, args.runs):
            if isinstance(target, str):  # a method: flown on the run's own scenarios
                config, n, seed = _run_eval_setting(run)
                key = (repr(config.to_dict()), n, seed)
            else:  # a rate: the run's config is not needed (a bare progress.csv will do)
                config, (n, seed) = None, _eval_setting(run)
                key = ()
            if key not in targets:
                targets[key] = resolve_target(target, config=config, runs=n, seed=seed)
            rows.append((run, n, seed, read_time_to_quality(run, targets[key])))
    except ValueError as err:
        p.error(str(err))

    label = f"{target} on each run's evaluation scenarios" if isinstance(target, str) else ""
    values = sorted({round(t, 6) for t in targets.values()})
    print(f"bench ttq: target goal reach {', '.join(f'{v:.4f}' for v in values)}"
          + (f" ({label})" if label else ""))  # fmt: skip
    hits = []
    for run, n, seed, h in rows:
        of = f" of {n} scenarios (seed {seed})" if n is not None else ""
        where = f"{h['evaluations']} evaluations{of}, {h['iterations']} iterations"
        if h["iteration"] is None:
            print(f"  {run}: not reached ({where})")
            continue
        hits.append(h)
        print(
            f"  {run}: iteration {h['iteration']}, {h['frames']} env frames, "
            f"{h['minutes']:.2f} min (eval goal reach {h['eval_reached']:.3f}; {where})"
        )
    if len(rows) > 1:
        print(f"  reached by {len(hits)} of {len(rows)} runs", end="")
        if hits:
            med = {
                k: statistics.median(h[k] for h in hits) for k in ("iteration", "frames", "minutes")
            }
            print(
                f"; median over those: iteration {med['iteration']:g}, {med['frames']:.0f} "
                f"env frames, {med['minutes']:.2f} min",
                end="",
            )
        print()
    return 0
