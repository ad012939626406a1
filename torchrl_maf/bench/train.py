"""``torchrl-maf bench train``: training throughput of the CPU default schedule.

Measures, with the parts the recipe wires (the recipe's config composed for ``algorithm=NAME
schedule=cpu``, the filter and algorithm of ``torchrl_maf.algorithms.make_algorithm``, a
Collector, or with ``--workers W`` a MultiSyncCollector of W processes, and a
LazyTensorStorage buffer):

* collection: env frames per second (one frame = one scenario step, all aircraft);
* updates: gradient steps per second at the schedule's batch size;
* one iteration (a batch and the schedule's updates): measured, and estimated from the two
  rates above; with ``--async`` (``collector.sync=false``) the batch is collected in a
  background process while the trainer updates, so only the measured time counts.

Quote medians: on a shared machine single repeats are noisy. Time to quality is not measured
here (a few short repeats say nothing about quality): ``torchrl-maf bench ttq RUN_DIR`` reads
it from a finished run's periodic evaluations.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_maf._text import ArgumentParser, plain
from torchrl_maf.algorithms import ScheduleConfig, make_algorithm, store_configs
from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.filters import make_filter
from torchrl_maf.policies import resolve_device
from torchrl_maf.training import make_collector, sample_batches, sync_policy


def _conf_dir() -> str:
    """The recipes' hydra config folder, found without importing a recipe (the library and its
    benchmarks sit below the recipes: they read the recipes' yaml files, never their code)."""
    spec = importlib.util.find_spec("torchrl_maf_recipes")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit(
            "torchrl-maf bench train: the torchrl_maf_recipes package is not installed"
        )
    return str(Path(list(spec.submodule_search_locations)[0]) / "conf")


def _train_config(algorithm: str):
    """``torchrl-maf train algorithm=ALGORITHM schedule=cpu``'s composed config."""
    store_configs()
    with initialize_config_dir(config_dir=_conf_dir(), version_base=None):
        return compose("train", overrides=[f"algorithm={algorithm}", "schedule=cpu"])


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
    p.add_argument(
        "--updates", type=int, default=None, help="updates per timed repeat (the schedule's)"
    )
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument(
        "--workers", type=int, default=1, help="collecting processes (MultiSyncCollector if > 1)"
    )
    p.add_argument(
        "--async",
        dest="asynchronous",
        action="store_true",
        help="collector.sync=false: MultiAsyncCollector workers collect during the updates",
    )
    p.add_argument(
        "--device",
        default="cpu",
        help="where networks, buffer and update live: cpu, cuda, cuda:N, auto, or a "
        "comma-separated list measured one after the other (e.g. cpu,cuda; default cpu)",
    )
    args = p.parse_args(argv)
    if args.repeats < 1 or (args.updates is not None and args.updates < 1):
        p.error(f"--repeats={args.repeats} and --updates={args.updates} must be >= 1")
    try:
        devices = [resolve_device(d.strip(), key="--device") for d in args.device.split(",")]
    except ValueError as err:
        p.error(str(err))
    if args.workers > 1 and any(d.type != "cpu" for d in devices):
        p.error(f"--device {args.device} with --workers {args.workers}: workers fly on the CPU")
    torch.set_num_threads(args.threads)
    try:
        cfg = _train_config(args.algorithm)
    except Exception as err:  # noqa: BLE001 - hydra's composition errors, as one line
        p.error(f"--algorithm={args.algorithm!r}: {str(err).splitlines()[0]}")
    for device in devices:
        _measure(args, cfg, device)
    return 0


def _sync(device: torch.device) -> None:
    """Wait for the device's queued work (CUDA runs asynchronously), so times are whole."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return f"{device} ({torch.cuda.get_device_name(device)})"
    return str(device)


def _measure(args, cfg, device: torch.device) -> None:
    """One device's collection and update rates, printed."""
    torch.manual_seed(0)
    sched = cfg.schedule
    updates = args.updates or int(sched.updates_per_batch)
    n_envs = args.n_envs or sched.n_envs
    batch = args.batch_size or sched.batch_size
    env = StormAirspaceEnv(preset=args.preset, num_envs=n_envs, seed=0, device=device)
    steps = env.config.episode_steps
    frames = n_envs * steps
    f_opts = {k: v for k, v in cfg.filter.items() if k != "name"}
    filt = make_filter(cfg.filter.name, config=env.config, **f_opts)
    if hasattr(filt, "explore_escape"):  # as the recipe: no escape turn while learning
        filt.explore_escape = bool(cfg.train_escape)
    algo = make_algorithm(
        OmegaConf.to_container(cfg.algorithm, resolve=True),
        env=env,
        filter=filt,
        schedule=ScheduleConfig.from_schedule(sched, total_frames=frames * sched.iterations),
        network=cfg.network,
        cost_limit=float(cfg.cost_limit),
        device=device,
    )
    collector = make_collector(
        env=env,
        policy=algo.exploration_policy,
        frames_per_batch=frames,
        total_frames=-1,
        workers=args.workers,
        sync=not args.asynchronous,
    )
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(100_000, device=device), batch_size=batch
    )
    keep = list(algo.loss.in_keys)

    fps, ups, walls = [], [], []
    it = iter(collector)
    for r in range(args.repeats + 1):  # the first repeat warms up and is not counted
        t0 = time.perf_counter()
        data = next(it)
        _sync(device)
        t1 = time.perf_counter()
        flat = data.reshape(-1)
        flat = flat[flat.get(("agents", "active")).squeeze(-1).any(-1)]
        buffer.extend(flat.select(*keep, strict=False))
        _sync(device)
        t2 = time.perf_counter()
        for sample in sample_batches(buffer, updates, batch):  # as the recipe
            algo.update(sample)
        sync_policy(collector)  # as the recipe does (a no-op in one process)
        _sync(device)
        t3 = time.perf_counter()
        if r:
            fps.append(data.numel() / (t1 - t0))
            ups.append(updates / (t3 - t2))
            walls.append(t3 - t0)
    collector.shutdown()
    f, u, wall = statistics.median(fps), statistics.median(ups), statistics.median(walls)
    t_iter = frames / f + sched.updates_per_batch / u  # serial collection, then updates
    mode = "asynchronous" if args.asynchronous else "synchronous"
    print(
        f"bench train: {args.algorithm} on {args.preset}, {n_envs} scenarios x {steps} steps "
        f"per batch, batch {batch}, {args.threads} thread(s), {args.workers} {mode} collecting "
        f"process(es), device {_device_name(device)}, median of {args.repeats}"
    )
    wait = "waiting for a batch" if args.asynchronous else "collection"
    print(f"  {wait}: {f:8.0f} env frames/s  ({f * env.n_agents:.0f} aircraft-steps/s)")
    print(f"  updates:    {u:8.2f} updates/s   ({u * batch:.0f} transitions/s)")
    print(f"  one iteration ({frames} frames + {updates} updates): {wall:.2f} s measured")
    # the whole schedule: measured iterations when they are the schedule's, else the rates
    full = wall if updates == sched.updates_per_batch else t_iter
    how = "measured" if updates == sched.updates_per_batch else "from the rates"
    print(
        f"  the CPU schedule ({sched.iterations} iterations of {frames} frames + "
        f"{sched.updates_per_batch} updates): {full * sched.iterations / 60:.1f} min ({how})"
    )
