"""Evaluation speed: 100 runs of paper-n8 for a small MLP, straight line, MVP and FMT*.

Run from the repository root (same as ``torchrl-maf bench eval``)::

    python benchmarks/eval_speed.py --runs 100 --preset paper-n8 --repeats 3
"""

from __future__ import annotations

import sys

from torchrl_maf.evaluation.bench import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
