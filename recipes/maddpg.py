"""MADDPG from TorchRL's DDPGLoss on StormAirspaceEnv (``torchrl-maf train-maddpg``).

A library baseline in the shape of TorchRL's sota-implementations/multiagent/maddpg_iddpg.py:
env, actor and critic, exploration, collector, replay buffer, DDPGLoss with TD(0) targets and
soft updates, then the loop. Unconstrained (the reward's LOS penalties are its only safety
signal; the project's IDDPG-MAF is ``torchrl-maf train``). ``filter=NAME`` flies it behind a
filter like ``torchrl-maf train``, inside the policy the way DDPG's loss expects: actor ->
noise -> filter in the collector, actor -> filter as the loss's actor, so the critic judges the
filtered action the env executed and the actor's gradient goes through a differentiable
filter (MAF-Net), as IDDPG-MAF's does (docs/training.md, "The library baselines behind a
filter"). It shares the main recipe's
plumbing: the networks are :func:`~torchrl_maf.modules.make_actor` (shared, tanh-bounded) and
:func:`~torchrl_maf.modules.make_critic` (a Q critic per aircraft on its observation and
action, the global state and every aircraft's action, ``critic=centralised``, or only its own,
``critic=local``); the run folder is claimed with ``claim_run_dir``; rows go to
``progress.csv`` (and ``logs/``, or wandb) through ``RunLogger``, so ``torchrl-maf plot-curves
RUN_DIR`` draws them; the final score is ``eval.json`` and the policy ``policy.pt``
(``export_policy``, actor -> filter), which ``torchrl-maf evaluate --methods
policy:RUN_DIR/policy.pt`` scores again. It resumes like ``torchrl-maf train``: a
``checkpoint.pt`` (``TrainingState``: loss with its targets, both optimisers, the noise, the
counters, every RNG, and with ``checkpoint.save_buffer=true`` the replay buffer) every
``checkpoint.every`` iterations and at the end, ``resume=RUN_DIR`` and ``stop_after=N``.

    torchrl-maf train-maddpg                                  # MADDPG, paper-n8
    torchrl-maf train-maddpg critic=local env.preset=paper-n4
    torchrl-maf train-maddpg filter=maf                       # runs/maddpg+maf/<stamp>
    torchrl-maf train-maddpg resume=runs/maddpg/<stamp>       # continue a run in its own folder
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
from torchrl.envs.utils import ExplorationType
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators
from torchrl_maf_recipes._hydra import command_line_keys, run_hydra
from torchrl_maf_recipes.mappo import (
    RESUME_OVERRIDABLE,
    build_filter,
    check_filter,
    check_resume_keys,
    with_filter,
)
from tqdm import tqdm

from torchrl_maf.algorithms import store_configs
from torchrl_maf.envs import StormAirspaceEnv, make_config
from torchrl_maf.modules import make_actor, make_critic
from torchrl_maf.policies import export_policy
from torchrl_maf.training import (
    LEARNING_REWARD,
    EpisodeTracker,
    LeavePenalty,
    RunLogger,
    StopSignals,
    TrainingState,
    final_evaluation,
    one_line_errors,
    resume_run,
)
from torchrl_maf.training.checkpoint import ALGORITHM_KEYS, claim_run_dir, write_text_atomic
from torchrl_maf.training.logging import (
    check_logger_backend,
    evaluate_command,
    evaluation_table,
    quiet_storage_init,
)

CONF = str(Path(__file__).resolve().parent / "conf")
store_configs()  # the registered filters, as the hydra config group ``filter``
A = "agents"
RECIPE = "train-maddpg"
KEYS = ALGORITHM_KEYS  # the learner's checkpoint entries: loss, opt_actor, opt_critic, noise


class DDPGLearner:
    """What a resumed run restores of the learner (:class:`TrainingState`'s algorithm): the
    loss (actor, critic, their targets), both optimisers and the exploration noise (sigma)."""

    def __init__(self, loss, opt_actor, opt_critic, noise) -> None:
        self.loss, self.opt_actor, self.opt_critic, self.noise = loss, opt_actor, opt_critic, noise

    @property
    def log_values(self) -> dict[str, float]:
        return {"sigma": float(self.noise.sigma)}

    def state_dict(self) -> dict:
        return {k: getattr(self, k).state_dict() for k in KEYS}

    def load_state_dict(self, state) -> None:
        for k in KEYS:
            getattr(self, k).load_state_dict(state[k])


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
    for key in ("progress_bar", "figures", "ddpg.reset_each_batch", "checkpoint.save_buffer"):
        if not isinstance(OmegaConf.select(cfg, key), bool):
            raise ValueError(
                f"{key}={OmegaConf.select(cfg, key)!r} is invalid: expected true or false"
            )
    LeavePenalty(penalty=cfg.get("leave_penalty"))  # its own check of the value
    check_filter(cfg)  # filter.name, its options, train_escape
    check_resume_keys(cfg)  # checkpoint.every, stop_after, resume, run_dir
    env_config(cfg)  # unknown or bad AirspaceConfig fields


def algorithm_name(cfg: DictConfig) -> str:
    """``maddpg`` (centralised critic) or ``iddpg_torchrl`` (``critic=local``)."""
    return "maddpg" if cfg.critic == "centralised" else "iddpg_torchrl"


def run(cfg: DictConfig, run_dir=None, *, set_keys: list[str] | None = None) -> dict:
    """Train with the composed config (``resume``: continue that run in its own folder);
    ``set_keys`` as in ``torchrl-maf train``'s ``run``."""
    check_config(cfg)
    ckpt = None
    if cfg.resume:
        cfg, ckpt, run_dir = resume_run(
            cfg, run_dir, set_keys, check=check_config, recipe=RECIPE, keys=KEYS,
            groups=("filter",), overridable=RESUME_OVERRIDABLE,
        )  # fmt: skip
    name = with_filter(algorithm_name(cfg), cfg)  # maddpg, iddpg_torchrl+maf, ...
    claim = claim_run_dir(
        run_dir or cfg.run_dir or None, base=Path("runs") / name, resuming=ckpt is not None,
        command=f"torchrl-maf {RECIPE}",
    )  # fmt: skip
    with claim as folder, quiet_storage_init():
        return _train(cfg, name, folder, ckpt)


def _train(cfg: DictConfig, name: str, run_dir: Path, ckpt: dict | None = None) -> dict:
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.torch_threads)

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
    filt, f_opts = build_filter(cfg, ecfg)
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
        TensorDictSequential(actor, noise, filt),  # the noise before the filter, as train's
        frames_per_batch=d.frames_per_batch,
        total_frames=d.frames_per_batch * cfg.schedule.iterations,
        reset_at_each_iter=d.reset_each_batch,
        auto_register_policy_transforms=False,
        postproc=LeavePenalty(penalty=float(cfg.leave_penalty)),  # train's learning reward
    )
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(d.buffer_size), batch_size=d.batch_size
    )

    # ---- loss: per-aircraft reward and flags (each aircraft's own flight ends when it finishes).
    # Its actor is actor -> filter: the critic learns Q of the filtered action the env flew
    # (what the buffer holds under ("agents", "action")), and the actor loss differentiates
    # Q(s, filter(actor(s))) through a differentiable filter
    loss = DDPGLoss(
        actor_network=TensorDictSequential(actor, filt), value_network=critic, delay_value=True,
        loss_function="l2",
    )  # fmt: skip
    # TorchRL runs a loss under DETERMINISTIC; this one sees the filter as it was collected
    # (RANDOM: without the escape turn when train_escape=false), as train's loss does
    loss.deterministic_sampling_mode = ExplorationType.RANDOM
    loss.set_keys(
        state_action_value=(A, "state_action_value"),
        reward=LEARNING_REWARD,  # Eq. 12 minus the leave penalty, as train's loss
        done=(A, "done"),
        terminated=(A, "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=d.gamma)
    target = SoftUpdate(loss, tau=d.tau)
    learned = [p for p in loss.actor_network_params.flatten_keys().values() if p.requires_grad]
    opt_actor = torch.optim.Adam(learned, lr=d.lr_actor)  # the actor's, not a frozen filter's
    opt_critic = torch.optim.Adam(loss.value_network_params.flatten_keys().values(), lr=d.lr_critic)

    # ---- the run's state (the replay buffer only with checkpoint.save_buffer), resume
    learner = DDPGLearner(loss, opt_actor, opt_critic, noise)
    state = TrainingState(algorithm=learner, buffer=buffer, env=env, recipe=RECIPE, keys=KEYS)
    if ckpt is not None:
        state.load_state_dict(ckpt, source=f"resume={str(cfg.resume)!r}")
        collector.update_policy_weights_()
        if not d.reset_each_batch:  # the scenarios in flight were not saved: fresh ones
            collector.reset()
        print(f"resuming {run_dir} at iteration {state.counters['iteration']} of "
              f"{cfg.schedule.iterations}")  # fmt: skip
    else:
        print(f"run folder: {run_dir}")
    write_text_atomic(run_dir / "config.yaml", OmegaConf.to_yaml(cfg))
    counters = state.counters
    logger = RunLogger(
        run_dir, exp_name=name, resume_step=counters["iteration"] if ckpt is not None else None,
        **OmegaConf.to_container(cfg.logger),
    )  # fmt: skip
    tracker = EpisodeTracker(cfg.schedule.n_envs)

    def export(evaluation: dict, runs: int) -> None:
        export_policy(
            run_dir / "policy.pt", actor=actor, actor_kwargs=actor_kwargs,
            filter_name=str(cfg.filter.name), filt=filt, env_config=ecfg.to_dict(),
            filter_options=f_opts,
            info={"algorithm": algorithm_name(cfg), "method": name, "eval": evaluation, "eval_runs": runs,
                  "iterations": counters["iteration"],
                  "schedule_iterations": int(cfg.schedule.iterations)}
            | {k: counters[k] for k in ("frames", "episodes", "updates", "wall_s")},
        )  # fmt: skip

    def save() -> None:  # the checkpoint (the state between two iterations) and the policy
        plain = OmegaConf.to_container(cfg, resolve=True)
        state.save(run_dir / "checkpoint.pt", config=plain, with_buffer=cfg.checkpoint.save_buffer)
        export({}, 0)

    # ---- the loop
    remaining = cfg.schedule.iterations - counters["iteration"]
    if cfg.stop_after is not None:  # run only part of the schedule now (resume later)
        remaining = min(remaining, int(cfg.stop_after))
    bar = tqdm(total=cfg.schedule.iterations, initial=counters["iteration"],
               disable=not cfg.progress_bar, desc=name, dynamic_ncols=True)  # fmt: skip
    t_iter, saved = time.time(), ckpt is not None
    with StopSignals(command="torchrl-maf train-maddpg") as stop:
        for i, batch in enumerate(collector if remaining > 0 else []):
            t_collect = time.time() - t_iter
            stats = tracker.update(batch)
            if d.reset_each_batch:
                tracker.reset()  # the next batch starts from fresh scenarios
            buffer.extend(batch.reshape(-1))
            t0, losses = time.time(), []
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
            seconds = dict(
                collect=t_collect, update=time.time() - t0, iteration=time.time() - t_iter
            )
            row = state.record(frames=batch.numel(), stats=stats, losses=losses, seconds=seconds)
            it = counters["iteration"]
            logger.log(row, step=it)
            bar.update(1)
            live = dict(R=f"{row['episode_reward']:.1f}", reach=f"{row['reached']:.2f}",
                        los=f"{row['los']:.3f}")  # fmt: skip
            bar.set_postfix(**live)
            if bar.disable:  # no bar: one line per iteration
                print(f"it {it:4d}  " + "  ".join(f"{k} {v}" for k, v in live.items()), flush=True)
            saved = bool(cfg.checkpoint.every) and it % cfg.checkpoint.every == 0
            if saved or stop.requested:  # SIGTERM / Ctrl-C: the checkpoint, then stop
                save()
                saved = True
            if stop.requested or i + 1 >= remaining:  # (the collector flies no unused batch)
                break
            t_iter = time.time()
    bar.close()
    collector.shutdown()
    if not saved:  # the last iteration's state, before the final evaluation
        save()
    if stop.requested:
        raise stop.stopped(iteration=counters["iteration"],
                           iterations=cfg.schedule.iterations, run_dir=run_dir)  # fmt: skip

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
    export(final, int(cfg.eval.runs))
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
    return {"eval": res, "run_dir": str(run_dir), "counters": counters}


@hydra.main(config_path=CONF, config_name="maddpg", version_base=None)
def hydra_main(cfg: DictConfig) -> None:
    sys.exit(one_line_errors("torchrl-maf train-maddpg", run, cfg, set_keys=command_line_keys()))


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
