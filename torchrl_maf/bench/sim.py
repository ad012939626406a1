"""``torchrl-maf bench sim``: the simulator against an older copy of itself, in one process.

The reference is any directory holding a copy of the package (e.g. the first commit's
``envs/storm_airspace`` exported with ``git archive``) under another import name; the script
checks that both produce the same observations, masks, rewards and outcomes on the same
scenarios (both drawn with today's generator) and actions, then times ``step`` and
``observe`` of each, interleaved.

    git archive f5def66 envs/storm_airspace | tar -x -C /tmp/ref --strip-components=1
    mv /tmp/ref/storm_airspace /tmp/ref/storm_airspace_ref   # and make its imports relative
    torchrl-maf bench sim --ref /tmp/ref --ref-name storm_airspace_ref
"""

from __future__ import annotations

import importlib
import statistics
import sys
import time

import numpy as np
from storm_airspace import AirspaceSim, generate_scenario, preset_config

from torchrl_maf._text import ArgumentParser, plain


def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="torchrl-maf bench sim", description=plain(__doc__, first_line=True))
    p.add_argument("--ref", required=True, help="directory that holds the reference package")
    p.add_argument("--ref-name", default="storm_airspace_ref")
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--preset", default="paper-n8")
    p.add_argument("--repeats", type=int, default=30)
    args = p.parse_args(argv)
    sys.path.insert(0, args.ref)
    ref_sim = importlib.import_module(f"{args.ref_name}.sim")
    # the same scenarios for both: the reference draws them with today's generator
    ref_sim.generate_scenario = generate_scenario
    Ref = ref_sim.AirspaceSim
    cfg = preset_config(args.preset)
    E = args.num_envs
    new, ref = AirspaceSim(cfg, num_envs=E, seed=0), Ref(cfg, num_envs=E, seed=0)
    new.reset()
    ref.reset()
    rng = np.random.default_rng(0)
    for _ in range(30):  # aircraft in the air
        a = rng.uniform(-0.3, 0.3, (E, cfg.n_aircraft))
        rn, cn = new.step(a)
        rr, cr = ref.step(a)
        np.testing.assert_allclose(rn, rr, atol=1e-9)
        np.testing.assert_array_equal(new.outcome, ref.outcome)
    on, orf = new.observe(), ref.observe()
    for k in on:
        np.testing.assert_array_equal(on[k], orf[k])
    times = {k: [] for k in ("new_step", "ref_step", "new_observe", "ref_observe")}
    a = np.zeros((E, cfg.n_aircraft))
    for _ in range(args.repeats):
        for name, fn in (
            ("new_step", lambda: new.step(a)),
            ("ref_step", lambda: ref.step(a)),
            ("new_observe", new.observe),
            ("ref_observe", ref.observe),
        ):
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    med = {k: 1e3 * statistics.median(v) for k, v in times.items()}
    print(f"E={E} {args.preset}: outputs identical; medians over {args.repeats} (ms)")
    for part in ("step", "observe"):
        print(
            f"  {part:8s} reference {med['ref_' + part]:7.2f}  now {med['new_' + part]:7.2f}"
            f"  speed-up {med['ref_' + part] / med['new_' + part]:.1f}x"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
