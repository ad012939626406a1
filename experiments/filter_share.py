"""How much of a policy's flying is the filter's: decisions it changes, and how often the
mask leaves a desired heading at all.

For each method (a shipped policy name or policy.pt path, or ``straight+maf``), flies
``--runs`` scenarios of ``--preset`` (seed ``--seed``) and counts, over the decisions of
active aircraft: the share the filter moved by more than ``--tol`` (action units, 1 = 30 deg),
and the share with at least one desired bin in the mask. Where a desired bin exists,
straight-to-exit is already what the filter steers to; the learner's own choices matter in
the rest.

    python experiments/filter_share.py iddpg_maf straight+maf --preset paper-n8 --runs 100
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from _common import behind_filter
from storm_airspace import Outcome, preset_config

from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.policies import POLICY_DIR, load_policy


def share(make_policy, cfg, *, runs: int, seed: int, tol: float) -> dict:
    env = StormAirspaceEnv(cfg, num_envs=runs, seed=seed)
    td = env.reset()
    policy = make_policy(env)
    changed = desired = total = 0
    with torch.no_grad():
        while not env.all_done:
            active = td["agents", "active"].squeeze(-1)
            out = policy(td)
            a, raw = out["agents", "action"].squeeze(-1), out["agents", "action_raw"].squeeze(-1)
            changed += int(((a - raw).abs() > tol)[active].sum())
            desired += int((td["agents", "action_mask"] == 1).any(-1)[active].sum())
            total += int(active.sum())
            td = env.step(out)["next"]
    o = env.outcomes()
    return {
        "filter_changed": changed / total,
        "desired_available": desired / total,
        "reached": float((o == Outcome.REACHED).mean()),
        "timeout": float((o == Outcome.TIMEOUT).mean()),
        "decisions": total,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("methods", nargs="+", help="policy names, policy.pt paths, METHOD+FILTER")
    ap.add_argument("--preset", default="paper-n8")
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--tol", type=float, default=0.05)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = preset_config(args.preset)
    print("| method | decisions | filter changed | desired bin available | reached | timeout |")
    print("|---|---|---|---|---|---|")
    for m in args.methods:
        if "+" in m:
            make = behind_filter(*m.split("+", 1))
        else:
            path = Path(m) if m.endswith(".pt") else POLICY_DIR / f"{m}.pt"
            make = lambda env, path=path: load_policy(path, config=env.config)  # noqa: E731
        r = share(make, cfg, runs=args.runs, seed=args.seed, tol=args.tol)
        print(
            f"| {m} | {r['decisions']} | {r['filter_changed']:.1%} | "
            f"{r['desired_available']:.1%} | {r['reached']:.1%} | {r['timeout']:.1%} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
