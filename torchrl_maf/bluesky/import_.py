"""torchrl-maf import-bluesky: a BlueSky ``.scn`` file as a scenario file of ours.

Example::

    torchrl-maf import-bluesky run000.scn --out my_case.yaml
    torchrl-maf evaluate --scenario my_case.yaml --methods straight

Command-line glue only: the transform is :mod:`storm_airspace.bluesky` (no torch).
Reads each aircraft's ``CRE`` (entry, entry step) and its ``ADDWPT`` or ``DEST`` (exit),
through the mapping of docs/bluesky.md (from the file's header when this package wrote it,
else ``--size``, ``--ref-lat``, ``--ref-lon``, ``--dt``). Whatever cannot be mapped is one
line on stderr naming the file and line, exit status 2; so is a file over the limits (16 MiB,
lines of 100 000 characters) or an export cut short (its header and end line give the counts).
What was read is stated: the aircraft, and the commands up to which line.
"""

from __future__ import annotations

import sys
from pathlib import Path

from storm_airspace.bluesky import read_scn, scn_to_scenario

from torchrl_maf._text import ArgumentParser, plain

__all__ = ["main"]


def _parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="torchrl-maf import-bluesky", description=plain(__doc__, first_line=True)
    )
    p.add_argument("scn", help="the BlueSky scenario file (.scn)")
    p.add_argument("--out", required=True, help="the scenario file to write (.yaml, .yml or .json)")
    p.add_argument(
        "--size",
        type=float,
        nargs=2,
        metavar=("W", "H"),
        default=None,
        help="box sides in NM (default: the file's header, else 200 200)",
    )
    p.add_argument("--ref-lat", type=float, default=None, help="latitude of the box centre")
    p.add_argument("--ref-lon", type=float, default=None, help="longitude of the box centre")
    p.add_argument("--dt", type=float, default=None, help="our step length (s), default 12")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    out = Path(args.out)
    try:
        if out.suffix not in (".yaml", ".yml", ".json"):
            raise ValueError(f"--out {args.out!r}: expected a .yaml, .yml or .json file")
        sc = scn_to_scenario(
            args.scn, size_nm=args.size, ref_lat=args.ref_lat, ref_lon=args.ref_lon, dt_s=args.dt
        )
        # what was read, so that a file cut short (without the export's counts) shows
        cmds = read_scn(args.scn)
        out.parent.mkdir(parents=True, exist_ok=True)
        sc.save(out)
    except (ValueError, OSError) as err:
        print(f"torchrl-maf import-bluesky: {' '.join(str(err).split())}", file=sys.stderr)
        return 2
    used = sum(cmd in ("CRE", "CREATE", "ADDWPT", "DEST") for _, _, cmd, _ in cmds)
    print(
        f"{args.scn}: {sc.n_aircraft} aircraft, {sc.size_nm[0]:g} x {sc.size_nm[1]:g} NM -> {out} "
        f"({len(cmds)} commands read, to line {cmds[-1][0]}; {len(cmds) - used} of them not "
        "imported: settings, storm areas, other commands)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
