"""Train IDDPG-MAF and its baselines on StormAirspaceEnv (``torchrl-maf train``).

Read top to bottom like TorchRL's sota-implementations/multiagent/maddpg_iddpg.py: env,
networks, filter, exploration, collector, replay buffer, loss, optimisers, then the loop.
Everything with logic lives in :mod:`torchrl_maf.training`; this file only wires.

    torchrl-maf train                                   # iddpg_maf, CPU schedule, paper-n8
    torchrl-maf train algorithm=iddpg env.n_aircraft=4
    torchrl-maf train schedule=paper                    # the paper's Table 1
    torchrl-maf train resume=runs/iddpg_maf/<stamp>     # continue a run in its own folder
"""

from __future__ import annotations

import contextlib
import logging
import random
import sys
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import SoftUpdate
from torchrl_maf_recipes._hydra import run_hydra
from tqdm import tqdm

from torchrl_maf.envs import StormAirspaceEnv, make_config
from torchrl_maf.training import (
    EpisodeTracker,
    RunLogger,
    check_train_config,
    escape_as,
    export_policy,
    final_evaluation,
    load_checkpoint,
    make_filter,
    make_loss,
    make_networks,
    penalise_leaving,
    penalise_timeout,
    rng_state,
    rollout_rates,
    set_rng_state,
)
from torchrl_maf.training.checkpoint import (
    claim_run_dir,
    resume_config,
    save_training_checkpoint,
    write_text_atomic,
)

ACTION = ("agents", "action")
ACTIVE = ("agents", "active")
CONF = str(Path(__file__).resolve().parent / "conf")


def check_config(cfg: DictConfig) -> None:
    """Fail before any work on values that would break training later (the whole config)."""
    check_train_config(cfg)


def row_eval(row: dict) -> dict:
    """The periodic evaluation in a log row, if this row has one."""
    return {k[5:]: v for k, v in row.items() if k.startswith("eval_")}


def env_config(cfg: DictConfig):
    over = dict(OmegaConf.to_container(cfg.env.overrides, resolve=True) or {})
    if cfg.env.n_aircraft is not None:
        over["n_aircraft"] = cfg.env.n_aircraft
    return make_config(preset=cfg.env.preset, **over)


class _DropStorageInit(logging.Filter):
    """TorchRL logs ``Initialized LazyTensorStorage`` (INFO) on the first buffer write, which
    breaks the progress bar: drop that line only, every other record passes."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not (
            record.levelno == logging.INFO
            and record.getMessage().startswith("Initialized LazyTensorStorage")
        )


@contextlib.contextmanager
def _quiet_storage_init():
    log, drop = logging.getLogger("torchrl"), _DropStorageInit()
    log.addFilter(drop)
    try:
        yield
    finally:
        log.removeFilter(drop)


def _command_line_keys() -> list[str] | None:
    """The config keys set on hydra's command line; None when not run by hydra (``run(cfg)``)."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.core.override_parser.overrides_parser import OverridesParser

    if not HydraConfig.initialized():
        return None
    task = list(HydraConfig.get().overrides.task)
    return [o.key_or_group for o in OverridesParser.create().parse_overrides(task)]


def _resume(
    cfg: DictConfig, run_dir: str | Path | None, set_keys: list[str] | None
) -> tuple[DictConfig, dict, Path]:
    """The stored config, the checkpoint and the run folder of ``resume=``."""
    path = Path(cfg.resume)
    folder, path = (path, path / "checkpoint.pt") if path.is_dir() else (path.parent, path)
    ckpt = load_checkpoint(path)  # a one-line ValueError for anything but a training checkpoint
    merged = resume_config(
        ckpt["config"],
        OmegaConf.to_container(cfg, resolve=True),
        changed=set_keys,
        source=str(path),
    )
    merged["resume"] = str(path)  # the file itself, for the messages and config.yaml
    cfg = OmegaConf.create(merged)
    check_config(cfg)
    wanted = run_dir if run_dir is not None else cfg.run_dir
    if wanted and Path(wanted).resolve() != folder.resolve():
        raise ValueError(
            f"resume={str(path)!r} continues in its own run folder {str(folder)!r}, not "
            f"run_dir={str(wanted)!r}: leave run_dir unset"
        )
    return cfg, ckpt, folder


