"""``torchrl-maf bench train``: training throughput of the CPU default schedule.

Measures, with the same parts the recipe wires (StormAirspaceEnv, Collector with actor, noise
and filter, LazyTensorStorage buffer, DDPGLagrangianLoss with Adam and SoftUpdate):

* collection: env frames per second (one frame = one scenario step, all aircraft);
* updates: gradient steps per second at the schedule's batch size;
* the resulting wall-clock of one iteration and of the whole default schedule.

Quote medians: on a shared machine single repeats are noisy.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import SoftUpdate

from torchrl_maf._text import ArgumentParser, plain
from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.training.components import make_filter, make_loss, make_networks

ACTION = ("agents", "action")


def _conf_dir() -> str:
    """The recipes' hydra config folder, found without importing a recipe (the library and its
    benchmarks sit below the recipes: they read the recipes' yaml files, never their code)."""
    spec = importlib.util.find_spec("torchrl_maf_recipes")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit(
            "torchrl-maf bench train: the torchrl_maf_recipes package is not installed"
        )
    return str(Path(list(spec.submodule_search_locations)[0]) / "conf")


def _conf(name: str):
    return OmegaConf.load(f"{_conf_dir()}/{name}.yaml")


def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(
        prog="torchrl-maf bench train",
        description=plain(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--algorithm", default="iddpg_maf", help="algorithm config (iddpg_maf)")
    p.add_argument("--preset", default="paper-n8")
    p.add_argument("--n-envs", type=int, default=None, help="default: the CPU schedule's")
    p.add_argument("--batch-size", type=int, default=None, help="default: the CPU schedule's")
    p.add_argument("--updates", type=int, default=20, help="updates per timed repeat")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    if args.repeats < 1 or args.updates < 1:
        p.error(f"--repeats={args.repeats} and --updates={args.updates} must be >= 1")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    sched = _conf("schedule/cpu")
    try:
        alg = OmegaConf.to_container(_conf(f"algorithm/{args.algorithm}"))
    except FileNotFoundError:
        p.error(f"--algorithm={args.algorithm!r}: no such algorithm config")
    base = OmegaConf.load(f"{_conf_dir()}/train.yaml")
    n_envs = args.n_envs or sched.n_envs
    batch = args.batch_size or sched.batch_size
    env = StormAirspaceEnv(preset=args.preset, num_envs=n_envs, seed=0)
    steps = env.config.episode_steps
    obs_dim = env.observation_spec["agents", "observation"].shape[-1]
    state_dim = env.observation_spec["state"].shape[-1]
    nets = make_networks(
        alg,
        obs_dim=obs_dim,
        state_dim=state_dim,
        n_agents=env.n_agents,
        num_cells=base.network.num_cells,
        depth=base.network.depth,
    )
    filt = make_filter(alg["filter"], config=env.config)
    noise = AdditiveGaussianModule(
        spec=env.full_action_spec_unbatched[ACTION],
        sigma_init=1.0,
        sigma_end=0.03,
        annealing_num_steps=10**6,
        action_key=ACTION,
    )
    explore = TensorDictSequential(nets["actor"], noise, filt)
    collector = Collector(
        env,
        explore,
        frames_per_batch=n_envs * steps,
        total_frames=-1,
        reset_at_each_iter=True,
        auto_register_policy_transforms=False,
    )
    loss = make_loss(alg, nets, filt, gamma=0.95, cost_limit=0.01)
    updater = SoftUpdate(loss, tau=0.01)
    params = [p_ for p_ in loss.parameters() if p_.requires_grad]
    opt = torch.optim.Adam(params, lr=1e-4)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(100_000), batch_size=batch)
    keep = list(loss.in_keys)

    fps, ups = [], []
    it = iter(collector)
    for r in range(args.repeats + 1):  # the first repeat warms up and is not counted
        t0 = time.perf_counter()
        data = next(it)
        t1 = time.perf_counter()
        flat = data.reshape(-1)
        flat = flat[flat.get(("agents", "active")).squeeze(-1).any(-1)]
        buffer.extend(flat.select(*keep, strict=False))
        t2 = time.perf_counter()
        for _ in range(args.updates):
            out = loss(buffer.sample())
            total = out["loss_actor"] + out["loss_value"]
            if loss.use_cost:
                total = total + out["loss_cost_value"]
            opt.zero_grad(set_to_none=True)
            total.backward()
            opt.step()
            updater.step()
        t3 = time.perf_counter()
        if r:
            fps.append(data.numel() / (t1 - t0))
            ups.append(args.updates / (t3 - t2))
    collector.shutdown()
    f, u = statistics.median(fps), statistics.median(ups)
    frames = n_envs * steps
    t_iter = frames / f + sched.updates_per_batch / u
    print(
        f"bench train: {args.algorithm} on {args.preset}, {n_envs} scenarios x {steps} steps "
        f"per batch, batch {batch}, {args.threads} thread(s), median of {args.repeats}"
    )
    print(f"  collection: {f:8.0f} env frames/s  ({f * env.n_agents:.0f} aircraft-steps/s)")
    print(f"  updates:    {u:8.2f} updates/s   ({u * batch:.0f} transitions/s)")
    print(
        f"  one iteration ({frames} frames + {sched.updates_per_batch} updates): {t_iter:.1f} s;"
        f" the CPU schedule ({sched.iterations} iterations): {t_iter * sched.iterations / 60:.1f}"
        " min"
    )
    return 0
