"""Regenerate the paper's Tables 2, 3, 4 and its ablation from the shipped policies.

Evaluation only: every rate over ``--runs`` scenarios of a seed no training or tuning used
(2026 by default), per aircraft and per episode, with 95 % Wilson intervals; the paper's
number beside ours in every cell (``torchrl-maf report`` renders the page). Learned methods
are the shipped policies (``torchrl_maf.list_pretrained()``); planners and straight flight are
built for each setting; ``straight+maf`` is straight-to-exit behind the MAF-Net filter.

    python experiments/paper_tables.py --runs 300 --seed 2026 --out docs/results/paper
    torchrl-maf report docs/results/paper --out docs/results/paper.md \\
        --title "The paper's tables, regenerated (paper family)" --intro-file docs/results/paper_intro.md

``--only table2,table3,table4,ablation,library`` runs a part; ``--fmt-runs`` caps FMT*'s runs (it
plans every aircraft against the others: the slowest method by far).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from _common import behind_filter
from storm_airspace import preset_config

from torchrl_maf.evaluation import evaluate
from torchrl_maf.evaluation.cli import result_filename
from torchrl_maf.evaluation.methods import resolve_method
from torchrl_maf.policies import POLICY_DIR, list_pretrained, load_policy

PARTS = ("table2", "table3", "table4", "ablation", "library")
#: the shipped TorchRL baselines (docs/results/baselines_paper.md): trained on paper-n8 at
#: IDDPG-MAF's frames, shared actors that fly every aircraft count
LIBRARY = ("mappo", "mappo_maf", "ippo", "ippo_maf", "maddpg", "maddpg_maf")
SIGMAS = tuple(round(0.1 * k, 1) for k in range(11))


#: straight-to-exit behind the MAF-Net filter IDDPG-MAF uses
_straight_maf = behind_filter("straight", "maf")


def _policy(name: str, cfg):
    return load_policy(POLICY_DIR / f"{name}.pt", config=cfg)


def _run(
    method: str,
    preset: str,
    out: Path,
    *,
    runs: int,
    seed: int,
    sigma: float = 0.0,
    policy: str | None = None,
):
    """Evaluate ``method`` (``policy:NAME`` flies the shipped ``policy``, default NAME)."""
    cfg = preset_config(preset, sigma=sigma)
    if method.startswith("policy:"):
        name = policy or method.split(":", 1)[1]
        if name not in list_pretrained():
            print(f"  skip {method}: not shipped")
            return None
        pol = _policy(name, cfg)
    elif method == "straight+maf":
        pol = _straight_maf
    else:
        pol = resolve_method(method)
    t0 = time.time()
    res = evaluate(pol, config=cfg, n_runs=runs, seed=seed, method=method)
    res.preset = preset
    path = res.save(out / result_filename(method, preset, res.sigma))
    print(f"  {res.summary()}  [{time.time() - t0:.0f} s] -> {path.name}", flush=True)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=300)
    ap.add_argument("--fmt-runs", type=int, default=None, help="runs for FMT* (default --runs)")
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--only", default=",".join(PARTS), help=f"comma-separated parts of {PARTS}")
    ap.add_argument("--out", default="results/paper", help="folder of the result JSONs")
    args = ap.parse_args()
    parts = [p.strip() for p in args.only.split(",") if p.strip()]
    bad = sorted(set(parts) - set(PARTS))
    if bad or args.runs < 1:
        raise SystemExit(f"--only {bad} / --runs {args.runs} invalid: parts {PARTS}, runs >= 1")
    torch.set_num_threads(1)
    out = Path(args.out)
    kw = dict(runs=args.runs, seed=args.seed)
    if "table2" in parts:
        print("Table 2 (paper-n4/6/8)")
        for n in (4, 6, 8):
            preset = f"paper-n{n}"
            for m in ["straight", "straight+maf", "mvp", "policy:iddpg", "policy:iddpg_maf"]:
                _run(m, preset, out, **kw)
            # DDPG's independent actors fly only their training count: one policy per N
            _run("policy:ddpg", preset, out, policy="ddpg" if n == 8 else f"ddpg_n{n}", **kw)
            _run("fmt", preset, out, runs=args.fmt_runs or args.runs, seed=args.seed)
    if "library" in parts:
        print("Table 2, the library baselines (paper-n4/6/8)")
        for n in (4, 6, 8):
            for name in LIBRARY:
                _run(f"policy:{name}", f"paper-n{n}", out, **kw)
    if "table3" in parts:
        print("Table 3 (scale-200..600)")
        for side in (200, 300, 400, 500, 600):
            for m in ("straight+maf", "policy:iddpg_maf"):
                _run(m, f"scale-{side}", out, **kw)
    if "table4" in parts:
        print("Table 4 (sigma sweep, paper-n8)")
        for sigma in SIGMAS:
            _run("policy:iddpg_maf", "paper-n8", out, sigma=sigma, **kw)
    if "ablation" in parts:
        print("Ablation (paper-n8)")
        # Full is IDDPG-MAF itself (all three heads): the shipped iddpg_maf
        for v, name in (("h1", None), ("h2", None), ("h3", None), ("full", "iddpg_maf")):
            _run(f"policy:iddpg_maf_{v}", "paper-n8", out, policy=name, **kw)


if __name__ == "__main__":
    main()