def run(
    cfg: DictConfig, run_dir: str | Path | None = None, *, set_keys: list[str] | None = None
) -> dict:
    """Train with the composed config; returns the final evaluation and the run folder.

    Args:
        cfg: the composed ``train`` config.
        run_dir: the run folder (default ``cfg.run_dir``; null: a fresh ``runs/ALG/STAMP``).
            A folder that already holds a run is refused, unless this run resumes it.
        set_keys: on resume, the keys this invocation set (hydra's command line); None:
            every key of ``cfg`` counts as set and must match the checkpoint's.

    With ``cfg.resume`` (a checkpoint or its run folder) the run continues in the
    checkpoint's folder with the checkpoint's config; only the keys of
    :data:`~torchrl_maf.training.checkpoint.RESUME_OVERRIDABLE` may differ (a ValueError
    lists any other difference). Everything logged after the checkpoint is dropped first, so
    each iteration appears once in ``progress.csv``.
    """
    check_config(cfg)
    ckpt = None
    if cfg.resume:
        cfg, ckpt, run_dir = _resume(cfg, run_dir, set_keys)
    elif run_dir is None and cfg.run_dir:
        run_dir = cfg.run_dir
    base = Path("runs") / str(cfg.algorithm.name)
    with (
        claim_run_dir(run_dir, base=base, resuming=ckpt is not None) as folder,
        _quiet_storage_init(),
    ):
        return _train(cfg, folder, ckpt)


