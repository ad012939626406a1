"""Learned variants against the reference rules on held-out runs, paired run by run.

Flies every method (references and each training seed of each variant) on the same runs
(default: paper-n8, 300 runs of seed 4242, a seed nothing was trained or tuned on), writes one
result JSON per method, and prints a Markdown table: each method's rates with 95 % Wilson
intervals, and its goal reach minus that of each reference on the same runs with a 95 %
bootstrap interval over runs (torchrl_maf.evaluation.paired_difference). A variant's row
gives the median of its seeds.

    python experiments/learning_eval.py --refs straight+maf,safe-bin+maf \\
        --variant "IDDPG-RR=policy:runs/rr_s0,policy:runs/rr_s1,policy:runs/rr_s2" \\
        --out docs/results/learning/paper-n8
"""

from __future__ import annotations

import statistics
import sys
from pathlib import Path

from torchrl_maf._text import ArgumentParser
from torchrl_maf.evaluation import EvaluationResult, evaluate, paired_difference
from torchrl_maf.evaluation.methods import resolve_method


def _file(out: Path, method: str) -> Path:
    safe = "".join(c if c.isalnum() or c in "._-" else "-" for c in method).strip("-")
    return out / f"{safe[-120:]}.json"


def _run(method: str, args, out: Path) -> EvaluationResult:
    path = _file(out, method)
    if path.is_file() and not args.again:
        res = EvaluationResult.load(path)
        if (res.seed, res.n_runs, res.preset) == (args.seed, args.runs, args.preset):
            return res
    res = evaluate(
        resolve_method(method),
        preset=args.preset,
        n_runs=args.runs,
        seed=args.seed,
        method=method,
        record_runs=(),
    )
    res.save(path)
    return res


def _pct(res: EvaluationResult, key: str) -> str:
    r = res.rates[key]
    return f"{100 * r['rate']:.1f} [{100 * r['ci_low']:.1f}, {100 * r['ci_high']:.1f}]"


def _diff(d: dict) -> str:
    return f"{100 * d['diff']:+.1f} [{100 * d['ci_low']:+.1f}, {100 * d['ci_high']:+.1f}]"


def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="experiments/learning_eval.py", description=__doc__.split("\n")[0])
    p.add_argument("--refs", default="straight+maf,safe-bin+maf", help="reference methods")
    p.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="LABEL=M1,M2,...",
        help="a learned variant: its label and one method per training seed (repeatable)",
    )
    p.add_argument("--preset", default="paper-n8")
    p.add_argument("--runs", type=int, default=300)
    p.add_argument("--seed", type=int, default=4242)
    p.add_argument("--out", required=True, help="folder of the result JSONs")
    p.add_argument("--again", action="store_true", help="re-fly methods whose JSON exists")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    refs = {m: _run(m, args, out) for m in args.refs.split(",") if m}
    head = "| method | goal reach | aircraft LOS | storm LOS | left | timeout | " + " | ".join(
        f"reach vs {m}" for m in refs
    )
    print(f"{args.preset}, {args.runs} runs of seed {args.seed} (% of aircraft-runs)\n")
    print(head + " |")
    print("|" + "---|" * (6 + len(refs)))

    def row(label: str, res: EvaluationResult) -> list[dict]:
        diffs = [paired_difference(res, r) for r in refs.values()]
        n = res.n_runs * res.n_aircraft
        tail = [f"{100 * res.counts[k] / n:.1f}" for k in ("left_airspace", "timeout")]
        cells = [_pct(res, k) for k in ("reached", "aircraft_los", "storm_los")]
        print(f"| {label} | " + " | ".join(cells + tail + [_diff(d) for d in diffs]) + " |")
        return diffs

    for m, res in refs.items():
        row(m, res)
    for spec in args.variant:
        label, _, methods = spec.partition("=")
        if not methods:
            sys.exit(f"--variant {spec!r}: expected LABEL=M1,M2,...")
        seeds = [_run(m, args, out) for m in methods.split(",")]
        per_seed = [row(f"{label}, seed {i}", res) for i, res in enumerate(seeds)]
        reach = statistics.median(r.rates["reached"]["rate"] for r in seeds)
        los = statistics.median(r.rates["aircraft_los"]["rate"] for r in seeds)
        storm = statistics.median(r.rates["storm_los"]["rate"] for r in seeds)
        med = [statistics.median(d[j]["diff"] for d in per_seed) for j in range(len(refs))]
        print(
            f"| **{label}, median of {len(seeds)}** | {100 * reach:.1f} | {100 * los:.1f} | "
            f"{100 * storm:.1f} | | | " + " | ".join(f"{100 * d:+.1f}" for d in med) + " |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
