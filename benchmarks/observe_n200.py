"""The observation at N = 200, E = 64: the kernels before the pair pruning and after.

Old (tests/test_kernels_large_n.py keeps them verbatim) and new alternate in one process on
the same simulator states (the bench's env, flown 30 steps, then one step per round), so a
load change hits both alike. Prints the median of each part (probes, observe without the
mask, the mask, the whole observation) and the old/new ratio, in wall-clock and CPU time
(CPU time is steadier on a shared machine), and checks that both give the same bytes; then
``env.step`` with the simulator on the old kernels and on the new, and the floor env of
``torchrl-maf bench env``, in alternating blocks.

    python benchmarks/observe_n200.py [--rounds 15] [--reps 5] [--steps 10] [--num-envs 64]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
import types

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

import test_kernels_large_n as before  # noqa: E402
from storm_airspace import _kernels  # noqa: E402
from storm_airspace import sim as sim_module  # noqa: E402
from test_kernels_large_n import new_outputs, old_outputs  # noqa: E402

from torchrl_maf.bench.env import FloorEnv, make_env  # noqa: E402
from torchrl_maf.envs.storm_airspace_env import GROUP  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rounds", type=int, default=15)
    p.add_argument("--reps", type=int, default=5, help="calls per timed block")
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--n-aircraft", type=int, default=200)
    p.add_argument("--steps", type=int, default=10, help="env.step calls per timed block")
    args = p.parse_args(argv)
    torch.set_num_threads(1)  # as torchrl-maf bench env (--threads 1): no spinning OpenMP pool
    env = make_env(args.num_envs, args.n_aircraft, 0, "numba")
    gen = torch.Generator().manual_seed(0)
    shape = env.action_spec[GROUP, "action"].shape
    bank = [(torch.rand(shape, generator=gen) * 0.6 - 0.3).float() for _ in range(16)]
    td = env.reset()
    for k in range(30):  # as the bench: aircraft in the air
        td[GROUP, "action"] = bank[k % 16]
        _, td = env.step_and_maybe_reset(td)
    sim = env.sim
    centre = [sim.storm_center]

    def old_obs():
        return old_outputs(sim, parts=("observe",))

    parts = {
        "probes": (lambda: old_outputs(sim, parts=("probes",)), sim.probes),
        "observe w/o mask": (old_obs, lambda: new_outputs(sim, parts=("observe",))),
        "mask": (lambda: old_outputs(sim, parts=("mask",)), lambda: sim._mask_kernel(centre[0])),
        "observe (all)": (lambda: old_outputs(sim, parts=("observe", "mask")), sim.observe),
    }
    for old, new in parts.values():  # compile and warm
        old(), new()
    wall = {k: ([], []) for k in parts}
    cpu = {k: ([], []) for k in parts}
    for r in range(args.rounds):
        centre[0] = sim.storm_center
        a, b = old_outputs(sim), new_outputs(sim)
        assert all(a[k].tobytes() == b[k].tobytes() for k in a), f"round {r}: outputs differ"
        for name, fns in parts.items():
            order = (0, 1) if r % 2 == 0 else (1, 0)  # alternate which goes first
            for which in order:
                t0, c0 = time.perf_counter(), time.process_time()
                for _ in range(args.reps):
                    fns[which]()
                wall[name][which].append((time.perf_counter() - t0) / args.reps * 1e3)
                cpu[name][which].append((time.process_time() - c0) / args.reps * 1e3)
        sim.step(bank[r % 16][..., 0].double().numpy())
        if sim.done.all():
            sim.reset()
    # env.step (what the bench times) with the simulator on the old kernels and on the new,
    # and the floor env, alternating blocks of ``--steps`` steps
    old_nb = types.SimpleNamespace(**{k: getattr(_kernels, k) for k in dir(_kernels)})
    old_nb.step, old_nb.observe = before.old_step, before.old_observe
    old_nb.action_mask, old_nb.probes = before.old_action_mask, before.old_probes
    floor = FloorEnv(ref=env)
    ftd = floor.reset()
    tick = [0]

    def stepper(e, t):
        def f():
            tick[0] += 1
            t[GROUP, "action"] = bank[tick[0] % 16]
            e.step(t)

        return f

    tds = {"env": env.reset()}
    for k in range(30):  # in the air again
        tds["env"][GROUP, "action"] = bank[k % 16]
        _, tds["env"] = env.step_and_maybe_reset(tds["env"])
    steps = {k: [] for k in ("old", "new", "floor")}
    try:
        for r in range(args.rounds):
            for name in ("old", "new", "floor") if r % 2 == 0 else ("new", "old", "floor"):
                sim_module._nb = old_nb if name == "old" else _kernels
                if name == "floor":
                    f = stepper(floor, ftd)
                else:  # finished scenarios restart (untimed), as in a collector's loop
                    _, tds["env"] = env.step_and_maybe_reset(tds["env"])
                    f = stepper(env, tds["env"])
                t0 = time.perf_counter()
                for _ in range(args.steps):
                    f()
                steps[name].append((time.perf_counter() - t0) / args.steps * 1e3)
    finally:
        sim_module._nb = _kernels
    la = os.getloadavg()
    print(
        f"E={args.num_envs} N={args.n_aircraft}, {args.rounds} rounds x {args.reps} calls, "
        f"load average {la[0]:.1f} {la[1]:.1f} {la[2]:.1f}; outputs identical every round"
    )
    print("| part | old ms (wall) | new ms (wall) | ratio | old ms (CPU) | new ms (CPU) | ratio |")
    print("|---|---|---|---|---|---|---|")
    for name in parts:
        ow, nw = (statistics.median(v) for v in wall[name])
        oc, nc = (statistics.median(v) for v in cpu[name])
        print(
            f"| {name} | {ow:.2f} | {nw:.2f} | {ow / nw:.2f} | {oc:.2f} | {nc:.2f} | {oc / nc:.2f} |"
        )
    so, sn, sf = (statistics.median(steps[k]) for k in ("old", "new", "floor"))
    print(
        f"env.step: old {so:.2f} ms ({so / sf:.1f}x the floor), new {sn:.2f} ms "
        f"({sn / sf:.1f}x), floor {sf:.2f} ms; old/new {so / sn:.2f} "
        f"(medians of {args.rounds} blocks of {args.steps} steps)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
