"""torchrl-maf export-bluesky: the scenarios of a preset and seed as BlueSky ``.scn`` files.

Example::

    torchrl-maf export-bluesky --preset paper-n8 --seed 0 --runs 10 --out bluesky_scn

Command-line glue only: the transforms are :mod:`storm_airspace.bluesky` (no torch).
Writes ``<preset>__seed<S>__run<NNN>.scn`` per run (the scenarios ``torchrl-maf evaluate
--presets P --seed S --runs R`` flies) and ``manifest.json`` (mapping, settings, preset, seed,
files). See docs/bluesky.md. Argument mistakes are one line on stderr and exit status 2.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from storm_airspace import PRESETS, parse_overrides
from storm_airspace.bluesky import (
    FLIGHT_LEVEL,
    REF_LAT,
    REF_LON,
    LatLonMapping,
    bank_for_turn_deg,
    preset_scenarios,
    tas_to_cas_kt,
    write_scn,
)

from torchrl_maf._text import ArgumentParser, plain

__all__ = ["main"]


def _parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="torchrl-maf export-bluesky", description=plain(__doc__, first_line=True)
    )
    p.add_argument("--preset", default="paper-n8", help=f"one of {sorted(PRESETS)}")
    p.add_argument("--seed", type=int, default=0, help="seed of the scenario draws (as evaluate)")
    p.add_argument("--runs", type=int, default=10, help="number of scenarios, one .scn each")
    p.add_argument("--out", default="bluesky_scn", help="output folder")
    p.add_argument("--ref-lat", type=float, default=REF_LAT, help="latitude of the box centre")
    p.add_argument("--ref-lon", type=float, default=REF_LON, help="longitude of the box centre")
    p.add_argument("--actype", default="B744", help="BlueSky aircraft type")
    p.add_argument("--dtlook", type=float, default=300.0, help="DTLOOK look-ahead (s)")
    p.add_argument("--asas", default="OFF", help="ASAS (detection) method: OFF, ON, ...")
    p.add_argument("--reso", default="OFF", help="RESO (resolution) method: OFF, MVP, ...")
    p.add_argument("--no-storms", action="store_true", help="leave the storm areas out")
    p.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="FIELD=VALUE",
        help="AirspaceConfig fields on top of the preset (as evaluate --set)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.preset not in PRESETS:
            raise ValueError(f"unknown preset {args.preset!r}; allowed: {sorted(PRESETS)}")
        if args.runs < 1:
            raise ValueError(f"--runs={args.runs} is invalid: expected an integer >= 1")
        if args.seed < 0:
            raise ValueError(f"--seed={args.seed} is invalid: expected an integer >= 0")
        if not args.dtlook > 0:
            raise ValueError(f"--dtlook={args.dtlook} is invalid: expected a number > 0")
        overrides = parse_overrides(args.set)
        cfg, scenarios = preset_scenarios(args.preset, args.seed, args.runs, **overrides)
        mapping = LatLonMapping(cfg.size_nm, args.ref_lat, args.ref_lon)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        files = []
        for run, sc in enumerate(scenarios):
            name = f"{args.preset}__seed{args.seed}__run{run:03d}.scn"
            write_scn(
                sc,
                out / name,
                cfg,
                ref_lat=args.ref_lat,
                ref_lon=args.ref_lon,
                actype=args.actype,
                lookahead_s=args.dtlook,
                asas=args.asas.upper(),
                reso=args.reso.upper(),
                storms=not args.no_storms,
                meta={"preset": args.preset, "seed": args.seed, "run": run},
            )
            files.append(name)
    except (ValueError, OSError) as err:
        print(f"torchrl-maf export-bluesky: {' '.join(str(err).split())}", file=sys.stderr)
        return 2
    alt_ft = FLIGHT_LEVEL * 100.0
    manifest = {
        "preset": args.preset,
        "seed": args.seed,
        "runs": args.runs,
        "overrides": {k: list(v) if isinstance(v, tuple) else v for k, v in overrides.items()},
        "mapping": mapping.to_dict(),
        "settings": {
            "dt_s": cfg.dt_s,
            "speed_tas_kt": cfg.speed_kt,
            "altitude": f"FL{FLIGHT_LEVEL}",
            "speed_cas_kt": round(tas_to_cas_kt(cfg.speed_kt, alt_ft), 2),
            "bank_deg": round(bank_for_turn_deg(cfg.max_turn_deg, cfg.dt_s, cfg.speed_kt), 3),
            "zoner_nm": cfg.separation_nm,
            "dtlook_s": args.dtlook,
            "asas": args.asas.upper(),
            "reso": args.reso.upper(),
            "storm_update_steps": cfg.storm_update_steps,
            "storms": not args.no_storms,
            "actype": args.actype,
        },
        "files": files,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    print(f"wrote {len(files)} BlueSky scenario(s) and manifest.json -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
