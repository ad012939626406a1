"""Why aircraft fail: the last decision before each non-reaching outcome of a policy.

Flies a policy (a shipped name or a policy file) on held-out scenarios and, for every
aircraft that did not reach its exit, looks at the decision it took in the step that ended
it: was any bin of the mask safe, was a safe bin reachable within one step's turn, did the
filter change the raw action, how far from the boundary did it end. This is the diagnosis
behind the mask and filter changes in docs/results/training.md.

    python experiments/failure_modes.py iddpg_maf --runs 100 --seed 2026
    python experiments/failure_modes.py runs/x/policy.pt --set mask_boundary=false --no-escape
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch
from _common import add_set_argument, parse_overrides

import torchrl_maf
from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.filters import bin_window
from torchrl_maf.filters.geometry import heading_deg
from torchrl_maf.policies import load_policy

NAMES = {1: "reached", 2: "aircraft_los", 3: "storm_los", 4: "left", 5: "timeout"}


def diagnose(policy, config: dict, *, runs: int, seed: int) -> dict:
    env = StormAirspaceEnv(config, num_envs=runs, seed=seed)
    sim = env.sim
    W, H = sim.cfg.size_nm
    td = env.reset()
    last: dict[tuple[int, int], dict] = {}
    # steps in a row with no safe bin in reach, and whether the mask showed one elsewhere then
    stuck = np.zeros(sim.outcome.shape, int)
    elsewhere = np.zeros(sim.outcome.shape, bool)
    # per aircraft: steps flown, steps with no desired bin (the exit cone closed), steps with
    # a storm over its exit (exit point within 2 NM of the ellipse), the turn history
    flown = np.zeros(sim.outcome.shape, int)
    no_desired = np.zeros(sim.outcome.shape, int)
    exit_blocked = np.zeros(sim.outcome.shape, int)
    turn = np.zeros(sim.outcome.shape)
    turn_lo = np.zeros(sim.outcome.shape)
    turn_hi = np.zeros(sim.outcome.shape)
    with torch.no_grad():
        while not sim.done.all():
            td = policy(td)
            mask = td["agents", "action_mask"]
            h = heading_deg(td["agents", "observation"])
            w = bin_window(h.double(), mask.double(), sim.cfg.max_turn_deg)
            reach_safe = (w.reach & (w.unsafe < 0.5)).any(-1).numpy()
            any_safe = (mask > 0.25).any(-1).numpy()
            changed = (
                (td["agents", "action"] - td["agents", "action_raw"]).abs()[..., 0] > 0.1
            ).numpy()
            act = sim.active.copy()
            flown += act
            no_desired += act & ~(mask > 0.75).any(-1).numpy()
            if sim.S:
                pos = sim.pos
                sim.pos = sim.exit  # the storm distance of the exit points
                exit_blocked += act & (sim._storm_dist().min(-1) < 2.0)
                sim.pos = pos
            hdg0 = sim.hdg.copy()
            free = reach_safe | ~sim.active  # waiting aircraft have no decision to make
            stuck = np.where(free, 0, stuck + 1)
            elsewhere = np.where(free, False, elsewhere | any_safe)
            before = sim.outcome.copy()
            td = env.step(td)["next"]
            turn += act * np.angle(np.exp(1j * (sim.hdg - hdg0)))
            turn_lo, turn_hi = np.minimum(turn_lo, turn), np.maximum(turn_hi, turn)
            ended = (before == 0) & (sim.outcome != 0)
            for e, i in zip(*np.nonzero(ended), strict=True):
                x, y = sim.pos[e, i]
                last[(e, i)] = {
                    "any_safe": bool(any_safe[e, i]),
                    "reach_safe": bool(reach_safe[e, i]),
                    "changed": bool(changed[e, i]),
                    "edge_nm": float(min(x, W - x, y, H - y)),
                    "age": int(sim.t[e] - sim.entry_step[e, i]),
                    "stuck": int(stuck[e, i]),
                    "elsewhere": bool(elsewhere[e, i]),
                    "no_desired_share": float(no_desired[e, i] / max(1, flown[e, i])),
                    "exit_blocked_share": float(exit_blocked[e, i] / max(1, flown[e, i])),
                    "exit_blocked_at_end": bool(
                        exit_blocked[e, i] and sim.S and _blocked_now(sim, e, i)
                    ),
                    "loop": bool(turn_hi[e, i] - turn_lo[e, i] >= 2 * np.pi),
                    "flown_ratio": float(sim.flown_nm[e, i] / max(sim.straight_nm[e, i], 1e-9)),
                    "dist_to_exit_nm": float(np.hypot(*(sim.pos[e, i] - sim.exit[e, i]))),
                }
    oc = sim.outcome
    out = {"aircraft_runs": int(oc.size), "counts": {}, "last_decision": {}, "by_slack": {}}
    # slack: steps to spare if flown straight (the cap minus entry step minus flight time)
    slack = sim.cfg.episode_steps - sim.entry_step - sim.straight_nm / sim.cfg.step_nm
    for lo, hi in ((-1e9, 10), (10, 20), (20, 30), (30, 45), (45, 1e9)):
        sel = (slack >= lo) & (slack < hi)
        key = f"{max(lo, -99):g}..{min(hi, 999):g}"
        out["by_slack"][key] = {
            "aircraft": int(sel.sum()),
            "reached": round(float((oc[sel] == 1).mean()), 3) if sel.any() else None,
            "timeout": round(float((oc[sel] == 5).mean()), 3) if sel.any() else None,
        }
    for code, name in NAMES.items():
        out["counts"][name] = int((oc == code).sum())
        rows = [v for (e, i), v in last.items() if oc[e, i] == code]
        if code == 1 or not rows:
            continue
        out["last_decision"][name] = {
            "n": len(rows),
            "no_safe_bin": sum(not r["any_safe"] for r in rows),
            "safe_bin_out_of_reach": sum(r["any_safe"] and not r["reach_safe"] for r in rows),
            "filter_changed_action": sum(r["changed"] for r in rows),
            "median_age_steps": float(np.median([r["age"] for r in rows])),
            "median_steps_without_safe_bin_in_reach_before_end": float(
                np.median([r["stuck"] for r in rows])
            ),
            "mask_showed_safe_bins_out_of_reach_meanwhile": sum(
                r["stuck"] > 0 and r["elsewhere"] for r in rows
            ),
            "median_edge_nm": round(float(np.median([r["edge_nm"] for r in rows])), 1),
            "median_share_of_steps_with_no_desired_bin": round(
                float(np.median([r["no_desired_share"] for r in rows])), 2
            ),
            "exit_under_a_storm_at_the_end": sum(r["exit_blocked_at_end"] for r in rows),
            "exit_under_a_storm_for_over_half_the_flight": sum(
                r["exit_blocked_share"] > 0.5 for r in rows
            ),
            "turned_a_full_circle": sum(r["loop"] for r in rows),
            "median_flown_over_straight": round(
                float(np.median([r["flown_ratio"] for r in rows])), 2
            ),
            "median_distance_to_exit_at_end_nm": round(
                float(np.median([r["dist_to_exit_nm"] for r in rows])), 1
            ),
        }
    # the same shares for the aircraft that reached, for comparison
    rows = [v for (e, i), v in last.items() if oc[e, i] == 1]
    if rows:
        out["reached_for_comparison"] = {
            "n": len(rows),
            "median_share_of_steps_with_no_desired_bin": round(
                float(np.median([r["no_desired_share"] for r in rows])), 2
            ),
            "turned_a_full_circle": sum(r["loop"] for r in rows),
            "median_flown_over_straight": round(
                float(np.median([r["flown_ratio"] for r in rows])), 2
            ),
        }
    return out


def _blocked_now(sim, e: int, i: int) -> bool:
    """Whether a storm ellipse is within 2 NM of aircraft ``i``'s exit now (scenario ``e``)."""
    pos = sim.pos
    sim.pos = sim.exit
    d = sim._storm_dist()[e, i].min()
    sim.pos = pos
    return bool(d < 2.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy", help="a shipped policy name or a policy.pt path")
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--seed", type=int, default=2026)
    add_set_argument(ap, "AirspaceConfig overrides of the policy's own env config")
    ap.add_argument("--no-escape", action="store_true", help="turn the filter's escape off")
    ap.add_argument("--json", help="also write the result here")
    args = ap.parse_args()
    torch.set_num_threads(1)
    name = args.policy
    policy = load_policy(name) if name.endswith(".pt") else torchrl_maf.load_pretrained_policy(name)
    config = {**policy.env_config, **parse_overrides(args.set)}
    filt = policy[-1]
    if args.no_escape and hasattr(filt, "escape"):
        filt.escape = False
    res = diagnose(policy, config, runs=args.runs, seed=args.seed)
    res.update(
        policy=name,
        overrides=args.set,
        escape=getattr(filt, "escape", None),
        runs=args.runs,
        seed=args.seed,
    )
    print(json.dumps(res, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
