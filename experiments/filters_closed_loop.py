"""Closed loop: straight-line flying with each filter in front, on preset paper-n8.

Every aircraft turns toward its exit (clipped to the turn limit; no avoidance of its own);
the filter then changes that action, and the env flies it. 100 scenarios (one run each, all
side by side in one batched env seeded once: the same scenarios and rates as
``torchrl_maf.evaluation.evaluate(..., preset, n_runs=runs, seed=seed)``) are flown to the
end; each aircraft ends in one outcome. It also traces where the losses come from. Prints
the markdown tables of docs/results/filters.md.

    python experiments/filters_closed_loop.py                  # 100 runs, seed 0, all filters
    python experiments/filters_closed_loop.py --runs 20 --filters identity,maf
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch
from storm_airspace import Outcome
from tensordict.nn import TensorDictSequential

from torchrl_maf import keys
from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.filters import FILTERS, bin_window, filter_targets, make_filter
from torchrl_maf.filters.geometry import heading_deg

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
    cfg = env.config
    filt = make_filter(filter_name, config=cfg)
    policy = TensorDictSequential(straight_line(cfg), filt)
    E, N = runs, cfg.n_aircraft
    # per aircraft: decisions, decisions the filter changed, decisions in the last 5 with no
    # safe bin within the turn limit, and whether the last flown candidate bin was safe
    n_dec = np.zeros((E, N), int)
    n_chg = np.zeros((E, N), int)
    recent_nosafe = np.zeros((E, N, 5), bool)
    last_safe = np.zeros((E, N), bool)
    td = env.reset()
    t0 = time.perf_counter()
    with torch.no_grad():
        while not env.all_done:
            td = policy(td)
            act = td[keys.ACTIVE].reshape(E, N).numpy().astype(bool)
            a, raw = td["agents", "action"], td["agents", "action_raw"].clamp(-1, 1)
            w = bin_window(
                heading_deg(td["agents", "observation"]),
                td["agents", "action_mask"],
                cfg.max_turn_deg,
            )
            tg = filter_targets(a, w, margin=0.0)
            chg = ((a - raw).abs() > 1e-3)[..., 0].numpy()
            n_dec += act
            n_chg += act & chg
            recent_nosafe = np.where(
                act[..., None],
                np.concatenate([recent_nosafe[..., 1:], (~tg.has_safe).numpy()], -1),
                recent_nosafe,
            )
            last_safe = np.where(act, (tg.cls[..., 0] > 0).numpy(), last_safe)
            td = env.step(td)["next"]
    wall = time.perf_counter() - t0
    m = env.metrics()
    oc = m["outcome"]
    reached = oc == Outcome.REACHED
    # as torchrl_maf.evaluation: the sim ends a flight within exit_radius_nm of the exit
    ratio = (m["flown_nm"] / np.maximum(m["straight_nm"] - cfg.exit_radius_nm, 1e-9))[reached]
    los = (oc == Outcome.AIRCRAFT_LOS) | (oc == Outcome.STORM_LOS)
    left = oc == Outcome.LEFT_AIRSPACE
    d_exit = np.hypot(*(env.exits - env.positions).transpose(2, 0, 1))
    f = lambda x: float(x.mean())  # noqa: E731
    return {
        "filter": filter_name,
        "runs": runs,
        "aircraft": int(oc.size),
        "reached": f(reached),
        "aircraft_los": f(oc == Outcome.AIRCRAFT_LOS),
        "storm_los": f(oc == Outcome.STORM_LOS),
        "left": f(left),
        "timeout": f(oc == Outcome.TIMEOUT),
        "distance_ratio_mean": float(ratio.mean()),
        "distance_ratio_sd": float(ratio.std()),
        "changed_decisions": float(n_chg.sum() / max(n_dec.sum(), 1)),
        "wall_s": wall,
        # where the losses come from (counts of aircraft)
        "los": int(los.sum()),
        "los_before_any_decision": int((los & (n_dec == 0)).sum()),
        "los_no_safe_bin_in_last5": int((los & (n_dec > 0) & recent_nosafe.any(-1)).sum()),
        "los_after_safe_decision": int(
            (los & (n_dec > 0) & ~recent_nosafe.any(-1) & last_safe).sum()
        ),
        "left_changed_share": float((n_chg[left] / np.maximum(n_dec[left], 1)).mean())
        if left.any()
        else float("nan"),
        "others_changed_share": float((n_chg[~left] / np.maximum(n_dec[~left], 1)).mean()),
        "left_exit_distance_median_nm": float(np.median(d_exit[left]))
        if left.any()
        else float("nan"),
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
    print()
    print(
        "| filter | LOS aircraft | before any decision | no safe bin in last 5 decisions | "
        "after a decision the mask called safe | other | left: decisions changed (others) | "
        "left: median NM to exit |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['filter']} | {r['los']} | {r['los_before_any_decision']} | "
            f"{r['los_no_safe_bin_in_last5']} | {r['los_after_safe_decision']} | "
            f"{r['los'] - r['los_before_any_decision'] - r['los_no_safe_bin_in_last5'] - r['los_after_safe_decision']} | "
            f"{100 * r['left_changed_share']:.0f} % ({100 * r['others_changed_share']:.0f} %) | "
            f"{r['left_exit_distance_median_nm']:.0f} |"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
