"""Cross-checks against BlueSky on more runs than the tests fly.

Straight flight without storms (which pairs lose separation, and when) and MVP at BlueSky's
first conflict detection (commanded tracks, heading-only), on paper-n8 scenarios, with the
box centred at 0 N 0 E (the near-isometric mapping) and at 52 N 4 E (the export's default);
the MVP check also with BlueSky's 10 m head-on guard in our MVP. Needs bluesky-simulator.

    python experiments/bluesky_crosscheck.py --runs 100 --seed 0 \\
        --out docs/results/bluesky_crosscheck.json
"""

from __future__ import annotations

import functools
import json
import platform
import sys
import time
import warnings
from pathlib import Path

from storm_airspace.bluesky import preset_scenarios

import torchrl_maf
from torchrl_maf._text import ArgumentParser
from torchrl_maf.bluesky.crosscheck import mvp_crosscheck, our_mvp_heading, straight_crosscheck
from torchrl_maf.bluesky.driver import start_bluesky
from torchrl_maf.planners import mvp


def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="experiments/bluesky_crosscheck.py", description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="paper-n8")
    p.add_argument("--runs", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="docs/results/bluesky_crosscheck.json")
    args = p.parse_args(argv)
    warnings.filterwarnings("ignore", category=PendingDeprecationWarning)  # BlueSky's matrices
    bs = start_bluesky()
    cfg, scs = preset_scenarios(args.preset, args.seed, args.runs)
    out = {
        "command": "python experiments/bluesky_crosscheck.py " + " ".join(sys.argv[1:]),
        "preset": args.preset,
        "seed": args.seed,
        "runs": args.runs,
        "bluesky": getattr(bs, "__version__", None) or _dist_version(),
        "version": torchrl_maf.__version__,
        "machine": platform.machine(),
        "straight": {},
        "mvp": {},
    }
    for name, (lat, lon) in {"ref_0N_0E": (0.0, 0.0), "ref_52N_4E": (52.0, 4.0)}.items():
        tic = time.perf_counter()
        s = straight_crosscheck(scs, cfg, ref_lat=lat, ref_lon=lon).summary()
        s["wall_s"] = round(time.perf_counter() - tic, 1)
        out["straight"][name] = s
        print(name, "straight", {k: s[k] for k in ("agreement", "los_pairs_both",
              "los_pairs_either", "first_step_diff_max", "max_position_gap_nm")})  # fmt: skip
        tic = time.perf_counter()
        check = mvp_crosscheck(scs, cfg, our_mvp_heading, ref_lat=lat, ref_lon=lon)
        m = check.summary()
        m["wall_s"] = round(time.perf_counter() - tic, 1)
        m["over_0_5_deg"] = [r for r in check.rows if abs(r["diff_deg"]) > 0.5]
        out["mvp"][name] = m
        print(name, "mvp", {k: m[k] for k in ("aircraft", "within_0_5_deg", "diff_deg_max",
              "head_on_guard_aircraft")})  # fmt: skip
    # our MVP with BlueSky's head-on guard (10 m): the one difference left
    guarded = functools.partial(our_mvp_heading, head_on_guard_nm=mvp.BLUESKY_HEAD_ON_NM)
    check = mvp_crosscheck(scs, cfg, guarded)
    m = check.summary()
    m["over_0_5_deg"] = [r for r in check.rows if abs(r["diff_deg"]) > 0.5]
    out["mvp"]["ref_0N_0E_bluesky_head_on_guard"] = m
    print("guard 10 m", {k: m[k] for k in ("aircraft", "within_0_5_deg", "diff_deg_max")})
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1, default=float) + "\n")
    print(f"wrote {path}")
    return 0


def _dist_version() -> str | None:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("bluesky-simulator")
    except PackageNotFoundError:
        return None


if __name__ == "__main__":
    sys.exit(main())
