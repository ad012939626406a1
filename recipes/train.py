"""Train IDDPG-MAF and its baselines on StormAirspaceEnv (``torchrl-maf train``).

Read top to bottom like TorchRL's sota-implementations/multiagent/maddpg_iddpg.py: env,
algorithm (networks, filter, loss, optimisers: :mod:`torchrl_maf.algorithms`), collector,
replay buffer, then the loop. Logic lives in the package; this file only wires.

    torchrl-maf train                                   # iddpg_maf, CPU schedule, paper-n8
    torchrl-maf train algorithm=iddpg env.n_aircraft=4
    torchrl-maf train filter=maf_h1                     # the ablation: one MAF-Net head
    torchrl-maf train filter=projection                 # runs/iddpg_maf+projection/<stamp>
    torchrl-maf train schedule=paper                    # the paper's Table 1
    torchrl-maf train resume=runs/iddpg_maf/<stamp>     # continue a run in its own folder
"""

from __future__ import annotations

import random
import sys
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl_maf_recipes._hydra import command_line_keys, run_hydra
from tqdm import tqdm

from torchrl_maf.algorithms import ScheduleConfig, make_algorithm, store_configs
from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.filters import make_filter
from torchrl_maf.keys import ACTIVE
from torchrl_maf.policies import buffer_data, check_on_device, export_policy, resolve_device
from torchrl_maf.training import (
    LEARNING_REWARD,
    EpisodeTracker,
    LeavePenalty,
    RunLogger,
    StopSignals,
    TrainingState,
    check_train_config,
    claim_run_dir,
    env_config,
    final_evaluation,
    make_collector,
    one_line_errors,
    quiet_storage_init,
    resume_run,
    rollout_rates,
    sample_batches,
    stopping,
    store_schemas,
    sync_policy,
    write_text_atomic,
)  # fmt: skip
from torchrl_maf.training.checks import run_name
from torchrl_maf.training.collectors import ITERATION_SEED_STRIDE
from torchrl_maf.training.logging import evaluate_command, evaluation_table
from torchrl_maf.training.ttq import first_hit, hit_line, resolve_target

CONF = str(Path(__file__).resolve().parent / "conf")
store_configs()  # the registered algorithms and filters, as hydra config groups
store_schemas()  # the typed groups' schemas (schedule/schedule_schema, train_schema)


def env_overrides(cfg: DictConfig) -> dict:
    """The AirspaceConfig fields the run set on top of its preset (``env.n_aircraft`` too)."""
    over = dict(OmegaConf.to_container(cfg.env.overrides, resolve=True) or {})
    if cfg.env.n_aircraft is not None:
        over["n_aircraft"] = int(cfg.env.n_aircraft)
    return over


def run(cfg: DictConfig, run_dir=None, *, set_keys: list[str] | None = None) -> dict:
    """Train with the composed config; returns the final evaluation and the run folder.

    Args:
        cfg: the composed ``train`` config.
        run_dir: the run folder (default ``cfg.run_dir``; null: a fresh ``runs/ALG/STAMP``).
            A folder that already holds a run is refused, unless this run resumes it.
        set_keys: on resume, the keys this invocation set (hydra's command line); None:
            every key of ``cfg`` counts as set and must match the checkpoint's.
    """
    check_train_config(cfg)
    ckpt = None
    if cfg.resume:
        cfg, ckpt, run_dir = resume_run(cfg, run_dir, set_keys, check=check_train_config)
    base = Path("runs") / run_name(cfg)  # the algorithm, +FILTER unless its default filter
    claim = claim_run_dir(run_dir or cfg.run_dir, base=base, resuming=ckpt is not None)
    with claim as folder, quiet_storage_init():
        return train(cfg, folder, ckpt)


