"""torchrl-maf fly-bluesky: fly evaluation methods in BlueSky and in our simulator, side by side.

Example::

    torchrl-maf fly-bluesky --methods policy:iddpg_maf,straight --preset paper-n8 --runs 20

For each method (the names of ``torchrl-maf evaluate``: ``straight``, ``mvp``,
``policy:NAME``, ``policy:FILE``), the same scenarios of ``--preset`` and ``--seed`` are flown
twice through :func:`torchrl_maf.bluesky.driver.fly_in_bluesky`: in BlueSky (the box centred
at ``--ref-lat``/``--ref-lon``), and with our own kinematics in the same loop (the control,
which gives ``torchrl-maf evaluate``'s counts). It prints the per-aircraft rates of both with
95 % Wilson intervals and how many aircraft end the same way; ``--out`` writes them as JSON.
Needs bluesky-simulator (the ``bluesky`` extra); sigma must be 0.
"""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import numpy as np
from storm_airspace.bluesky import preset_scenarios

from torchrl_maf._text import ArgumentParser, plain
from torchrl_maf.bluesky.driver import BlueSkyUnavailable, FlatTraffic, fly_in_bluesky
from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.evaluation import OUTCOME_KEYS, wilson_interval
from torchrl_maf.evaluation.methods import resolve_method

__all__ = ["main"]


def _rates(outcome: np.ndarray) -> dict:
    n = int(outcome.size)
    out = {}
    for key, code in OUTCOME_KEYS.items():
        k = int((outcome == code).sum())
        lo, hi = wilson_interval(k, n)
        out[key] = {"count": k, "rate": k / n, "ci_low": lo, "ci_high": hi}
    return out


def _parser() -> ArgumentParser:
    p = ArgumentParser(prog="torchrl-maf fly-bluesky", description=plain(__doc__, first_line=True))
    p.add_argument("--methods", default="policy:iddpg_maf", help="comma-separated method names")
    p.add_argument("--preset", default="paper-n8")
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ref-lat", type=float, default=0.0, help="latitude of the box centre")
    p.add_argument("--ref-lon", type=float, default=0.0, help="longitude of the box centre")
    p.add_argument("--out", default=None, help="write the rates as JSON here")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.runs < 1:
            raise ValueError(f"--runs={args.runs} is invalid: expected an integer >= 1")
        cfg, scenarios = preset_scenarios(args.preset, args.seed, args.runs)
        factories = {m: resolve_method(m) for m in args.methods.split(",") if m}
        if not factories:
            raise ValueError("--methods is empty: name at least one method")
        warnings.filterwarnings("ignore", category=PendingDeprecationWarning)  # BlueSky's
        results = {}
        for name, factory in factories.items():
            policy = factory(StormAirspaceEnv(cfg, num_envs=args.runs, seed=args.seed))
            blue = fly_in_bluesky(policy, scenarios, cfg, ref_lat=args.ref_lat,
                                  ref_lon=args.ref_lon)  # fmt: skip
            policy = factory(StormAirspaceEnv(cfg, num_envs=args.runs, seed=args.seed))
            ours = fly_in_bluesky(policy, scenarios, cfg, traffic=FlatTraffic(scenarios, cfg))
            o_b, o_o = blue.metrics["outcome"], ours.metrics["outcome"]
            results[name] = {
                "ours": _rates(o_o),
                "bluesky": _rates(o_b),
                "same_outcome": int((o_b == o_o).sum()),
                "aircraft_runs": int(o_b.size),
                "sync_error_nm": blue.sync_error_nm,
                "turn_error_deg": blue.turn_error_deg,
            }
    except BlueSkyUnavailable as err:
        print(f"torchrl-maf fly-bluesky: {err}", file=sys.stderr)
        return 2
    except (ValueError, OSError) as err:
        print(f"torchrl-maf fly-bluesky: {' '.join(str(err).split())}", file=sys.stderr)
        return 2
    print(f"{args.preset}, {args.runs} runs of seed {args.seed}, box at "
          f"{args.ref_lat:g} N {args.ref_lon:g} E; per aircraft, % [95 % interval]")  # fmt: skip
    for name, r in results.items():
        for side in ("ours", "bluesky"):
            cells = "  ".join(
                f"{k} {100 * v['rate']:.1f} [{100 * v['ci_low']:.1f}, {100 * v['ci_high']:.1f}]"
                for k, v in r[side].items()
                if k in ("reached", "aircraft_los", "storm_los")
            )
            print(f"  {name:<22} {side:<8} {cells}")
        print(f"  {'':<22} same outcome {r['same_outcome']} of {r['aircraft_runs']} aircraft; "
              f"largest gap {r['sync_error_nm']:.4f} NM")  # fmt: skip
    if args.out:
        out = {"preset": args.preset, "runs": args.runs, "seed": args.seed,
               "ref_lat": args.ref_lat, "ref_lon": args.ref_lon, "methods": results}  # fmt: skip
        path = Path(args.out)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(out, indent=1) + "\n")
        print(f"  wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
