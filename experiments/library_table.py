"""One table of the library baselines across N = 4, 6, 8: each method's median over its
training seeds, the spread of the seeds, and its paired difference from IDDPG-MAF.

Reads the result JSONs that ``experiments/learning_eval.py`` wrote for each preset (the
``eval`` step of experiments/library_baselines.sh) and prints Markdown:

    python experiments/library_table.py docs/results/baselines_paper/training_fair \\
        docs/results/baselines_paper/fair_seed2026
"""

from __future__ import annotations

import statistics
import sys
from pathlib import Path

from learning_eval import _file

from torchrl_maf._text import ArgumentParser
from torchrl_maf.evaluation import EvaluationResult, paired_difference

#: (label, run-folder name) in table order; IDDPG-MAF's seed 0 is the shipped policy
METHODS = (
    ("MAPPO", "mappo"),
    ("MAPPO + MAF-Net", "mappo_maf"),
    ("IPPO", "ippo"),
    ("IPPO + MAF-Net", "ippo_maf"),
    ("MADDPG", "maddpg"),
    ("MADDPG + MAF-Net", "maddpg_maf"),
    ("IDDPG-MAF", "iddpg_maf"),
)
REFERENCE = "policy:iddpg_maf"


def _methods(runs: str, name: str) -> list[str]:
    if name == "iddpg_maf":
        return [REFERENCE] + [f"policy:{runs}/iddpg_maf_s{s}" for s in (1, 2)]
    return [f"policy:{runs}/{name}_s{s}" for s in (0, 1, 2)]


def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="experiments/library_table.py", description=__doc__.split("\n")[0])
    p.add_argument("runs", help="the folder of the training runs the methods were named by")
    p.add_argument("results", help="the folder holding one result folder per preset")
    p.add_argument("--presets", default="paper-n4,paper-n6,paper-n8")
    args = p.parse_args(argv)
    presets = args.presets.split(",")
    head = "| method | " + " | ".join(
        f"N = {pr.rsplit('n', 1)[1]}: goal reach, seeds / aircraft LOS / vs IDDPG-MAF"
        for pr in presets
    )
    print(head + " |")
    print("|---|" + "---|" * len(presets))
    for label, name in METHODS:
        cells = []
        for pr in presets:
            out = Path(args.results) / pr
            ref = EvaluationResult.load(_file(out, REFERENCE))
            seeds = [EvaluationResult.load(_file(out, m)) for m in _methods(args.runs, name)]
            reach = [100 * r.rates["reached"]["rate"] for r in seeds]
            los = statistics.median(100 * r.rates["aircraft_los"]["rate"] for r in seeds)
            diff = statistics.median(100 * paired_difference(r, ref)["diff"] for r in seeds)
            cells.append(
                f"**{statistics.median(reach):.1f}** ({min(reach):.1f}-{max(reach):.1f}) / "
                f"{los:.1f} / {diff:+.1f}"
            )
        print(f"| {label} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
