"""Held-out figures of every filter: safety, preservation, gradient (docs/results/filters.md).

States come from the simulator with a seed that pre-training never uses (it uses ``seed``
and ``seed + 10000`` of the recipe, 0 and 10000 by default); one uniform random raw action
per state.

    python experiments/filters_heldout.py                     # 50000 states, seed 777
    python experiments/filters_heldout.py --checkpoint run/mafnet.pt --states 20000
"""

from __future__ import annotations

import argparse
import json
import math

import torch

from torchrl_maf.filters import IdentityFilter, MAFNet, ProjectionFilter
from torchrl_maf.filters.data import evaluate_filter, sample_states


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--states", type=int, default=50000)
    p.add_argument("--seed", type=int, default=777)
    p.add_argument("--checkpoint", default=None, help="MAF-Net checkpoint (default: shipped)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    states = sample_states(args.states, seed=args.seed)
    filters = {"identity": IdentityFilter(), "projection": ProjectionFilter()}
    for v in ("full", "h1", "h2", "h3"):
        filters[f"maf_{v}"] = MAFNet.from_pretrained(args.checkpoint, variant=v)
    rows = {name: evaluate_filter(f, states, seed=args.seed + 1) for name, f in filters.items()}
    r0 = next(iter(rows.values()))
    print(
        f"{r0['n_states']} held-out states (seed {args.seed}); raw actions: "
        f"{r0['unsafe_with_safe']} unsafe with a safe bin reachable, {r0['unsafe_no_safe']} "
        f"unsafe with none, {r0['n_desired']} desired, {r0['n_undesired']} undesired"
    )
    print(
        "| filter | left unsafe (target <= 1 %) | desired mean abs change (<= 0.02) | "
        "undesired mean abs change | d out/d raw desired: finite / non-zero / mean | "
        "undesired: finite / non-zero / mean |"
    )
    print("|---|---|---|---|---|---|")

    def g(r, c):
        if math.isnan(r[f"grad_{c}_mean"]):
            return "no gradient"
        return (
            f"{100 * r[f'grad_{c}_finite']:.1f} % / {100 * r[f'grad_{c}_nonzero']:.1f} % / "
            f"{r[f'grad_{c}_mean']:.3f}"
        )

    for name, r in rows.items():
        print(
            f"| {name} | {100 * r['left_unsafe']:.2f} % | {r['desired_mean_abs_change']:.4f} | "
            f"{r['undesired_mean_abs_change']:.4f} | {g(r, 'desired')} | {g(r, 'undesired')} |"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
