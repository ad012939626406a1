"""The shipped ``iddpg_maf`` (actor and MAF-Net filter) flown in BlueSky.

The same scenarios (``--preset``, ``--seed``, ``--runs``: the ones ``torchrl-maf evaluate``
flies) three ways: in our simulator (``torchrl_maf.evaluation.evaluate``), in BlueSky through
:func:`torchrl_maf.bluesky.driver.fly_in_bluesky` (box centred at 0 N 0 E), and through the
same driver with our own kinematics (``FlatTraffic``, the control: it must give evaluate's
counts). Rates with 95 % Wilson intervals; per-aircraft agreement of BlueSky's outcomes
with ours. Needs bluesky-simulator.

    python experiments/bluesky_policy.py --runs 100 --seed 0 --out docs/results/bluesky_policy.json
"""

from __future__ import annotations

import json
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from storm_airspace import Outcome
from storm_airspace.bluesky import preset_scenarios

import torchrl_maf
from torchrl_maf._text import ArgumentParser
from torchrl_maf.bluesky.driver import FlatTraffic, fly_in_bluesky, start_bluesky
from torchrl_maf.evaluation import OUTCOME_KEYS, evaluate, wilson_interval
from torchrl_maf.policies import load_pretrained_policy

RATES = ("reached", "aircraft_los", "storm_los", "left_airspace", "timeout")


def _rates(counts: dict, n: int) -> dict:
    out = {}
    for k in RATES:
        lo, hi = wilson_interval(counts[k], n)
        out[k] = {"count": counts[k], "rate": counts[k] / n, "ci_low": lo, "ci_high": hi}
    return out


def _counts(outcome: np.ndarray) -> dict:
    return {k: int((outcome == code).sum()) for k, code in OUTCOME_KEYS.items()}


def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="experiments/bluesky_policy.py", description=__doc__.split("\n")[0])
    p.add_argument("--policy", default="iddpg_maf")
    p.add_argument("--preset", default="paper-n8")
    p.add_argument("--runs", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ref-lat", type=float, default=0.0)
    p.add_argument("--ref-lon", type=float, default=0.0)
    p.add_argument("--out", default="docs/results/bluesky_policy.json")
    args = p.parse_args(argv)
    warnings.filterwarnings("ignore", category=PendingDeprecationWarning)  # BlueSky's matrices
    start_bluesky()
    cfg, scs = preset_scenarios(args.preset, args.seed, args.runs)
    policy = load_pretrained_policy(args.policy, config=cfg)
    n = args.runs * cfg.n_aircraft

    tic = time.perf_counter()
    res = evaluate(policy, preset=args.preset, n_runs=args.runs, seed=args.seed)
    t_ours = time.perf_counter() - tic
    control = fly_in_bluesky(policy, scs, cfg, traffic=FlatTraffic(scs, cfg))
    blue = fly_in_bluesky(policy, scs, cfg, ref_lat=args.ref_lat, ref_lon=args.ref_lon)
    o_b, o_c = blue.metrics["outcome"], control.metrics["outcome"]
    if _counts(o_c) != res.counts:
        raise SystemExit(f"the control {_counts(o_c)} differs from evaluate {res.counts}")
    same = o_b == o_c
    moved = {
        f"{Outcome(int(a)).key}->{Outcome(int(b)).key}": int(((o_c == a) & (o_b == b)).sum())
        for a in np.unique(o_c)
        for b in np.unique(o_b)
        if a != b and ((o_c == a) & (o_b == b)).any()
    }
    out = {
        "command": "python experiments/bluesky_policy.py " + " ".join(sys.argv[1:]),
        "policy": args.policy,
        "preset": args.preset,
        "seed": args.seed,
        "runs": args.runs,
        "aircraft_runs": n,
        "ref_lat": args.ref_lat,
        "ref_lon": args.ref_lon,
        "ours": {"rates": _rates(res.counts, n), "wall_s": round(t_ours, 1)},
        "bluesky": {
            "rates": _rates(_counts(o_b), n),
            "wall_s": round(blue.wall_s, 1),
            "sync_error_nm": blue.sync_error_nm,
            "turn_error_deg": blue.turn_error_deg,
            "steps": blue.steps,
        },
        "control_flat_traffic_equals_evaluate": True,
        "per_aircraft": {
            "same_outcome": int(same.sum()),
            "same_outcome_rate": float(same.mean()),
            "runs_all_same": int(same.all(-1).sum()),
            "changed (ours->bluesky)": moved,
        },
        "version": torchrl_maf.__version__,
        "machine": platform.machine(),
    }
    for side in ("ours", "bluesky"):
        r = out[side]["rates"]
        print(side, {k: f"{100 * v['rate']:.1f} [{100 * v['ci_low']:.1f}, {100 * v['ci_high']:.1f}]"
                     for k, v in r.items()})  # fmt: skip
    print(
        "per aircraft", out["per_aircraft"], "sync", blue.sync_error_nm, "turn", blue.turn_error_deg
    )
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
