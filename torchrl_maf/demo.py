"""``torchrl-maf demo``: roll out the scripted fly-to-the-exit policy and report what happens.

Every aircraft turns toward the bearing of its exit (by at most ``max_turn_deg`` per step) and
ignores traffic and storms: the no-avoidance lower bound that every method has to beat. The
runs are flown by the evaluation protocol (:func:`torchrl_maf.evaluation.evaluate`, the
``straight`` method), batched in one env, so 100 runs of ``paper-n8`` take about a second.
Writes ``metrics.json`` and ``trajectories.png`` (run 0, like the paper's Figure 2), and
``trajectories.gif`` with ``--gif``.

Example:
    >>> from torchrl_maf.demo import main
    >>> main(["--runs", "3", "--out", "/tmp/demo", "--quiet"])  # doctest: +SKIP
    0
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from storm_airspace import FINAL_OUTCOMES, PRESETS, AirspaceSim, preset_config
from storm_airspace.geometry import wrap_deg
from storm_airspace.render import Recording, plot_trajectories, save_gif

from torchrl_maf._text import ArgumentParser
from torchrl_maf.evaluation import EvaluationResult, evaluate, wilson_interval
from torchrl_maf.planners import StraightLinePolicy

__all__ = ["main", "straight_to_exit", "summarize", "format_table", "wilson_interval"]

#: outcome names reported, in table order (``flying`` is absent: every run is flown to the end)
RATE_NAMES = tuple(o.key for o in FINAL_OUTCOMES)


def straight_to_exit(sim: AirspaceSim) -> np.ndarray:
    """[E, N] actions that turn each aircraft toward the bearing of its exit.

    The heading error is divided by ``max_turn_deg`` and clipped to [-1, 1], so an aircraft
    more than ``max_turn_deg`` off course turns at the full rate. The numpy twin of
    :class:`torchrl_maf.planners.StraightLinePolicy`, which the demo flies.
    """
    to_exit = sim.exit - sim.pos
    bearing = np.rad2deg(np.arctan2(to_exit[..., 0], to_exit[..., 1]))  # compass, deg
    error = wrap_deg(bearing - np.rad2deg(sim.hdg))
    return np.clip(error / sim.cfg.max_turn_deg, -1.0, 1.0)


def summarize(result: EvaluationResult) -> dict:
    """The demo's metrics from an :class:`~torchrl_maf.evaluation.EvaluationResult`.

    Rates partition the aircraft-runs by outcome (with the protocol's Wilson 95 % interval
    each); the distance ratio is the protocol's (flown over what a straight flight needs,
    over the aircraft that reached their exit); heading changes (steps with a turn of at
    least 1 deg) over all aircraft-runs.
    """
    n = result.n_aircraft_runs
    rates = {}
    for name in RATE_NAMES:
        r = result.rates[name]
        rates[name] = {"count": result.counts[name], "rate": r["rate"],
                       "ci95": [r["ci_low"], r["ci_high"]]}  # fmt: skip
    return {
        "aircraft_runs": n,
        "still_flying": n - sum(result.counts.values()),
        "rates": rates,
        "los_rate": result.rates["total_los"]["rate"],
        "distance_ratio": dict(result.distance_ratio),
        "heading_changes": dict(result.heading_changes),
    }


def format_table(summary: dict, *, title: str) -> str:
    """The metrics as a plain-text table."""
    lines = [title, "-" * len(title), f"{'outcome':<16}{'rate':>8}{'95% CI':>18}{'count':>8}"]
    for name in RATE_NAMES:
        r = summary["rates"][name]
        ci = f"[{100 * r['ci95'][0]:.1f}, {100 * r['ci95'][1]:.1f}]"
        lines.append(f"{name:<16}{100 * r['rate']:>7.1f}%{ci:>18}{r['count']:>8}")
    dr = summary["distance_ratio"]
    hc = summary["heading_changes"]
    lines += [
        f"{'LOS (any)':<16}{100 * summary['los_rate']:>7.1f}%",
        f"distance ratio  {dr['mean']:.3f} +- {dr['sd']:.3f} (mean +- SD over {dr['n']} "
        "reached aircraft)",
        f"heading changes {hc['mean']:.2f} +- {hc['sd']:.2f} per aircraft",
    ]
    return "\n".join(lines)


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{v} is invalid: expected an integer >= 1")
    return v


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="torchrl-maf demo",
        description="Roll out the scripted fly-straight-to-the-exit policy on a preset, print "
        "the metrics table, write metrics.json and the trajectory figure of run 0.",
    )
    p.add_argument(
        "--preset",
        default="paper-n8",
        choices=sorted(PRESETS),
        help="scenario family (default: paper-n8)",
    )
    p.add_argument(
        "--runs",
        type=_positive_int,
        default=100,
        help="scenarios rolled out, batched in one simulator (default: 100)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the scenarios (default: 0)")
    p.add_argument(
        "--out", type=Path, default=Path("runs/demo"), help="output folder (default: runs/demo)"
    )
    p.add_argument("--gif", action="store_true", help="also write trajectories.gif of run 0")
    p.add_argument(
        "--quiet",
        action="store_true",
        help="accepted for old scripts (the demo prints no progress bar)",
    )
    return p


def _straight(env):
    return StraightLinePolicy(config=env.config)


def main(argv: list[str] | None = None) -> int:
    """Run the demo; returns the exit status (0 on success)."""
    args = _parser().parse_args(argv)
    cfg = preset_config(args.preset)
    t0 = time.perf_counter()
    res = evaluate(
        _straight, config=cfg, n_runs=args.runs, seed=args.seed, method="straight_to_exit"
    )
    wall = time.perf_counter() - t0
    summary = summarize(res)
    title = (
        f"straight-to-exit policy, {args.preset}: {args.runs} runs x {cfg.n_aircraft} aircraft "
        f"= {summary['aircraft_runs']} aircraft-runs, seed {args.seed}"
    )
    print(format_table(summary, title=title))
    steps = res.steps
    print(
        f"{steps} steps in {wall:.2f} s "
        f"({steps * args.runs * cfg.n_aircraft / wall:,.0f} aircraft-steps/s)"
    )

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    result = {
        "policy": "straight_to_exit",
        "preset": args.preset,
        "runs": args.runs,
        "seed": args.seed,
        "n_aircraft": cfg.n_aircraft,
        "steps": steps,
        "wall_s": wall,
        **summary,
        "config": cfg.to_dict(),
    }
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    recording = Recording.from_dict(res.extra["trajectories"]["0"])
    ax = plot_trajectories(
        recording,
        title=f"{args.preset}, run 0 (seed {args.seed}), straight to exit: "
        f"{_outcomes_line(recording)}",
    )
    ax.figure.savefig(out / "trajectories.png")
    written = [out / "metrics.json", out / "trajectories.png"]
    if args.gif:
        written.append(save_gif(recording, out / "trajectories.gif"))
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _outcomes_line(rec) -> str:
    counts = rec.outcome_counts()
    parts = [f"{counts['reached']}/{rec.n_aircraft} reached"]
    for o in FINAL_OUTCOMES[1:]:
        if counts[o.key]:
            parts.append(f"{counts[o.key]} {o.label}")
    return ", ".join(parts)


if __name__ == "__main__":
    raise SystemExit(main())
