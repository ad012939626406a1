"""Straight-line flight on every preset: the split of aircraft-runs by outcome.

Every aircraft enters heading for its exit and never turns (action 0). Over ``--runs``
scenarios of each preset (generator seed ``--seed``), each aircraft-run ends in exactly one
of reached / aircraft LOS / storm LOS / left / timeout; the table gives their shares.
The issue requires paper-n8 flown straight to lose separation in at least a third of its
aircraft-runs, so that a later method's improvement over straight flight means something.

    python experiments/preset_straight.py --runs 100 --seed 0 --out docs/results/presets.md
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np
from storm_airspace import FINAL_OUTCOMES, PRESETS, AirspaceSim, Outcome, preset_config


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a proportion k / n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, mid - half), min(1.0, mid + half))


def straight(name: str, runs: int, seed: int) -> dict:
    cfg = preset_config(name)
    sim = AirspaceSim(cfg, num_envs=runs, seed=seed)
    sim.reset()
    zero = np.zeros((runs, cfg.n_aircraft))
    while not sim.done.all():
        sim.step(zero)
    counts = np.bincount(sim.outcome.reshape(-1), minlength=len(Outcome))
    assert counts[Outcome.FLYING] == 0, "every aircraft ends with an outcome"
    return {
        "preset": name,
        "cfg": cfg,
        "n": int(counts.sum()),
        "counts": {o.key: int(counts[o]) for o in FINAL_OUTCOMES},
    }


def table(results: list[dict]) -> str:
    cols = [o.key for o in FINAL_OUTCOMES]
    lines = [
        "| preset | box NM | aircraft | storms | aircraft-runs | reached | aircraft LOS | "
        "storm LOS | left | timeout | any LOS (95 % CI) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        c, n, cfg = r["counts"], r["n"], r["cfg"]
        los = c["aircraft_los"] + c["storm_los"]
        lo, hi = wilson(los, n)
        cells = " | ".join(f"{100 * c[k] / n:.1f} %" for k in cols)
        lines.append(
            f"| {r['preset']} | {cfg.size_nm[0]:.0f} | {cfg.n_aircraft} | {cfg.n_storms} | {n} | "
            f"{cells} | {100 * los / n:.1f} % ({100 * lo:.1f}..{100 * hi:.1f}) |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--presets", default=",".join(PRESETS))
    p.add_argument("--out", default=None, help="write a markdown page here")
    args = p.parse_args(argv)
    names = args.presets.split(",")
    bad = sorted(set(names) - set(PRESETS))
    if bad:
        p.error(f"unknown presets {bad}; allowed: {sorted(PRESETS)}")
    results = [straight(n, args.runs, args.seed) for n in names]
    tab = table(results)
    print(tab)
    if args.out:
        cmd = "python experiments/preset_straight.py " + " ".join(
            argv if argv is not None else sys.argv[1:]
        )
        n8 = next((r for r in results if r["preset"] == "paper-n8"), None)
        verdict = ""
        if n8 is not None:
            c = n8["counts"]
            share = (c["aircraft_los"] + c["storm_los"]) / n8["n"]
            ok = "meets" if share >= 1 / 3 else "does NOT meet"
            verdict = (
                f"\npaper-n8 flown straight loses separation in {100 * share:.1f} % of its "
                f"aircraft-runs: it {ok} the issue's floor of one third.\n"
            )
        text = f"""# Presets flown straight

Straight-line flight (every aircraft heads for its exit and never turns) over {args.runs}
scenarios per preset, generator seed {args.seed}. Each aircraft-run ends in exactly one
outcome (docs/environment.md), so every row sums to 100 %. "any LOS" is aircraft LOS plus storm
LOS, with its 95 % Wilson interval over aircraft-runs. This is the lower bound every method
must beat: a preset that straight flight nearly solves would make comparisons meaningless.

Command:

    {cmd}

{tab}
{verdict}"""
        with open(args.out, "w") as f:
            f.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