def train(cfg: DictConfig, run_dir: Path, ckpt: dict | None) -> dict:
    t_start = time.time()
    torch.set_num_threads(int(cfg.torch_threads))
    for seed in (torch.manual_seed, np.random.seed, random.seed):
        seed(cfg.seed)
    s = cfg.schedule

    # ---- environments: the training batch and the fixed evaluation scenarios (the simulator
    # on the CPU; its outputs moved to the learner's device once per step)
    device = resolve_device(cfg.get("device", "cpu"))
    ecfg = env_config(cfg)
    env = StormAirspaceEnv(ecfg, num_envs=s.n_envs, seed=cfg.seed, device=device)
    frames_per_batch = s.n_envs * ecfg.episode_steps
    total_frames = frames_per_batch * s.iterations

    # ---- filter and algorithm: networks, loss, optimisers, both policies
    f_opts = {k: v for k, v in cfg.filter.items() if k != "name"}
    with torch.random.fork_rng():  # a loaded filter must not shift the networks' init
        filt = make_filter(cfg.filter.name, config=ecfg, **f_opts)
    if hasattr(filt, "explore_escape"):  # evaluation always flies the escape turn
        filt.explore_escape = bool(cfg.train_escape)
    algo = make_algorithm(
        OmegaConf.to_container(cfg.algorithm, resolve=True),
        env=env,
        filter=filt,
        schedule=ScheduleConfig.from_schedule(s, total_frames=total_frames),
        network=cfg.network,
        cost_limit=float(cfg.cost_limit),
        device=device,
    )
    algo.loss.set_keys(reward=LEARNING_REWARD)  # Eq. 12 minus the leave penalty

    # ---- collector (each batch: fresh scenarios flown for one episode cap, so a checkpoint
    # between batches holds the whole run; collector.workers > 1: worker processes) and
    # replay buffer
    collector = make_collector(
        env=env, policy=algo.exploration_policy, frames_per_batch=frames_per_batch,
        total_frames=total_frames, postproc=LeavePenalty(penalty=float(cfg.leave_penalty)),
        workers=int(cfg.collector.workers), backend=str(cfg.collector.backend),
        ray_init=OmegaConf.to_container(cfg.collector.ray_init), seed=int(cfg.seed),
        sync=bool(cfg.collector.sync), timeout=float(cfg.collector.timeout),
        start_iteration=ckpt["counters"]["iteration"] if ckpt is not None else 0,
    )  # fmt: skip
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(s.buffer_size, device=device), batch_size=s.batch_size
    )
    state = TrainingState(algorithm=algo, buffer=buffer, env=env)
    if ckpt is not None:
        state.load_state_dict(ckpt, source=f"resume={str(cfg.resume)!r}")
        print(f"resuming {run_dir} at iteration {state.counters['iteration']} of {s.iterations}")
    else:
        print(f"run folder: {run_dir}")
    write_text_atomic(run_dir / "config.yaml", OmegaConf.to_yaml(cfg))
    counters = state.counters
    resume_step = counters["iteration"] if ckpt is not None else None
    method = run_name(cfg)  # iddpg_maf, iddpg_maf+projection, ...
    logger = RunLogger(run_dir, exp_name=method, resume_step=resume_step,
                       **cfg.logger)  # fmt: skip
    eval_env = StormAirspaceEnv(ecfg, num_envs=cfg.eval.runs, seed=cfg.eval.seed, device=device)
    # time to quality: the target goal reach (a method's is flown now, on eval_env's scenarios)
    target_spec = cfg.eval.get("target_reach")
    target = resolve_target(target_spec, config=ecfg, runs=cfg.eval.runs, seed=cfg.eval.seed)
    target_label = str(target_spec) if isinstance(target_spec, str) else ""
    if target is not None and state.ttq is not None:  # resumed after the first hit
        print(hit_line(state.ttq, target=target, label=target_label))
    elif target is not None:
        how = f" ({target_label} on the same {cfg.eval.runs} scenarios)" if target_label else ""
        print(f"time to quality: target goal reach {target:.3f}{how}")
    if cfg.cost_measure == "deterministic":  # scenarios for J_c, reseeded every iteration
        cost_env = StormAirspaceEnv(ecfg, num_envs=s.n_envs, seed=cfg.seed, device=device)
    tracker = EpisodeTracker(s.n_envs)

    def export(evaluation: dict, runs: int, name: str = "policy.pt") -> None:
        export_policy(
            run_dir / name, actor=algo.actor, actor_kwargs=algo.actor_kwargs,
            filter_name=str(cfg.filter.name), filt=filt, env_config=ecfg.to_dict(),
            filter_options={k: v for k, v in f_opts.items() if k != "path"},
            info={"algorithm": str(cfg.algorithm.name), "method": method, "eval": evaluation,
                  "eval_runs": runs, "iterations": counters["iteration"],
                  "schedule_iterations": int(s.iterations), "seed": int(cfg.seed)}
            | {k: counters[k] for k in ("frames", "episodes", "updates", "wall_s")}
            | ({} if target is None else {"time_to_quality": time_to_quality()}),
        )  # fmt: skip

    def time_to_quality() -> dict:  # the first hit, or the target not reached (yet)
        return dict(state.ttq or {"target": target, "iteration": None}, label=target_label)

    def save(evaluation: dict, runs: int) -> None:  # the checkpoint and the small policy file
        plain = OmegaConf.to_container(cfg, resolve=True)
        state.save(run_dir / "checkpoint.pt", config=plain, with_buffer=cfg.checkpoint.save_buffer)
        export(evaluation, runs)

    # ---- the loop (SIGINT / SIGTERM: checkpoint at the end of the iteration, then stop; a dead
    # collecting worker: checkpoint of the last whole iteration, then one line)
    remaining = s.iterations - counters["iteration"]
    if cfg.stop_after is not None:  # run only part of the schedule now (resume later)
        remaining = min(remaining, int(cfg.stop_after))
    bar = tqdm(
        total=s.iterations, initial=counters["iteration"], disable=not cfg.progress_bar,
        desc=method, dynamic_ncols=True,
    )  # fmt: skip
    t_iter, losses, saved = time.time(), [], counters["iteration"]
    with collector, StopSignals() as stop, stopping(save, state, run_dir, lambda: saved):
        for i, data in enumerate(collector if remaining > 0 else []):
            t_collect = time.time() - t_iter
            stats = tracker.update(data)  # Eq. 12 rewards and outcome rates of this batch
            tracker.reset()  # the next batch starts from fresh scenarios
            measured = stats  # J_c: the LOS rate of the batch's finished aircraft, or of what
            if cfg.cost_measure == "deterministic":  # evaluation will fly
                cost_env.set_seed(cfg.seed + ITERATION_SEED_STRIDE * (counters["iteration"] + 1))
                measured = stats | {"los": rollout_rates(algo.policy, cost_env)["los"]}
            algo.on_batch(measured, frames=data.numel())  # the multiplier on J_c, noise annealing
            flat = algo.replay_data(data).reshape(-1)  # n-step transitions (algorithm.n_steps)
            flat = flat[flat.get(ACTIVE).squeeze(-1).any(-1)]  # drop steps with nobody flying
            buffer.extend(flat.select(*algo.loss.in_keys, strict=False))
            if i == 0:  # once the storage exists: nothing left on another device
                check_on_device(algo.device_parts() | {"replay buffer": buffer_data(buffer)},
                                device, what="torchrl-maf train")  # fmt: skip
            t0, losses = time.time(), []
            if len(buffer) >= s.batch_size:
                batches = sample_batches(buffer, s.updates_per_batch, s.batch_size)
                losses = [algo.update(batch) for batch in batches]
            sync_policy(collector)  # worker processes fly the updated weights and noise
            seconds = dict(collect=t_collect, update=time.time() - t0,
                           iteration=time.time() - t_iter)  # fmt: skip
            row = state.record(frames=data.numel(), stats=stats, losses=losses, seconds=seconds)
            row["cost_measured"] = measured["los"]
            it = counters["iteration"]
            if cfg.eval.every and it % cfg.eval.every == 0 and it < s.iterations:
                eval_env.set_seed(cfg.eval.seed)
                ev = rollout_rates(algo.policy, eval_env)
                row.update({f"eval_{k}": v for k, v in ev.items()})
                if target is not None and state.ttq is None and ev["reached"] >= target:
                    state.ttq = first_hit([row], target)  # kept by checkpoints (resume)
                    row.update(ttq_iteration=it, ttq_frames=state.ttq["frames"],
                               ttq_minutes=state.ttq["minutes"])  # fmt: skip
                    tqdm.write(hit_line(state.ttq, target=target, label=target_label))
                if cfg.checkpoint.keep_best and state.improved(ev):
                    export(ev | {"iteration": it}, cfg.eval.runs, name="policy_best.pt")
            logger.log(row, step=it)
            bar.update(1)
            bar.set_postfix(R=f"{row['episode_reward']:.1f}", reach=f"{row['reached']:.2f}",
                            los=f"{row['los']:.3f}", **algo.postfix(row))  # fmt: skip
            if (cfg.checkpoint.every and it % cfg.checkpoint.every == 0) or stop.requested:
                save({k[5:]: v for k, v in row.items() if k.startswith("eval_")}, cfg.eval.runs)
                saved = it
            if stop.requested or i + 1 >= remaining:  # (the collector draws no unused batch)
                break
            t_iter = time.time()
    bar.close()
    if stop.requested:
        raise stop.stopped(iteration=counters["iteration"], iterations=s.iterations,
                           run_dir=run_dir)  # fmt: skip

    # ---- final evaluation (deterministic: with the escape turn), policy export, figures
    final, result = final_evaluation(
        algo.policy, config=ecfg, n_runs=cfg.eval.final_runs, seed=cfg.eval.seed,
        method=method, out_dir=run_dir, device=device,
    )  # fmt: skip
    save(final, cfg.eval.final_runs)
    print(
        f"\nfinal evaluation: {cfg.eval.final_runs} scenarios of {cfg.env.preset} "
        f"(eval.seed={cfg.eval.seed}), 95 % Wilson intervals"
    )
    print(evaluation_table(result))
    if target is not None:
        print("  " + hit_line(state.ttq, target=target, label=target_label))
    if cfg.figures:
        from torchrl_maf.plotting import plot_curves  # matplotlib only when figures are on

        print(f"  figure: {plot_curves(run_dir, cost_limit=float(cfg.cost_limit))}")
    print(f"  run folder: {run_dir}  (total {(time.time() - t_start) / 60:.1f} min)")
    print("evaluate it again on held-out scenarios (the default seed):")
    print("  " + evaluate_command(run_dir, preset=str(cfg.env.preset), overrides=env_overrides(cfg),
                                  runs=int(cfg.eval.final_runs)))  # fmt: skip
    return {
        "eval": final,
        "run_dir": str(run_dir),
        "counters": counters,
        "losses": [{k: float(v) for k, v in o.items()} for o in losses],
    }


@hydra.main(config_path=CONF, config_name="train", version_base=None)
def hydra_main(cfg: DictConfig) -> None:
    sys.exit(one_line_errors("torchrl-maf train", run, cfg, set_keys=command_line_keys()))


def main(argv: list[str] | None = None) -> int:
    """``torchrl-maf train [overrides]``: hydra overrides as arguments."""
    store_configs()  # algorithms and filters registered since the import
    return run_hydra(
        hydra_main,
        "torchrl-maf train",
        argv,
        config_dir=CONF,
        config_name="train",
        # AirspaceConfig fields (validated by make_config); ray.init keyword arguments
        open_keys=("env.overrides", "collector.ray_init"),
        check=check_train_config,
    )


if __name__ == "__main__":
    sys.exit(main())
