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
from storm_airspace import FINAL_OUTCOMES, Outcome

import torchrl_maf
from torchrl_maf import keys
from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.filters import bin_window
from torchrl_maf.filters.geometry import heading_deg
from torchrl_maf.policies import load_policy

REACHED = Outcome.REACHED


def diagnose(policy, config: dict, *, runs: int, seed: int) -> dict:
    env = StormAirspaceEnv(config, num_envs=runs, seed=seed)
    cfg = env.config
    W, H = cfg.size_nm
    td = env.reset()
    shape = env.outcomes().shape
    last: dict[tuple[int, int], dict] = {}
    # steps in a row with no safe bin in reach, and whether the mask showed one elsewhere then
    stuck = np.zeros(shape, int)
    elsewhere = np.zeros(shape, bool)
    # per aircraft: steps flown, steps with no desired bin (the exit cone closed), steps with
    # a storm over its exit (exit point within 2 NM of the ellipse), the turn history
    flown = np.zeros(shape, int)
    no_desired = np.zeros(shape, int)
    exit_blocked = np.zeros(shape, int)
    turn = np.zeros(shape)
    turn_lo = np.zeros(shape)
    turn_hi = np.zeros(shape)
    with torch.no_grad():
        while not env.all_done:
            td = policy(td)
            mask = td[keys.ACTION_MASK]
            h = heading_deg(td[keys.OBSERVATION])
            w = bin_window(h.double(), mask.double(), cfg.max_turn_deg)
            reach_safe = (w.reach & (w.unsafe < 0.5)).any(-1).numpy()
            any_safe = (mask > 0.25).any(-1).numpy()
            changed = ((td[keys.ACTION] - td[keys.ACTION_RAW]).abs()[..., 0] > 0.1).numpy()
            act = td[keys.ACTIVE].reshape(shape).numpy().astype(bool)
            flown += act
            no_desired += act & ~(mask > 0.75).any(-1).numpy()
            if cfg.n_storms:
                exit_blocked += act & (env.storm_distance_nm(env.exits).min(-1) < 2.0)
            hdg0 = env.headings_rad
            free = reach_safe | ~act  # waiting aircraft have no decision to make
            stuck = np.where(free, 0, stuck + 1)
            elsewhere = np.where(free, False, elsewhere | any_safe)
            before = env.outcomes()
            td = env.step(td)["next"]
            turn += act * np.angle(np.exp(1j * (env.headings_rad - hdg0)))
            turn_lo, turn_hi = np.minimum(turn_lo, turn), np.maximum(turn_hi, turn)
            now = env.outcomes()
            ended = (before == Outcome.FLYING) & (now != Outcome.FLYING)
            if not ended.any():
                continue
            pos, exits, t, entry = env.positions, env.exits, env.time_steps, env.entry_steps
            m = env.metrics()
            for e, i in zip(*np.nonzero(ended), strict=True):
                x, y = pos[e, i]
                last[(e, i)] = {
                    "any_safe": bool(any_safe[e, i]),
                    "reach_safe": bool(reach_safe[e, i]),
                    "changed": bool(changed[e, i]),
                    "edge_nm": float(min(x, W - x, y, H - y)),
                    "age": int(t[e] - entry[e, i]),
                    "stuck": int(stuck[e, i]),
                    "elsewhere": bool(elsewhere[e, i]),
                    "no_desired_share": float(no_desired[e, i] / max(1, flown[e, i])),
                    "exit_blocked_share": float(exit_blocked[e, i] / max(1, flown[e, i])),
                    "exit_blocked_at_end": bool(
                        exit_blocked[e, i] and cfg.n_storms and _blocked_now(env, e, i)
                    ),
                    "loop": bool(turn_hi[e, i] - turn_lo[e, i] >= 2 * np.pi),
                    "flown_ratio": float(m["flown_nm"][e, i] / max(m["straight_nm"][e, i], 1e-9)),
                    "dist_to_exit_nm": float(np.hypot(*(pos[e, i] - exits[e, i]))),
                }
    oc = env.outcomes()
    out = {"aircraft_runs": int(oc.size), "counts": {}, "last_decision": {}, "by_slack": {}}
    # slack: steps to spare if flown straight (the cap minus entry step minus flight time)
    straight_nm = env.metrics()["straight_nm"]
    slack = cfg.episode_steps - env.entry_steps - straight_nm / cfg.step_nm
    for lo, hi in ((-1e9, 10), (10, 20), (20, 30), (30, 45), (45, 1e9)):
        sel = (slack >= lo) & (slack < hi)
        key = f"{max(lo, -99):g}..{min(hi, 999):g}"
        out["by_slack"][key] = {
            "aircraft": int(sel.sum()),
            "reached": round(float((oc[sel] == REACHED).mean()), 3) if sel.any() else None,
            "timeout": round(float((oc[sel] == Outcome.TIMEOUT).mean()), 3) if sel.any() else None,
        }
    for code in FINAL_OUTCOMES:
        name = code.key
        out["counts"][name] = int((oc == code).sum())
        rows = [v for (e, i), v in last.items() if oc[e, i] == code]
        if code == REACHED or not rows:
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
    rows = [v for (e, i), v in last.items() if oc[e, i] == REACHED]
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


def _blocked_now(env, e: int, i: int) -> bool:
    """Whether a storm ellipse is within 2 NM of aircraft ``i``'s exit now (scenario ``e``)."""
    return bool(env.storm_distance_nm(env.exits)[e, i].min() < 2.0)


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
