"""Goal reach against the episode cap: how much of the gap to 95 % is the 150-step window.

Flies each method on the same held-out scenarios with the step cap raised (``max_steps``;
nothing else about the scenarios changes: entry steps, routes and storm tracks are drawn
the same way and from the same seed) and prints a markdown table of the outcomes per cap;
with ``--out`` it writes the JSON and a figure of goal reach against the cap.

Methods: a shipped policy name or a policy.pt path (flown on its own env config, with the
cap changed), an evaluation method name (``fmt``, ``mvp``, ``straight``), or one of those
behind a filter, ``METHOD+FILTER`` (e.g. ``straight+maf``, ``fmt+maf``).

A learned policy's observation carries the time as a fraction of the cap, so with a longer
cap it sees an earlier clock than it was trained with; the straight-line and planner rows
have no such effect.

    python experiments/episode_cap.py iddpg_maf_500_stress iddpg_maf_stress straight+maf fmt \\
        --caps 150,175,200,250 --seed 2026 --out docs/results/training/episode_cap

``--set FIELD=VALUE`` changes other AirspaceConfig fields for every method, e.g. the
scenario family's ``time_budget`` (entries early enough to leave each aircraft that many
times its straight flight time before the cap):

    python experiments/episode_cap.py iddpg_maf_500_stress straight+maf fmt --caps 150 \\
        --set time_budget=1.5 --seed 2026
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from _common import add_set_argument, behind_filter, outcome_cells, parse_overrides
from storm_airspace import FINAL_OUTCOMES, AirspaceConfig, preset_config

import torchrl_maf
from torchrl_maf.evaluation import evaluate
from torchrl_maf.evaluation.methods import available_methods, resolve_method
from torchrl_maf.policies import load_policy

OUTCOMES = tuple(o.key for o in FINAL_OUTCOMES)  # reached, ..., timeout


def _method(name: str, cap: int, overrides: dict):
    """(policy or method factory, env config dict) of ``name`` at step cap ``cap``."""
    base, _, filt = name.partition("+")
    if base == "straight" or base in available_methods():
        cfg = preset_config("paper-n8").replace(max_steps=cap, **overrides)
        factory = behind_filter(base, filt) if filt else resolve_method(base)
        return factory, cfg.to_dict()
    pol = load_policy(name) if name.endswith(".pt") else torchrl_maf.load_pretrained_policy(name)
    cfg = AirspaceConfig.from_dict(pol.env_config).replace(max_steps=cap, **overrides)
    return pol, cfg.to_dict()


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    for name in dict.fromkeys(r["method"] for r in rows):
        mine = [r for r in rows if r["method"] == name]
        caps = [r["cap"] for r in mine]
        reach = [100 * r["rates"]["reached"]["rate"] for r in mine]
        lo = [100 * r["rates"]["reached"]["ci_low"] for r in mine]
        hi = [100 * r["rates"]["reached"]["ci_high"] for r in mine]
        (line,) = ax.plot(caps, reach, marker="o", label=name)
        ax.fill_between(caps, lo, hi, color=line.get_color(), alpha=0.15, linewidth=0)
    ax.axhline(95, color="k", linestyle="--", linewidth=1, label="target 95 %")
    ax.axvline(150, color="grey", linestyle=":", linewidth=1)
    ax.text(151, ax.get_ylim()[0] + 1, "paper cap (30 min)", color="grey", fontsize=8)
    ax.set_xlabel("episode cap (steps of 12 s)")
    ax.set_ylabel("goal reach (% of aircraft-runs, 95 % CI)")
    ax.set_title("Goal reach against the time window, same scenarios")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("methods", nargs="+")
    ap.add_argument("--caps", default="150,175,200,250", help="comma-separated step caps")
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--seed", type=int, default=2026)
    add_set_argument(ap, "other AirspaceConfig fields for every method, e.g. time_budget=1.5")
    ap.add_argument("--out", help="folder for episode_cap.json and episode_cap.png")
    args = ap.parse_args()
    try:
        caps = [int(c) for c in args.caps.split(",")]
    except ValueError:
        raise SystemExit(
            f"--caps={args.caps!r} is invalid: expected integers like 150,200"
        ) from None
    if any(c < 1 for c in caps):
        raise SystemExit(f"--caps={args.caps!r} is invalid: every cap must be >= 1")
    overrides = parse_overrides(args.set)
    torch.set_num_threads(1)
    rows = []
    print(
        "| method | cap (steps) | goal reach | aircraft LOS | storm LOS | left / timeout | ratio |"
    )
    print("|---|---|---|---|---|---|---|")
    for name in args.methods:
        for cap in caps:
            pol, cfg = _method(name, cap, overrides)
            res = evaluate(pol, config=cfg, n_runs=args.runs, seed=args.seed, method=name)
            rows.append(
                {
                    "method": name,
                    "cap": cap,
                    "counts": {k: res.counts[k] for k in OUTCOMES},
                    "rates": res.rates,
                    "distance_ratio": res.distance_ratio,
                }
            )
            print(
                f"| {name} | {cap} | {outcome_cells(res)} |",
                flush=True,
            )
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        meta = {
            "seed": args.seed,
            "runs": args.runs,
            "caps": caps,
            "methods": args.methods,
            "overrides": overrides,
        }
        (out / "episode_cap.json").write_text(json.dumps({**meta, "rows": rows}, indent=1))
        plot(rows, out / "episode_cap.png")
        print(f"wrote {out / 'episode_cap.json'} and {out / 'episode_cap.png'}")


if __name__ == "__main__":
    main()
