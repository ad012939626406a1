"""The periodic evaluations of training runs, one line per variant (seeds faint, their mean
bold), beside reference methods flown on the same evaluation scenarios.

Every ``eval.every`` iterations the recipe flies the deterministic policy on the same
``eval.runs`` scenarios of ``eval.seed`` (20 of seed 1000 by default); this figure reads those
rows from each run's progress.csv. The references are evaluated here on those scenarios.

    python experiments/learning_curves.py --out docs/results/learning/eval_curves.png \\
        --variant "IDDPG-RR=runs/rr_s0,runs/rr_s1,runs/rr_s2" --refs straight+maf,safe-bin+maf
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

from torchrl_maf._text import ArgumentParser


def _evals(run: Path) -> tuple[list[int], list[float]]:
    with open(run / "progress.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("eval_reached")]
    return [int(r["iteration"]) for r in rows], [100 * float(r["eval_reached"]) for r in rows]


def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="experiments/learning_curves.py", description=__doc__.split("\n")[0])
    p.add_argument("--variant", action="append", default=[], metavar="LABEL=RUN,RUN,...")
    p.add_argument("--refs", default="straight+maf,safe-bin+maf")
    p.add_argument("--preset", default="paper-n8")
    p.add_argument("--runs", type=int, default=20, help="the recipe's eval.runs")
    p.add_argument("--seed", type=int, default=1000, help="the recipe's eval.seed")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchrl_maf.evaluation import evaluate
    from torchrl_maf.evaluation.methods import resolve_method

    fig, ax = plt.subplots(figsize=(8, 4.5))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, spec in enumerate(args.variant):
        label, _, runs = spec.partition("=")
        curves = [_evals(Path(r)) for r in runs.split(",") if r]
        c = colours[k % len(colours)]
        for its, reach in curves:
            ax.plot(its, reach, color=c, alpha=0.25, lw=1)
        n = min(len(r) for _, r in curves)
        mean = [sum(r[i] for _, r in curves) / len(curves) for i in range(n)]
        ax.plot(curves[0][0][:n], mean, color=c, lw=2.2, label=f"{label} (mean of {len(curves)})")
    for j, m in enumerate(x for x in args.refs.split(",") if x):
        res = evaluate(resolve_method(m), preset=args.preset, n_runs=args.runs, seed=args.seed)
        ax.axhline(100 * res.rate("reached"), color="0.3", ls=("--", ":", "-.")[j % 3], lw=1.2,
                   label=f"{m} (same scenarios)")  # fmt: skip
    ax.set_xlabel("training iteration (16 scenarios each)")
    ax.set_ylabel(f"goal reach, % ({args.runs} runs of seed {args.seed})")
    ax.set_title(f"{args.preset}: periodic deterministic evaluation during training")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
