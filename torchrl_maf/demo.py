"""``torchrl-maf demo``: roll out the scripted fly-to-the-exit policy and report what happens.

Every aircraft turns toward the bearing of its exit (by at most ``max_turn_deg`` per step) and
ignores traffic and storms: the no-avoidance lower bound that every method has to beat. The
runs are batched in one :class:`storm_airspace.AirspaceSim`, so 100 runs of ``paper-n8`` take
about a second. Writes ``metrics.json`` and ``trajectories.png`` (run 0, like the paper's
Figure 2), and ``trajectories.gif`` with ``--gif``.

Example:
    >>> from torchrl_maf.demo import main
    >>> main(["--runs", "3", "--out", "/tmp/demo", "--quiet"])  # doctest: +SKIP
    0
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
from storm_airspace import OUTCOMES, PRESETS, AirspaceSim, preset_config
from storm_airspace.geometry import wrap_deg

from torchrl_maf._text import ArgumentParser

__all__ = ["main", "straight_to_exit", "summarize", "format_table", "wilson_interval"]

#: outcome names reported, in table order (``flying`` is absent: every run is flown to the end)
RATE_NAMES = ("reached", "aircraft_los", "storm_los", "left_airspace", "timeout")


def straight_to_exit(sim: AirspaceSim) -> np.ndarray:
    """[E, N] actions that turn each aircraft toward the bearing of its exit.

    The heading error is divided by ``max_turn_deg`` and clipped to [-1, 1], so an aircraft
    more than ``max_turn_deg`` off course turns at the full rate.
    """
    to_exit = sim.exit - sim.pos
    bearing = np.rad2deg(np.arctan2(to_exit[..., 0], to_exit[..., 1]))  # compass, deg
    error = wrap_deg(bearing - np.rad2deg(sim.hdg))
    return np.clip(error / sim.cfg.max_turn_deg, -1.0, 1.0)


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a rate ``k / n`` (95 % for the default ``z``)."""
    if n <= 0:
        return (math.nan, math.nan)
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def summarize(metrics: dict[str, np.ndarray]) -> dict:
    """Rates and distance statistics from ``AirspaceSim.metrics()`` of finished runs.

    Rates partition the aircraft-runs by outcome (with a Wilson 95 % interval each); the
    distance ratio (flown / straight entry-to-exit distance) is taken over aircraft that
    reached their exit, with the optional ``remaining_nm`` [E, N] (distance from where the
    aircraft ended to its exit waypoint) added to the flown distance; heading changes (steps
    with a turn of at least 1 deg) over all aircraft-runs.
    """
    oc = metrics["outcome"].reshape(-1)
    n = int(oc.size)
    counts = np.bincount(oc, minlength=len(OUTCOMES))
    codes = {name: code for code, name in OUTCOMES.items()}
    rates = {}
    for name in RATE_NAMES:
        k = int(counts[codes[name]])
        lo, hi = wilson_interval(k, n)
        rates[name] = {"count": k, "rate": k / n, "ci95": [lo, hi]}
    reached = oc == codes["reached"]
    flown = metrics["flown_nm"].reshape(-1)
    if "remaining_nm" in metrics:
        # the sim stops an aircraft at the exit capture radius: count the last few NM to the
        # exit waypoint, or a straight flight would score below 1
        flown = flown + metrics["remaining_nm"].reshape(-1)
    ratio = (flown / metrics["straight_nm"].reshape(-1))[reached]
    hc = metrics["heading_changes"].reshape(-1).astype(np.float64)
    return {
        "aircraft_runs": n,
        "still_flying": int(counts[codes["flying"]]),
        "rates": rates,
        "los_rate": (int(counts[codes["aircraft_los"]]) + int(counts[codes["storm_los"]])) / n,
        "distance_ratio": {
            "mean": float(ratio.mean()) if ratio.size else math.nan,
            "sd": float(ratio.std(ddof=1)) if ratio.size > 1 else math.nan,
            "n": int(ratio.size),
        },
        "heading_changes": {"mean": float(hc.mean()), "sd": float(hc.std()), "max": int(hc.max())},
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
        f"heading changes {hc['mean']:.2f} +- {hc['sd']:.2f} per aircraft (max {hc['max']})",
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
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the demo; returns the exit status (0 on success)."""
    args = _parser().parse_args(argv)
    from storm_airspace.render import TrajectoryRecorder, plot_trajectories, save_gif
    from tqdm import tqdm

    cfg = preset_config(args.preset)
    sim = AirspaceSim(cfg, num_envs=args.runs, seed=args.seed)
    recorder = TrajectoryRecorder(sim, env_index=0)
    t0 = time.perf_counter()
    sim.reset()
    recorder()
    steps = 0
    bar = tqdm(
        range(cfg.episode_steps),
        desc=f"{args.preset} x {args.runs}",
        unit="step",
        disable=args.quiet,
        leave=False,
    )
    for _ in bar:
        sim.step(straight_to_exit(sim))
        recorder()
        steps += 1
        if sim.done.all():
            break
    bar.close()
    wall = time.perf_counter() - t0
    metrics = sim.metrics()
    metrics["remaining_nm"] = np.hypot(*(sim.exit - sim.pos).transpose(2, 0, 1))
    summary = summarize(metrics)
    title = (
        f"straight-to-exit policy, {args.preset}: {args.runs} runs x {sim.N} aircraft "
        f"= {summary['aircraft_runs']} aircraft-runs, seed {args.seed}"
    )
    print(format_table(summary, title=title))
    print(
        f"{steps} steps in {wall:.2f} s ({steps * args.runs * sim.N / wall:,.0f} aircraft-steps/s)"
    )

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    result = {
        "policy": "straight_to_exit",
        "preset": args.preset,
        "runs": args.runs,
        "seed": args.seed,
        "n_aircraft": sim.N,
        "steps": steps,
        "wall_s": wall,
        **summary,
        "config": cfg.to_dict(),
    }
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    ax = plot_trajectories(
        recorder.recording,
        title=f"{args.preset}, run 0 (seed {args.seed}), straight to exit: "
        f"{_outcomes_line(recorder.recording)}",
    )
    ax.figure.savefig(out / "trajectories.png")
    written = [out / "metrics.json", out / "trajectories.png"]
    if args.gif:
        written.append(save_gif(recorder.recording, out / "trajectories.gif"))
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _outcomes_line(rec) -> str:
    counts = rec.outcome_counts()
    parts = [f"{counts['reached']}/{rec.n_aircraft} reached"]
    labels = {"aircraft_los": "aircraft LOS", "storm_los": "storm LOS",
              "left_airspace": "left airspace", "timeout": "timeout"}  # fmt: skip
    for name in RATE_NAMES[1:]:
        if counts[name]:
            parts.append(f"{counts[name]} {labels[name]}")
    return ", ".join(parts)


if __name__ == "__main__":
    raise SystemExit(main())