def _train(cfg: DictConfig, run_dir: Path, ckpt: dict | None) -> dict:
    t_start = time.time()
    torch.set_num_threads(int(cfg.torch_threads))
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    random.seed(cfg.seed)
    s, alg = cfg.schedule, cfg.algorithm

    # ---- environments: training batch and fixed evaluation scenarios
    ecfg = env_config(cfg)
    steps = ecfg.episode_steps
    env = StormAirspaceEnv(ecfg, num_envs=s.n_envs, seed=cfg.seed)
    eval_env = StormAirspaceEnv(ecfg, num_envs=cfg.eval.runs, seed=cfg.eval.seed)
    obs_dim = env.observation_spec["agents", "observation"].shape[-1]
    state_dim = env.observation_spec["state"].shape[-1]

    # ---- networks, filter, policies
    alg_d = OmegaConf.to_container(alg, resolve=True)
    net_kw = dict(num_cells=cfg.network.num_cells, depth=cfg.network.depth)
    if cfg.network.get("exit_prior", False):  # learn a correction to straight-to-exit
        net_kw.update(
            exit_prior_index=env.sim.layout["exit_bearing_rel"].start,
            max_turn_deg=float(ecfg.max_turn_deg),
        )
    nets = make_networks(
        alg_d, obs_dim=obs_dim, state_dim=state_dim, n_agents=env.n_agents, **net_kw
    )
    filt = make_filter(alg.filter, config=ecfg, path=alg.get("filter_path"))
    # the escape turn can be off while learning; evaluation and export fly the filter as built
    fly_escape = bool(getattr(filt, "escape", False))
    if hasattr(filt, "escape"):
        filt.escape = fly_escape and bool(cfg.train_escape)
    policy = TensorDictSequential(nets["actor"], filt)  # deterministic: evaluation, export
    frames_per_batch = s.n_envs * steps
    total_frames = frames_per_batch * s.iterations
    noise = AdditiveGaussianModule(
        spec=env.full_action_spec_unbatched[ACTION],
        sigma_init=float(s.sigma_init),
        sigma_end=float(s.sigma_end),
        annealing_num_steps=max(1, int(s.anneal_frac * total_frames)),
        action_key=ACTION,
    )
    explore = TensorDictSequential(nets["actor"], noise, filt)

    # ---- collector: every batch is a fresh set of scenarios flown for one episode cap, so a
    # checkpoint between batches holds the whole run state (no half-flown episodes)
    collector = Collector(
        env,
        explore,
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        reset_at_each_iter=True,
        auto_register_policy_transforms=False,
    )
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(s.buffer_size), batch_size=s.batch_size
    )

    # ---- loss, target updates, optimisers
    loss = make_loss(alg_d, nets, filt, gamma=float(s.gamma), cost_limit=float(cfg.cost_limit))
    updater = SoftUpdate(loss, tau=float(s.tau))
    actor_params = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]
    critic_params = list(loss.value_network_params.values(True, True))
    if loss.use_cost:
        critic_params += list(loss.cost_network_params.values(True, True))
    opt_actor = torch.optim.Adam(actor_params, lr=float(s.lr_actor))
    opt_critic = torch.optim.Adam(critic_params, lr=float(s.lr_critic))
    keep = [k for k in loss.in_keys]

    # ---- state, resume
    counters = {"iteration": 0, "frames": 0, "episodes": 0, "updates": 0, "wall_s": 0.0}
    if ckpt is not None:
        try:
            loss.load_state_dict(ckpt["loss"])
            opt_actor.load_state_dict(ckpt["opt_actor"])
            opt_critic.load_state_dict(ckpt["opt_critic"])
            noise.load_state_dict(ckpt["noise"])
            if ckpt["buffer"] is not None:
                buffer.load_state_dict(ckpt["buffer"])
            set_rng_state(ckpt["rng"], env.sim)
        except (RuntimeError, KeyError, TypeError, ValueError, IndexError) as err:
            # the configs agree, so only a damaged or hand-made file gets here
            first = " ".join(str(err).split())[:200] or type(err).__name__
            raise ValueError(
                f"resume={str(cfg.resume)!r}: its saved state does not fit the networks its "
                f"config builds ({first})"
            ) from None
        counters.update({k: ckpt["counters"][k] for k in counters})
        eval_env.set_seed(cfg.eval.seed)
        print(
            f"resuming {run_dir} at iteration {counters['iteration']} of {s.iterations} "
            f"({alg.name}, schedule {s.get('name', '?')}, seed {cfg.seed})"
        )
    else:
        print(f"run folder: {run_dir}")
    write_text_atomic(run_dir / "config.yaml", OmegaConf.to_yaml(cfg))
    logger = RunLogger(
        run_dir,
        backend=cfg.logger.backend,
        exp_name=str(alg.name),
        project=cfg.logger.project,
        wandb_mode=cfg.logger.wandb_mode,
        resume_step=counters["iteration"] if ckpt is not None else None,
    )
    tracker = EpisodeTracker(s.n_envs)

    def checkpoint(path: Path, with_buffer: bool) -> None:
        save_training_checkpoint(
            path,
            {
                "loss": loss.state_dict(),
                "opt_actor": opt_actor.state_dict(),
                "opt_critic": opt_critic.state_dict(),
                "noise": noise.state_dict(),
                "counters": dict(counters),
                "rng": rng_state(env.sim),
                "buffer": buffer.state_dict() if with_buffer else None,
                "config": OmegaConf.to_container(cfg, resolve=True),
            },
        )

    def export(info: dict) -> None:  # the small policy file, written with every checkpoint
        export_policy(
            run_dir / "policy.pt",
            actor=nets["actor"],
            actor_kwargs=dict(
                obs_dim=obs_dim,
                n_agents=env.n_agents,
                share_params=bool(alg.share_params),
                **net_kw,
            ),
            filter_name=str(alg.filter),
            filt=filt,
            env_config=ecfg.to_dict(),
            info=info,
        )

    def evaluate(n_runs: int) -> dict:
        e = eval_env if n_runs == cfg.eval.runs else StormAirspaceEnv(ecfg, num_envs=n_runs)
        e.set_seed(cfg.eval.seed)
        with escape_as(filt, fly_escape):
            return rollout_rates(policy, e)

    # ---- the loop
    remaining = s.iterations - counters["iteration"]
    if cfg.stop_after is not None:  # run only part of the schedule now (resume later)
        remaining = min(remaining, int(cfg.stop_after))
    bar = tqdm(
        total=s.iterations,
        initial=counters["iteration"],
        disable=not cfg.progress_bar,
        desc=str(alg.name),
        dynamic_ncols=True,
    )
    t_iter = time.time()
    losses = []
    for i, data in enumerate(collector if remaining > 0 else []):
        t_collect = time.time() - t_iter
        stats = tracker.update(data)
        tracker.reset()  # the next batch starts from fresh scenarios
        if loss.use_cost and stats["aircraft_done"]:
            loss.lagrange.update(stats["los"])  # J_c: per-aircraft LOS rate (cost measure)
        penalise_leaving(data, float(cfg.leave_penalty))  # after the stats: logs keep Eq. 12
        penalise_timeout(data, float(cfg.get("timeout_penalty", 0.0)))
        flat = data.reshape(-1)
        flat = flat[flat.get(ACTIVE).squeeze(-1).any(-1)]  # drop steps with nobody flying
        buffer.extend(flat.select(*keep, strict=False))
        t0 = time.time()
        losses = []
        if len(buffer) >= s.batch_size:
            for _ in range(s.updates_per_batch):
                out = loss(buffer.sample())
                total = out["loss_actor"] + out["loss_value"]
                if loss.use_cost:
                    total = total + out["loss_cost_value"]
                opt_actor.zero_grad(set_to_none=True)
                opt_critic.zero_grad(set_to_none=True)
                total.backward()
                torch.nn.utils.clip_grad_norm_(actor_params, s.grad_clip)
                torch.nn.utils.clip_grad_norm_(critic_params, s.grad_clip)
                opt_actor.step()
                opt_critic.step()
                updater.step()
                losses.append(out.detach())
        t_update = time.time() - t0
        noise.step(data.numel())
        counters["iteration"] += 1
        counters["frames"] += data.numel()
        counters["episodes"] += stats["episodes_done"]
        counters["updates"] += len(losses)
        counters["wall_s"] += time.time() - t_iter
        row = {
            "iteration": counters["iteration"],
            "frames": counters["frames"],
            "episodes": counters["episodes"],
            "updates": counters["updates"],
            "wall_s": round(counters["wall_s"], 2),
            **{
                k: stats[k]
                for k in (
                    "episode_reward",
                    "reached",
                    "aircraft_los",
                    "storm_los",
                    "los",
                    "cost_rate",
                )
            },
            "lagrangian": float(loss.lagrangian),
            "sigma": float(noise.sigma),
            "fps": data.numel() / max(t_collect, 1e-9),
            "ups": len(losses) / max(t_update, 1e-9) if losses else 0.0,
        }
        if losses:
            mean = torch.stack(losses).mean(0)
            row.update({k: float(v) for k, v in mean.items()})
        it = counters["iteration"]
        if cfg.eval.every and it % cfg.eval.every == 0 and it < s.iterations:
            ev = evaluate(cfg.eval.runs)
            row.update({f"eval_{k}": v for k, v in ev.items()})
        logger.log(row, step=it)
        bar.update(1)
        bar.set_postfix(
            R=f"{row['episode_reward']:.1f}",
            reach=f"{row['reached']:.2f}",
            los=f"{row['los']:.3f}",
            lam=f"{row['lagrangian']:.2f}",
            sig=f"{row['sigma']:.2f}",
        )
        if cfg.checkpoint.every and it % cfg.checkpoint.every == 0:
            checkpoint(run_dir / "checkpoint.pt", cfg.checkpoint.save_buffer)
            export(
                {
                    "algorithm": str(alg.name),
                    "eval": row_eval(row),
                    "eval_runs": cfg.eval.runs,
                    **{k: counters[k] for k in ("frames", "episodes", "updates", "wall_s")},
                }
            )
        if i + 1 >= remaining:  # stop before the collector draws a batch we would not use
            break
        t_iter = time.time()
    bar.close()
    collector.shutdown()
    checkpoint(run_dir / "checkpoint.pt", cfg.checkpoint.save_buffer)

    # ---- final evaluation, policy export, figures
    if hasattr(filt, "escape"):
        filt.escape = fly_escape
    final, result = final_evaluation(
        policy,
        config=ecfg,
        n_runs=cfg.eval.final_runs,
        seed=cfg.eval.seed,
        method=str(alg.name),
        out_dir=run_dir,
    )
    info = {
        "algorithm": str(alg.name),
        "eval": final,
        "eval_runs": cfg.eval.final_runs,
        **{k: counters[k] for k in ("frames", "episodes", "updates", "wall_s")},
    }
    export(info)
    print(
        f"\nfinal evaluation of {alg.name} on {cfg.eval.final_runs} scenarios "
        f"({counters['episodes']} training episodes, {counters['frames']} frames, "
        f"{counters['wall_s'] / 60:.1f} min):"
    )
    print(f"  {'goal reach':>12} {'aircraft LOS':>13} {'storm LOS':>10}")
    print(f"  {final['reached']:>12.1%} {final['aircraft_los']:>13.1%} {final['storm_los']:>10.1%}")
    if cfg.figures:
        from torchrl_maf.plotting import plot_curves

        print(f"  figure: {plot_curves(run_dir, cost_limit=float(cfg.cost_limit))}")
    print(f"  {result.summary()}")
    print(f"  run folder: {run_dir}  (total {(time.time() - t_start) / 60:.1f} min)")
    return {
        "eval": final,
        "run_dir": str(run_dir),
        "counters": counters,
        "losses": [] if not losses else [{k: float(v) for k, v in o.items()} for o in losses],
    }


@hydra.main(config_path=CONF, config_name="train", version_base=None)
def hydra_main(cfg: DictConfig) -> None:
    try:
        run(cfg, set_keys=_command_line_keys())
    except ValueError as err:  # a bad config value: one clear line, not a traceback
        print(f"torchrl-maf train: {err}", file=sys.stderr)
        sys.exit(2)


def main(argv: list[str] | None = None) -> int:
    """``torchrl-maf train [overrides]``: hydra overrides as arguments."""
    return run_hydra(
        hydra_main,
        "torchrl-maf train",
        argv,
        config_dir=CONF,
        config_name="train",
        open_keys=("env.overrides",),  # AirspaceConfig fields, validated by make_config
        check=check_config,
    )


if __name__ == "__main__":
    sys.exit(main())
