"""``torchrl-maf bench filter``: a filter's forward time per env step, as a ratio to the actor's.

The actor is the shared IDDPG actor of the recipes, ``MultiAgentMLP(obs_dim, 1, N,
centralized=False, share_params=True, depth=2, num_cells=256)``; both run on the same batch of
real simulator observations and masks (``num_envs`` scenarios of ``N`` aircraft). Times are
medians over ``--repeats`` interleaved calls, with and without autograd (collection runs without, the
actor update with). Target: ratio <= 1.

    torchrl-maf bench filter                      # num_envs 256, N 8, one thread
    torchrl-maf bench filter --num-envs 64 --filters maf,projection --json out.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from storm_airspace import AirspaceConfig, AirspaceSim
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.modules import MultiAgentMLP

from torchrl_maf._text import ArgumentParser, plain
from torchrl_maf.filters.geometry import ACTION_KEY, MASK_KEY, OBSERVATION_KEY
from torchrl_maf.filters.registry import FILTERS, make_filter


def run(
    num_envs: int = 256,
    n_aircraft: int = 8,
    filters=("identity", "projection", "maf"),
    repeats: int = 50,
    threads: int = 1,
    seed: int = 0,
    device: str = "cpu",
) -> dict:
    """Measure; returns ``{"actor_ms": {...}, "filters": {name: {...}}}``."""
    torch.set_num_threads(threads)
    cfg = AirspaceConfig(n_aircraft=n_aircraft)
    sim = AirspaceSim(cfg, num_envs=num_envs, seed=seed)
    sim.reset()
    rng = np.random.default_rng(seed)
    for _ in range(15):  # aircraft in the air, storms and traffic around them
        sim.step(rng.uniform(-0.3, 0.3, (num_envs, n_aircraft)))
    o = sim.observe()
    td = TensorDict(
        {
            OBSERVATION_KEY: torch.from_numpy(o["observation"]),
            MASK_KEY: torch.from_numpy(o["action_mask"]),
        },
        batch_size=[num_envs],
    ).to(device)
    actor = TensorDictModule(
        MultiAgentMLP(
            sim.obs_dim,
            1,
            n_aircraft,
            centralized=False,
            share_params=True,
            depth=2,
            num_cells=256,
            device=device,
        ),
        in_keys=[OBSERVATION_KEY],
        out_keys=[ACTION_KEY],
    )
    td = actor(td)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)

    mods = {"actor": actor, **{n: make_filter(n, config=cfg).to(device) for n in filters}}

    def call(module, grad: bool) -> float:
        t0 = time.perf_counter()
        with torch.set_grad_enabled(grad):
            module(td.clone(False))
        sync()
        return time.perf_counter() - t0

    # interleaved: on a shared machine every module sees the same load, so ratios hold
    times = {(n, g): [] for n in mods for g in (False, True)}
    for i in range(repeats + 5):
        for n, mod in mods.items():
            for g in (False, True):
                t = call(mod, g)
                if i >= 5:  # warm-up
                    times[(n, g)].append(t)
    med = {k: 1e3 * statistics.median(v) for k, v in times.items()}
    res = {
        "num_envs": num_envs,
        "n_aircraft": n_aircraft,
        "threads": threads,
        "device": device,
        "repeats": repeats,
        "actor_ms": {"no_grad": med[("actor", False)], "grad": med[("actor", True)]},
        "filters": {},
    }
    for name in filters:
        r = {"no_grad": med[(name, False)], "grad": med[(name, True)]}
        r.update({f"ratio_{m}": r[m] / res["actor_ms"][m] for m in ("no_grad", "grad")})
        res["filters"][name] = r
    return res


def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(
        prog="torchrl-maf bench filter",
        description=plain(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--n-aircraft", type=int, default=8)
    p.add_argument(
        "--filters",
        default="identity,projection,maf",
        help=f"comma-separated names of {sorted(FILTERS)}",
    )
    p.add_argument("--repeats", type=int, default=50)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", default=None, help="also write the results to this file")
    args = p.parse_args(argv)
    names = [n for n in args.filters.split(",") if n]
    bad = [n for n in names if n not in FILTERS]
    if bad:
        p.error(f"unknown filter(s) {bad}; allowed: {sorted(FILTERS)}")
    for k in ("num_envs", "n_aircraft", "repeats", "threads"):
        if getattr(args, k) < 1:
            p.error(f"--{k.replace('_', '-')}={getattr(args, k)} is invalid: expected >= 1")
    res = run(args.num_envs, args.n_aircraft, names, args.repeats, args.threads, device=args.device)
    a = res["actor_ms"]
    print(
        f"filter forward per env step, num_envs={args.num_envs}, N={args.n_aircraft}, "
        f"threads={args.threads}, device={args.device} (median of {args.repeats})"
    )
    print(f"{'module':<12} {'no_grad ms':>11} {'ratio':>7} {'grad ms':>9} {'ratio':>7}")
    print(f"{'actor':<12} {a['no_grad']:>11.3f} {1.0:>7.2f} {a['grad']:>9.3f} {1.0:>7.2f}")
    for n, r in res["filters"].items():
        print(
            f"{n:<12} {r['no_grad']:>11.3f} {r['ratio_no_grad']:>7.2f} {r['grad']:>9.3f} "
            f"{r['ratio_grad']:>7.2f}"
        )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return 0
