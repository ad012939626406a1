"""Evaluation counts of every shipped policy and baseline on fixed seeds: a refactor's check.

A change that should not change behaviour must leave this file's output
equal: run it before and after and compare the JSONs (``a == b``). It flies straight, MVP,
straight + MAF-Net and the shipped policies on paper-n8 and stress-n8 (30 runs, seed 77),
FMT* (10 runs) and ``ddpg_n4`` on paper-n4, and stores each one's aircraft-run counts,
episode counts and distance ratio.

    python experiments/behaviour_check.py --out /tmp/before.json   # before the change
    python experiments/behaviour_check.py --out /tmp/after.json    # after it
    python -c "import json; print(json.load(open('/tmp/before.json')) == json.load(open('/tmp/after.json')))"
"""

from __future__ import annotations

import json
import sys

from _common import behind_filter

from torchrl_maf._text import ArgumentParser
from torchrl_maf.envs import make_config
from torchrl_maf.evaluation import evaluate
from torchrl_maf.evaluation.methods import resolve_method

POLICIES = ("iddpg_maf", "iddpg", "ddpg", "iddpg_maf_h1", "iddpg_maf_h2", "iddpg_maf_h3",
            "iddpg_maf_500", "iddpg_maf_stress", "ddpg_stress")  # fmt: skip


def _entry(res) -> list:
    return [res.counts, res.episode_counts, res.distance_ratio]


def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="experiments/behaviour_check.py", description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="where to write the JSON of counts")
    p.add_argument("--runs", type=int, default=30, help="runs per method and preset (default 30)")
    p.add_argument("--seed", type=int, default=77, help="scenario seed (default 77)")
    args = p.parse_args(argv)
    out, n, seed = {}, args.runs, args.seed
    for preset in ("paper-n8", "stress-n8"):
        cfg = make_config(preset=preset)
        for m in ("straight", "mvp", *(f"policy:{name}" for name in POLICIES)):
            out[f"{preset}/{m}"] = _entry(
                evaluate(resolve_method(m), config=cfg, n_runs=n, seed=seed)
            )
        res = evaluate(behind_filter("straight", "maf"), config=cfg, n_runs=n, seed=seed)
        out[f"{preset}/straight+maf"] = _entry(res)
    cfg = make_config(preset="paper-n4")
    out["paper-n4/fmt"] = _entry(
        evaluate(resolve_method("fmt"), config=cfg, n_runs=max(1, n // 3), seed=seed)
    )
    res = evaluate(resolve_method("policy:ddpg_n4"), config=cfg, n_runs=n, seed=seed)
    out["paper-n4/ddpg_n4"] = _entry(res)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1, sort_keys=True, default=str)
    print(f"{len(out)} entries -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
