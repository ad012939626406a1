"""MADDPG from TorchRL's DDPGLoss on StormAirspaceEnv (``torchrl-maf train-maddpg``).

A library baseline in the shape of TorchRL's sota-implementations/multiagent/maddpg_iddpg.py:
env, actor and critic, exploration, collector, replay buffer, DDPGLoss with TD(0) targets and
soft updates, then the loop. Unconstrained (the reward's LOS penalties are its only safety
signal; the project's IDDPG-MAF is ``torchrl-maf train``). It shares the main recipe's
plumbing: the networks are :func:`~torchrl_maf.modules.make_actor` (shared, tanh-bounded) and
:func:`~torchrl_maf.modules.make_critic` (a Q critic per aircraft on its observation and
action, the global state and every aircraft's action, ``critic=centralised``, or only its own,
``critic=local``); the run folder is claimed with ``claim_run_dir``; rows go to
``progress.csv`` (and ``logs/``, or wandb) through ``RunLogger``, so ``torchrl-maf plot-curves
RUN_DIR`` draws them; the final score is ``eval.json`` and the policy ``policy.pt``
(``export_policy``, actor -> identity filter), which ``torchrl-maf evaluate --methods
policy:RUN_DIR/policy.pt`` scores again. No ``checkpoint.pt``: these baselines do not resume.

    torchrl-maf train-maddpg                                  # MADDPG, paper-n8
    torchrl-maf train-maddpg critic=local env.preset=paper-n4
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators
from torchrl_maf_recipes._hydra import run_hydra
from tqdm import tqdm

from torchrl_maf.envs import StormAirspaceEnv, make_config
from torchrl_maf.filters import make_filter
from torchrl_maf.modules import make_actor, make_critic
from torchrl_maf.policies import export_policy
from torchrl_maf.training import EpisodeTracker, RunLogger, final_evaluation
from torchrl_maf.training.checkpoint import claim_run_dir, write_text_atomic
from torchrl_maf.training.logging import (
    check_logger_backend,
    evaluate_command,
    evaluation_table,
    quiet_storage_init,
)

CONF = str(Path(__file__).resolve().parent / "conf")
A = "agents"
STATS = ("episode_reward", "reached", "aircraft_los", "storm_los", "los", "cost_rate")


def env_config(cfg: DictConfig):
    return make_config(preset=cfg.env.preset, **(OmegaConf.to_container(cfg.env.overrides) or {}))


def check_config(cfg: DictConfig) -> None:
    """Fail before any work on a value that would break the run later."""
    if cfg.critic not in ("centralised", "local"):
        raise ValueError(f"critic={cfg.critic!r} is invalid: expected 'centralised' or 'local'")
    check_logger_backend(cfg.logger.backend)  # unknown, or its module not installed
    for key in ("schedule.iterations", "schedule.n_envs", "eval.runs"):
        v = OmegaConf.select(cfg, key)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{key}={v!r} is invalid: expected an integer >= 1")
    for key in ("progress_bar", "figures"):
        if not isinstance(OmegaConf.select(cfg, key), bool):
            raise ValueError(
                f"{key}={OmegaConf.select(cfg, key)!r} is invalid: expected true or false"
            )
    env_config(cfg)  # unknown or bad AirspaceConfig fields


def run(cfg: DictConfig) -> dict:
    check_config(cfg)
    name = "maddpg" if cfg.critic == "centralised" else "iddpg_torchrl"
    with (
        claim_run_dir(cfg.run_dir or None, base=Path("runs") / name) as run_dir,
        quiet_storage_init(),
    ):
        return _train(cfg, name, run_dir)


def _train(cfg: DictConfig, name: str, run_dir: Path) -> dict:
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.torch_threads)
    write_text_atomic(run_dir / "config.yaml", OmegaConf.to_yaml(cfg))
    print(f"run folder: {run_dir}")

    # ---- env, networks (the main recipe's builders), exploration
    ecfg = env_config(cfg)
    env = StormAirspaceEnv(ecfg, num_envs=cfg.schedule.n_envs, seed=cfg.seed)
    actor_kwargs = dict(
        obs_dim=env.observation_spec[A, "observation"].shape[-1],
        n_agents=env.n_agents,
        share_params=True,
        num_cells=cfg.network.num_cells,
        depth=cfg.network.depth,
    )
    actor = make_actor(**actor_kwargs)
    critic = make_critic(
        **actor_kwargs,
        state_dim=env.observation_spec["state"].shape[-1],
        centralised=cfg.critic == "centralised",
    )
    filt = make_filter("identity", config=ecfg)  # unconstrained: the exported policy has none
    d = cfg.ddpg
    noise = AdditiveGaussianModule(
        spec=env.full_action_spec_unbatched[A, "action"],
        sigma_init=d.noise_init,
        sigma_end=d.noise_end,
        annealing_num_steps=d.noise_steps,
        action_key=(A, "action"),
    )
    collector = Collector(
        env,
        TensorDictSequential(actor, noise),
        frames_per_batch=d.frames_per_batch,
        total_frames=d.frames_per_batch * cfg.schedule.iterations,
        auto_register_policy_transforms=False,
    )
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(d.buffer_size), batch_size=d.batch_size
    )

    # ---- loss: per-aircraft reward and flags (each aircraft's own flight ends when it finishes)
    loss = DDPGLoss(actor_network=actor, value_network=critic, delay_value=True, loss_function="l2")
    loss.set_keys(
        state_action_value=(A, "state_action_value"),
        reward=(A, "reward"),
        done=(A, "done"),
        terminated=(A, "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=d.gamma)
    target = SoftUpdate(loss, tau=d.tau)
    opt_actor = torch.optim.Adam(loss.actor_network_params.flatten_keys().values(), lr=d.lr_actor)
    opt_critic = torch.optim.Adam(loss.value_network_params.flatten_keys().values(), lr=d.lr_critic)
    logger = RunLogger(run_dir, exp_name=name, **OmegaConf.to_container(cfg.logger))
    tracker = EpisodeTracker(cfg.schedule.n_envs)

    # ---- the loop
    bar = tqdm(total=cfg.schedule.iterations, disable=not cfg.progress_bar, desc=name,
               dynamic_ncols=True)  # fmt: skip
    t0, counters = time.time(), {"frames": 0, "episodes": 0, "updates": 0, "wall_s": 0.0}
    for it, batch in enumerate(collector, start=1):
        stats = tracker.update(batch)
        buffer.extend(batch.reshape(-1))
        losses = []
        for _ in range(d.updates_per_batch if len(buffer) >= d.batch_size else 0):
            out = loss(buffer.sample())
            # the actor loss reads detached critic parameters: one backward serves both
            opt_critic.zero_grad()
            opt_actor.zero_grad()
            (out["loss_value"] + out["loss_actor"]).backward()
            opt_critic.step()
            opt_actor.step()
            target.step()
            losses.append(out.select("loss_actor", "loss_value").detach())
        noise.step(batch.numel())
        collector.update_policy_weights_()
        counters["frames"] += batch.numel()
        counters["episodes"] += stats["episodes_done"]
        counters["updates"] += len(losses)
        counters["wall_s"] = round(time.time() - t0, 2)
        row = {
            "iteration": it,
            **counters,
            **{k: stats[k] for k in STATS},
            "sigma": float(noise.sigma),
        }
        if losses:
            row.update({k: float(v) for k, v in torch.stack(losses).mean(0).items()})
        logger.log(row, step=it)
        bar.update(1)
        live = dict(R=f"{row['episode_reward']:.1f}", reach=f"{row['reached']:.2f}",
                    los=f"{row['los']:.3f}")  # fmt: skip
        bar.set_postfix(**live)
        if bar.disable:  # no bar: one line per iteration
            print(f"it {it:4d}  " + "  ".join(f"{k} {v}" for k, v in live.items()), flush=True)
    bar.close()
    collector.shutdown()

    # ---- final evaluation (eval.json) and the policy file
    policy = TensorDictSequential(actor, filt)
    final, res = final_evaluation(
        policy,
        config=ecfg,
        n_runs=cfg.eval.runs,
        seed=cfg.eval.seed,
        method=f"policy:{name}",
        out_dir=run_dir,
    )
    export_policy(
        run_dir / "policy.pt",
        actor=actor,
        actor_kwargs=actor_kwargs,
        filter_name="identity",
        filt=filt,
        env_config=ecfg.to_dict(),
        info={"algorithm": name, "eval": final, "eval_runs": cfg.eval.runs, **counters},
    )
    print(
        f"\nfinal evaluation: {cfg.eval.runs} scenarios of {cfg.env.preset} "
        f"(eval.seed={cfg.eval.seed}), 95 % Wilson intervals"
    )
    print(evaluation_table(res, method=name))
    if cfg.figures:
        from torchrl_maf.plotting import plot_curves  # matplotlib only when figures are on

        print(f"  figure: {plot_curves(run_dir)}")
    print(f"  run folder: {run_dir}")
    print("evaluate it again on held-out scenarios (the default seed):")
    overrides = OmegaConf.to_container(cfg.env.overrides, resolve=True) or {}
    print("  " + evaluate_command(run_dir, preset=str(cfg.env.preset), overrides=overrides,
                                  runs=int(cfg.eval.runs)))  # fmt: skip
    return {"eval": res, "run_dir": str(run_dir)}


@hydra.main(config_path=CONF, config_name="maddpg", version_base=None)
def hydra_main(cfg: DictConfig) -> None:
    try:
        run(cfg)
    except ValueError as err:
        print(f"torchrl-maf train-maddpg: {err}", file=sys.stderr)
        sys.exit(2)


def main(argv: list[str] | None = None) -> int:
    return run_hydra(
        hydra_main,
        "torchrl-maf train-maddpg",
        argv,
        config_dir=CONF,
        config_name="maddpg",
        open_keys=("env.overrides",),  # AirspaceConfig fields, validated when the config is built
        check=check_config,
    )


if __name__ == "__main__":
    sys.exit(main())
