"""Score methods on one preset under each storm-violation test; per aircraft and per episode.

Measures what choosing a default needs: the same scenarios (one seed) flown
by straight flight, straight flight behind a filter, the planners and shipped policies, once
with each ``storm_test`` (``ellipse``: closer than the buffer to the cell's ellipse;
``circle``: paper Eq. 4, closer than major radius + buffer to its centroid). Policies fly the
preset's config (their observation layout is the preset's: only scenario fields differ).

    python experiments/family_check.py straight straight+maf mvp iddpg_maf \\
        --preset paper-n8 --tests ellipse,circle --runs 300 --seed 2026 \\
        --out docs/results/paper_family/storm_test.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from _common import add_set_argument, behind_filter, outcome_cells, parse_overrides
from storm_airspace import STORM_TESTS, preset_config

from torchrl_maf.evaluation import evaluate
from torchrl_maf.evaluation.methods import resolve_method
from torchrl_maf.policies import POLICY_DIR, list_pretrained, load_policy


def _method(name: str, cfg):
    """A policy or method factory for ``name`` on config ``cfg``."""
    base, _, filt = name.partition("+")
    if base in list_pretrained() or base.endswith(".pt"):
        path = Path(base) if base.endswith(".pt") else POLICY_DIR / f"{base}.pt"
        return load_policy(path, config=cfg)
    return behind_filter(base, filt) if filt else resolve_method(base)


def _episode_cells(res) -> str:
    e = res.episode_rates

    def pct(k):
        r = e[k]
        return f"{100 * r['rate']:.1f} [{100 * r['ci_low']:.1f}, {100 * r['ci_high']:.1f}]"

    return f"{pct('all_reached')} | {pct('any_aircraft_los')} | {pct('any_storm_los')}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("methods", nargs="+", help="straight, mvp, fmt, METHOD+FILTER, policy names")
    ap.add_argument("--preset", default="paper-n8")
    ap.add_argument("--tests", default=",".join(STORM_TESTS), help="storm tests to compare")
    ap.add_argument("--runs", type=int, default=300)
    ap.add_argument("--seed", type=int, default=2026)
    add_set_argument(ap, "other AirspaceConfig fields, e.g. sigma=0.5")
    ap.add_argument("--out", help="JSON file of every result")
    args = ap.parse_args()
    overrides = parse_overrides(args.set)
    torch.set_num_threads(1)
    rows = []
    print(
        "| storm test | method | goal reach | aircraft LOS | storm LOS | left / timeout | ratio "
        "| episodes: all reached | any aircraft LOS | any storm LOS |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for test in args.tests.split(","):
        cfg = preset_config(args.preset, storm_test=test, **overrides)
        for name in args.methods:
            res = evaluate(
                _method(name, cfg), config=cfg, n_runs=args.runs, seed=args.seed, method=name
            )
            res.preset = args.preset
            rows.append({"storm_test": test, **res.to_dict()})
            print(f"| {test} | {name} | {outcome_cells(res)} | {_episode_cells(res)} |", flush=True)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        meta = {"preset": args.preset, "seed": args.seed, "runs": args.runs, "set": overrides}
        out.write_text(json.dumps({**meta, "rows": rows}, indent=1) + "\n")
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
