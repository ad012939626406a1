"""``torchrl-maf bench <name>``: the speed benchmarks, one module each in this subpackage.

This is the one home of speed measurements (the scripts that produce docs/results, such as the
paper tables, live in the repository's ``experiments/`` folder instead). Results and the exact
commands go in docs/benchmarks.md; result files go in docs/results/. Quote medians and ratios:
this is a shared 2-core machine.

The benchmarks sit at the top layer of the package (beside ``torchrl_maf.cli``): they may use
any subpackage, and none imports them.
"""

from __future__ import annotations

import importlib
import sys

#: benchmark name -> module with ``main(argv) -> int``
BENCHES: dict[str, str] = {
    "env": "torchrl_maf.bench.env",
    "filter": "torchrl_maf.bench.filter",
    "train": "torchrl_maf.bench.train",
    "eval": "torchrl_maf.bench.eval",
    "sim": "torchrl_maf.bench.sim",
    "ttq": "torchrl_maf.bench.ttq",
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("-h", "--help"):
        print("usage: torchrl-maf bench <name> [args]  (torchrl-maf bench <name> --help)\n")
        print("benchmarks (results and commands in docs/benchmarks.md):")
        for name, module in BENCHES.items():
            print(f"  {name:<8} {module}")
        return 0
    if not argv or argv[0] not in BENCHES:
        got = argv[0] if argv else None
        print(f"torchrl-maf bench: expected one of {sorted(BENCHES)}, got {got!r}", file=sys.stderr)
        return 2
    return int(importlib.import_module(BENCHES[argv[0]]).main(argv[1:]) or 0)
