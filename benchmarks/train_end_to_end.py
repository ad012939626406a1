"""Summarise benchmarks/train_end_to_end.sh: per variant and round, the median seconds per
iteration, updates/s and env frames/s of iterations 4 to 10, and whether the training
columns equal the old tree's of the same round."""

import csv
import glob
import os
import statistics
import sys

out = sys.argv[1]
runs = {}
for d in sorted(glob.glob(os.path.join(out, "*_[0-9]*"))):
    if os.path.isdir(d) and os.path.exists(os.path.join(d, "progress.csv")):
        name, r = os.path.basename(d).rsplit("_", 1)
        runs.setdefault(name, {})[r] = list(csv.DictReader(open(os.path.join(d, "progress.csv"))))
timing = {"wall_s", "fps", "ups"}
for name, rounds in runs.items():
    cells = []
    for r, rows in sorted(rounds.items()):
        wall = [float(x["wall_s"]) for x in rows]
        it = statistics.median([b - a for a, b in zip(wall, wall[1:], strict=False)][2:])
        ups = statistics.median(float(x["ups"]) for x in rows[3:])
        fps = statistics.median(float(x["fps"]) for x in rows[3:])
        old = runs.get("old", {}).get(r)
        same = (
            ""
            if old is None or name == "old"
            else (
                " same"
                if all(
                    a[k] == b[k]
                    for a, b in zip(old, rows, strict=False)
                    for k in a
                    if k not in timing
                )
                else " differs"
            )
        )
        cells.append(f"round {r}: {it:.2f} s, {ups:.1f} ups, {fps:.0f} fps{same}")
    print(f"{name:9s} " + "; ".join(cells))
