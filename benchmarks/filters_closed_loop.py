"""Closed loop: straight-line flying with each filter in front, on preset paper-n8.

Every aircraft turns toward its exit (clipped to the turn limit; no avoidance of its own);
the filter then changes that action, and the env flies it. 100 scenarios (one run each, all
side by side in one batched env seeded once) are flown to the end; each aircraft ends in one
outcome. Prints the markdown table of docs/results/filters.md.

    python benchmarks/filters_closed_loop.py                  # 100 runs, seed 0, all filters
    python benchmarks/filters_closed_loop.py --runs 20 --filters identity,maf
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch
from tensordict.nn import TensorDictSequential

from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.filters import FILTERS, make_filter

try:  # the evaluation helper's baseline, if installed
    from torchrl_maf.planners import StraightLinePolicy
except ImportError:  # pragma: no cover - a local rule with the same behaviour
    StraightLinePolicy = None


def straight_line(config):
    if StraightLinePolicy is not None:
        return StraightLinePolicy(config=config)
    from storm_airspace import obs_layout
    from tensordict.nn import TensorDictModule

    sl = obs_layout(config)["exit_bearing_rel"]
    turn = np.deg2rad(config.max_turn_deg)

    def rule(obs):
        rel = obs[..., sl]
        return (torch.atan2(rel[..., 0:1], rel[..., 1:2]) / turn).clamp(-1, 1)

    return TensorDictModule(
        rule, in_keys=[("agents", "observation")], out_keys=[("agents", "action")]
    )


def fly(filter_name: str, *, runs: int, seed: int, preset: str) -> dict:
    env = StormAirspaceEnv(preset=preset, num_envs=runs, seed=seed)
    filt = make_filter(filter_name, config=env.config)
    policy = TensorDictSequential(straight_line(env.config), filt)
    td = env.reset()
    changed, decisions = 0.0, 0
    t0 = time.perf_counter()
    with torch.no_grad():
        while not env.sim.done.all():
            td = policy(td)
            act = td["agents", "active"][..., 0]
            diff = (td["agents", "action"] - td["agents", "action_raw"].clamp(-1, 1)).abs()[..., 0]
            changed += float((diff[act] > 1e-3).sum())
            decisions += int(act.sum())
            td = env.step(td)["next"]
    wall = time.perf_counter() - t0
    m = env.sim.metrics()
    oc = m["outcome"].reshape(-1)
    n = oc.size
    reached = m["outcome"] == 1
    ratio = (m["flown_nm"] / m["straight_nm"])[reached]
    return {
        "filter": filter_name,
        "runs": runs,
        "aircraft": int(n),
        "reached": float((oc == 1).mean()),
        "aircraft_los": float((oc == 2).mean()),
        "storm_los": float((oc == 3).mean()),
        "left": float((oc == 4).mean()),
        "timeout": float((oc == 5).mean()),
        "distance_ratio_mean": float(ratio.mean()),
        "distance_ratio_sd": float(ratio.std()),
        "changed_decisions": changed / max(decisions, 1),
        "wall_s": wall,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--runs", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--preset", default="paper-n8")
    p.add_argument("--filters", default="identity,projection,maf_full,maf_h1,maf_h2,maf_h3")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    names = [n for n in args.filters.split(",") if n]
    bad = [n for n in names if n not in FILTERS]
    if bad:
        p.error(f"unknown filter(s) {bad}; allowed: {sorted(FILTERS)}")
    rows = [fly(n, runs=args.runs, seed=args.seed, preset=args.preset) for n in names]
    print(
        f"straight-line flying + filter, preset {args.preset}, {args.runs} runs, seed {args.seed}"
    )
    print(
        "| filter | reached | aircraft LOS | storm LOS | total LOS | left / timeout | "
        "distance ratio (reached) | decisions changed |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['filter']} | {100 * r['reached']:.1f} % | {100 * r['aircraft_los']:.1f} % | "
            f"{100 * r['storm_los']:.1f} % | {100 * (r['aircraft_los'] + r['storm_los']):.1f} % | "
            f"{100 * r['left']:.1f} / {100 * r['timeout']:.1f} % | "
            f"{r['distance_ratio_mean']:.3f} +- {r['distance_ratio_sd']:.3f} | "
            f"{100 * r['changed_decisions']:.1f} % |"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
