"""Score trained policies with the protocol on held-out scenarios; print a markdown table.

Each policy (a shipped name or a policy.pt path, optionally ``label=path``) flies its own
training env config (``policy.env_config``) on ``--runs`` scenarios of ``--seed``; seed 2026
is used neither by training (seed 0) nor by its periodic evaluation (seed 1000).

    python experiments/learned_eval.py iddpg_maf iddpg ddpg --out docs/results/training/eval_seed2026.json
"""

from __future__ import annotations

import argparse
import json

import torch
from _common import outcome_cells

import torchrl_maf
from torchrl_maf.evaluation import evaluate
from torchrl_maf.policies import load_policy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policies", nargs="+", help="names, paths, or label=path")
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--out", help="JSON file of {label: EvaluationResult dict}")
    args = ap.parse_args()
    torch.set_num_threads(1)
    results = {}
    print(
        "| policy | iterations | env frames | updates | goal reach | aircraft LOS | storm LOS "
        "| left / timeout (aircraft) | distance ratio |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for item in args.policies:
        label, _, path = item.rpartition("=") if "=" in item else (item, "", item)
        label = label or path
        policy = (
            load_policy(path) if path.endswith(".pt") else torchrl_maf.load_pretrained_policy(path)
        )
        res = evaluate(
            policy, config=policy.env_config, n_runs=args.runs, seed=args.seed, method=label
        )
        results[label] = res.to_dict()
        info = policy.info or {}

        its = info.get("frames", 0) // max(1, 16 * 150)
        print(
            f"| {label} | {its} | {info.get('frames', '-')} | {info.get('updates', '-')} | "
            f"{outcome_cells(res)} |"
        )
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
