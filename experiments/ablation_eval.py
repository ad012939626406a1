"""Score the MAF-Net ablation runs with the evaluation protocol.

    for v in h1 h2 h3 full; do
      torchrl-maf train algorithm=iddpg_maf_$v schedule.iterations=100 run_dir=runs/abl_$v
    done
    python experiments/ablation_eval.py --runs-root runs --out docs/results/ablation

Each run's final ``policy.pt`` (actor plus its MAF-Net variant) flies 100 paper-n8 scenarios
of the held-out seed 1000; one result JSON per variant, named so ``torchrl-maf report``
puts them in its ablation table.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from torchrl_maf.evaluation import evaluate
from torchrl_maf.policies import load_policy


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs-root", default="runs")
    p.add_argument("--variants", default="h1,h2,h3,full")
    p.add_argument("--preset", default="paper-n8")
    p.add_argument("--runs", type=int, default=100)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--out", required=True)
    a = p.parse_args()
    torch.set_num_threads(1)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for v in a.variants.split(","):
        policy = load_policy(Path(a.runs_root) / f"abl_{v}" / "policy.pt")
        name = f"policy:iddpg_maf_{v}"
        res = evaluate(
            policy, preset=a.preset, n_runs=a.runs, seed=a.seed, method=name, record_runs=()
        )
        res.save(out / f"policy-iddpg_maf_{v}__{a.preset}__sigma0.json")
        print(res.summary())


if __name__ == "__main__":
    main()
