"""``torchrl-maf bench <name>``: benchmark scripts, one module each.

Results and the exact commands go in docs/benchmarks.md. Quote medians and ratios: this is a
shared 2-core machine.
"""

from __future__ import annotations

import importlib
import sys

#: benchmark name -> module with ``main(argv) -> int``
BENCHES: dict[str, str] = {
    "env": "torchrl_maf.envs.bench",
    "filter": "torchrl_maf.filters.bench",
    "train": "torchrl_maf.training.bench",
    "eval": "torchrl_maf.evaluation.bench",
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
