"""MAPPO and IPPO from TorchRL's ClipPPOLoss on StormAirspaceEnv (``torchrl-maf train-mappo``).

A library baseline in the shape of TorchRL's sota-implementations/multiagent/mappo_ippo.py:
env, policy, critic, collector, ClipPPOLoss with GAE, the loop. Unconstrained by default (the
reward's LOS penalties are its only safety signal); ``cost_critic=true`` trains the Lagrangian
PPO (:class:`~torchrl_maf.objectives.PPOLagrangianLoss`: a cost value head, a cost advantage,
the multiplier on the batch's LOS rate), and ``filter=NAME`` flies it behind a filter like
``torchrl-maf train`` (the filter is part of the environment for PPO: the env executes the
filtered action, the loss keeps the sampled action and its log-probability; docs/training.md,
"The library baselines behind a filter"). It shares the main recipe's plumbing: the run
folder (``claim_run_dir``), ``progress.csv`` and ``logs/`` (or wandb) through ``RunLogger``, so
``torchrl-maf plot-curves RUN_DIR`` draws them, the final score ``eval.json`` and a policy file
``policy.pt`` (``export_policy``), which ``torchrl-maf evaluate --methods
policy:RUN_DIR/policy.pt`` scores again, and it resumes like ``torchrl-maf train``: a
``checkpoint.pt`` (``TrainingState``: loss, optimiser, minibatch sampler, counters, every RNG)
every ``checkpoint.every`` iterations and at the end, ``resume=RUN_DIR`` and ``stop_after=N``.

Networks, and why two are the recipe's own:

* The policy's deterministic part is :func:`~torchrl_maf.modules.make_actor`, the main
  recipe's shared actor ``tanh(mlp(obs))``. PPO needs a distribution, so its ``mlp`` (before
  the tanh) is the loc of a TanhNormal on [-1, 1] whose deterministic action is exactly
  ``tanh(loc)``, and a learned state-independent scale is added. The exported file holds that
  actor: it flies the policy's deterministic action and loads with the usual loader.
* The critic is a state value V, not :func:`~torchrl_maf.modules.make_critic`'s Q(s, a). For
  MAPPO it reads the global ``"state"`` plus a one-hot of the aircraft (one shared MLP that
  can still tell the aircraft apart: rewards are per aircraft), for IPPO the local observation.

    torchrl-maf train-mappo                                  # MAPPO, paper-n8, ~30 iterations
    torchrl-maf train-mappo variant=ippo env.preset=paper-n4 schedule.iterations=100
    torchrl-maf train-mappo filter=maf                       # runs/mappo+maf/<stamp>
    torchrl-maf train-mappo cost_critic=true filter=maf      # runs/mappo_lag+maf/<stamp>
    torchrl-maf train-mappo resume=runs/mappo/<stamp>        # continue a run in its own folder
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal
from torchrl.objectives import ClipPPOLoss, ValueEstimators
from torchrl_maf_recipes._hydra import command_line_keys, run_hydra
from tqdm import tqdm

from torchrl_maf.algorithms import make_lagrange, store_configs
from torchrl_maf.envs import StormAirspaceEnv, make_config
from torchrl_maf.filters import RAW_ACTION_KEY, filter_options, make_filter
from torchrl_maf.modules import make_actor
from torchrl_maf.objectives import PPOLagrangianLoss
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
from torchrl_maf.training.checkpoint import claim_run_dir, write_text_atomic
from torchrl_maf.training.logging import (
    check_logger_backend,
    evaluate_command,
    evaluation_table,
    quiet_storage_init,
)

CONF = str(Path(__file__).resolve().parent / "conf")
store_configs()  # the registered filters, as the hydra config group ``filter``
A = "agents"
RECIPE = "train-mappo"
#: the key the loss reads the action from: the one the policy sampled (the filter keeps it
#: there and writes what the env executes to ("agents", "action"))
SAMPLED_ACTION = RAW_ACTION_KEY
#: the learner's entries of this recipe's checkpoint (TrainingState adds counters, RNG, ...)
KEYS = ("loss", "optim")
#: the loss terms logged per iteration (the Lagrangian PPO's cost critic and mean A_c too)
LOGGED_LOSSES = ("loss_objective", "loss_critic", "loss_entropy", "loss_cost_critic",
                 "cost_advantage")  # fmt: skip
#: what a resumed run may change (how it runs now, not what it trains)
RESUME_OVERRIDABLE = ("resume", "run_dir", "stop_after", "progress_bar", "figures",
                      "torch_threads", "logger", "checkpoint", "eval.runs")  # fmt: skip


class PPOLearner:
    """What a resumed run restores of the learner (:class:`TrainingState`'s algorithm): the
    loss (policy, its scale, critic) and the optimiser."""

    def __init__(self, loss: ClipPPOLoss, optim: torch.optim.Optimizer) -> None:
        self.loss, self.optim = loss, optim

    @property
    def log_values(self) -> dict[str, float]:
        """The multiplier of the Lagrangian PPO (no exploration noise either way)."""
        lag = getattr(self.loss, "lagrange", None)
        return {} if lag is None else {"lagrangian": float(lag.value)}

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "optim": self.optim.state_dict()}

    def load_state_dict(self, state) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optim.load_state_dict(state["optim"])


class StateToAgents(torch.nn.Module):
    """[..., state] -> [..., n_agents, state + n_agents]: the global state plus a one-hot of
    the aircraft, so a shared critic can tell the aircraft apart."""

    def __init__(self, n_agents: int) -> None:
        super().__init__()
        self.n = n_agents
        self.register_buffer("eye", torch.eye(n_agents))

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        s = state.unsqueeze(-2).expand(*state.shape[:-1], self.n, state.shape[-1])
        return torch.cat([s, self.eye.expand(*state.shape[:-1], self.n, self.n)], -1)


def make_policy(actor: TensorDictModule, spec) -> ProbabilisticActor:
    """PPO's stochastic policy around a :func:`~torchrl_maf.modules.make_actor` actor: its mlp
    (shared weights, before the tanh) is the loc of a TanhNormal on [-1, 1], whose
    deterministic action ``tanh(loc)`` is the actor's own output; the scale is learned and
    state-independent."""
    loc_scale = torch.nn.Sequential(
        actor.module[0], AddStateIndependentNormalScale(1, scale_mapping="biased_softplus_1.0")
    )
    return ProbabilisticActor(
        TensorDictModule(
            loc_scale, in_keys=[(A, "observation")], out_keys=[(A, "loc"), (A, "scale")]
        ),
        in_keys=[(A, "loc"), (A, "scale")],
        out_keys=[(A, "action")],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0},
        return_log_prob=True,
        spec=spec,
    )


def make_value(
    env: StormAirspaceEnv, cfg: DictConfig, out_key=(A, "state_value")
) -> TensorDictModule:
    """MAPPO: V of each aircraft from the global state (and its one-hot); IPPO: from its own
    observation. One shared MLP either way (``out_key``: the reward's value, or the cost's)."""
    mappo = cfg.variant == "mappo"
    key = "state" if mappo else (A, "observation")
    n_in = env.observation_spec[key].shape[-1] + (env.n_agents if mappo else 0)
    mlp = MultiAgentMLP(
        n_agent_inputs=n_in,
        n_agent_outputs=1,
        n_agents=env.n_agents,
        centralized=False,
        share_params=True,
        depth=cfg.network.depth,
        num_cells=cfg.network.num_cells,
        activation_class=torch.nn.Tanh,
    )
    net = torch.nn.Sequential(StateToAgents(env.n_agents), mlp) if mappo else mlp
    return TensorDictModule(net, in_keys=[key], out_keys=[out_key])


def env_config(cfg: DictConfig):
    return make_config(preset=cfg.env.preset, **(OmegaConf.to_container(cfg.env.overrides) or {}))


def with_filter(name: str, cfg: DictConfig) -> str:
    """A baseline run's name: ``name``, then ``+FILTER`` unless it flies the identity (the
    recipes' default), like :func:`torchrl_maf.training.checks.run_name`."""
    filt = str(cfg.filter.name)
    return name if filt == "identity" else f"{name}+{filt}"


def algorithm_name(cfg: DictConfig) -> str:
    """``mappo`` / ``ippo``, then ``_lag`` with the cost critic (``mappo_lag``)."""
    return str(cfg.variant) + ("_lag" if cfg.cost_critic else "")


def run_name(cfg: DictConfig) -> str:
    """The algorithm, then ``+FILTER`` (``mappo_lag+maf``): the run folder, the method."""
    return with_filter(algorithm_name(cfg), cfg)


def build_filter(cfg: DictConfig, ecfg):
    """The filter of ``filter=NAME`` with its options; its escape turn while exploring is
    ``train_escape`` (evaluation always flies it), as in ``torchrl-maf train``."""
    opts = {k: v for k, v in cfg.filter.items() if k != "name"}
    with torch.random.fork_rng():  # a loaded filter must not shift the networks' init
        filt = make_filter(str(cfg.filter.name), config=ecfg, **opts)
    if hasattr(filt, "explore_escape"):
        filt.explore_escape = bool(cfg.train_escape)
    return filt, {k: v for k, v in opts.items() if k != "path"}


def check_filter(cfg: DictConfig) -> None:
    """``filter.name`` registered, its options its factory's, ``train_escape`` a bool."""
    filt = dict(OmegaConf.to_container(cfg.filter, resolve=True) or {})
    known = filter_options(filt.get("name"))  # a ValueError names the registered filters
    unknown = sorted(set(filt) - {"name"} - set(known))
    if unknown:
        raise ValueError(
            f"filter {filt['name']!r} has no option(s) {unknown}; its options: {sorted(known)}"
        )
    if not isinstance(cfg.get("train_escape"), bool):
        raise ValueError(
            f"train_escape={cfg.get('train_escape')!r} is invalid: expected true or false"
        )


def check_config(cfg: DictConfig) -> None:
    """Fail before any work on a value that would break the run later."""
    if cfg.variant not in ("mappo", "ippo"):
        raise ValueError(f"variant={cfg.variant!r} is invalid: expected 'mappo' or 'ippo'")
    check_logger_backend(cfg.logger.backend)  # unknown, or its module not installed
    for key in (
        "schedule.iterations",
        "schedule.n_envs",
        "eval.runs",
        "ppo.epochs",
        "ppo.minibatch_size",
    ):
        v = OmegaConf.select(cfg, key)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{key}={v!r} is invalid: expected an integer >= 1")
    for key in ("progress_bar", "figures", "ppo.reset_each_batch", "cost_critic"):
        if not isinstance(OmegaConf.select(cfg, key), bool):
            raise ValueError(
                f"{key}={OmegaConf.select(cfg, key)!r} is invalid: expected true or false"
            )
    LeavePenalty(penalty=cfg.get("leave_penalty"))  # its own check of the value
    check_filter(cfg)
    make_multiplier(cfg)  # cost_limit and the lagrange block
    check_resume_keys(cfg)
    env_config(cfg)  # unknown or bad AirspaceConfig fields


def make_multiplier(cfg: DictConfig):
    """The Lagrange multiplier of ``lagrange.*`` on the LOS rate with limit ``cost_limit``."""
    limit = cfg.get("cost_limit")
    ok = isinstance(limit, (int, float)) and not isinstance(limit, bool) and 0 <= limit < 1
    if not ok:
        raise ValueError(f"cost_limit={limit!r} is invalid: expected 0 <= value < 1 (a LOS rate)")
    try:
        return make_lagrange(OmegaConf.to_container(cfg.lagrange), cost_limit=float(limit))
    except ValueError as err:  # its messages name train's algorithm.lagrange block
        raise ValueError(str(err).replace("algorithm.lagrange", "lagrange")) from None


def check_resume_keys(cfg: DictConfig) -> None:
    """``checkpoint.every``, ``stop_after``, ``resume`` and ``run_dir`` (train's rules; the
    MADDPG recipe shares them)."""
    every = OmegaConf.select(cfg, "checkpoint.every")
    if not isinstance(every, int) or isinstance(every, bool) or every < 0:
        raise ValueError(f"checkpoint.every={every!r} is invalid: expected an integer >= 0")
    stop = cfg.get("stop_after")
    if stop is not None and (not isinstance(stop, int) or isinstance(stop, bool) or stop < 1):
        raise ValueError(f"stop_after={stop!r} is invalid: expected an integer >= 1")
    for key in ("resume", "run_dir"):
        v = cfg.get(key)
        if v is not None and not (isinstance(v, str) and v):
            raise ValueError(f"{key}={v!r} is invalid: expected a path or null")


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
    name = run_name(cfg)  # mappo, ippo_lag, mappo+maf, ...
    claim = claim_run_dir(
        run_dir or cfg.run_dir or None, base=Path("runs") / name,
        resuming=ckpt is not None, command=f"torchrl-maf {RECIPE}",
    )  # fmt: skip
    with claim as folder, quiet_storage_init():
        return _train(cfg, name, folder, ckpt)


def _train(cfg: DictConfig, name: str, run_dir: Path, ckpt: dict | None = None) -> dict:
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.torch_threads)

    # ---- env, policy (make_actor's network as the TanhNormal's loc), critic
    ecfg = env_config(cfg)
    env = StormAirspaceEnv(ecfg, num_envs=cfg.schedule.n_envs, seed=cfg.seed)
    actor_kwargs = dict(
        obs_dim=env.observation_spec[A, "observation"].shape[-1],
        n_agents=env.n_agents,
        share_params=True,
        num_cells=cfg.network.num_cells,
        depth=cfg.network.depth,
    )
    actor = make_actor(**actor_kwargs)  # tanh(mlp(obs)): the exported, deterministic policy
    policy = make_policy(actor, env.full_action_spec_unbatched[A, "action"])
    critic = make_value(env, cfg)
    if cfg.cost_critic:  # (built only then: the default run's networks start as before)
        cost_critic = make_value(env, cfg, out_key=PPOLagrangianLoss.default_keys.cost_value)
    # the filter after the sampled action: it keeps that under SAMPLED_ACTION (the loss's
    # action, whose log-prob the policy wrote) and gives the env the filtered one
    filt, f_opts = build_filter(cfg, ecfg)

    # ---- collector, buffer, loss (per-aircraft reward and done flags)
    p = cfg.ppo
    collector = Collector(
        env,
        TensorDictSequential(policy, filt),
        frames_per_batch=p.frames_per_batch,
        total_frames=p.frames_per_batch * cfg.schedule.iterations,
        reset_at_each_iter=p.reset_each_batch,
        auto_register_policy_transforms=False,
        postproc=LeavePenalty(penalty=float(cfg.leave_penalty)),  # train's learning reward
    )
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(p.frames_per_batch),
        sampler=SamplerWithoutReplacement(),
        batch_size=p.minibatch_size,
    )
    ppo_kw = dict(clip_epsilon=p.clip_epsilon, entropy_coeff=p.entropy_coef,
                  normalize_advantage=False)  # fmt: skip
    if cfg.cost_critic:  # OmniSafe's PPOLag: (A_r - lambda A_c) / (1 + lambda)
        loss = PPOLagrangianLoss(
            policy, critic, cost_critic, lagrange=make_multiplier(cfg), **ppo_kw
        )
    else:
        loss = ClipPPOLoss(actor_network=policy, critic_network=critic, **ppo_kw)
    loss.set_keys(
        reward=LEARNING_REWARD,  # Eq. 12 minus the leave penalty, as train's loss
        action=SAMPLED_ACTION,
        sample_log_prob=(A, "action_log_prob"),
        value=(A, "state_value"),
        done=(A, "done"),
        terminated=(A, "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.GAE, gamma=p.gamma, lmbda=p.lmbda)
    optim = torch.optim.Adam(loss.parameters(), lr=p.lr)

    # ---- the run's state (on-policy: no batch data; the minibatch sampler's position), resume
    state = TrainingState(
        algorithm=PPOLearner(loss, optim), buffer=buffer.sampler, env=env, recipe=RECIPE,
        keys=KEYS,
    )  # fmt: skip
    if ckpt is not None:
        state.load_state_dict(ckpt, source=f"resume={str(cfg.resume)!r}")
        collector.update_policy_weights_()
        if not p.reset_each_batch:  # the scenarios in flight were not saved: fresh ones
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
        state.save(run_dir / "checkpoint.pt", config=plain, with_buffer=True)
        export({}, 0)

    # ---- the loop
    remaining = cfg.schedule.iterations - counters["iteration"]
    if cfg.stop_after is not None:  # run only part of the schedule now (resume later)
        remaining = min(remaining, int(cfg.stop_after))
    bar = tqdm(total=cfg.schedule.iterations, initial=counters["iteration"],
               disable=not cfg.progress_bar, desc=name, dynamic_ncols=True)  # fmt: skip
    t_iter, saved = time.time(), ckpt is not None
    with StopSignals(command="torchrl-maf train-mappo") as stop:
        for i, batch in enumerate(collector if remaining > 0 else []):
            t_collect = time.time() - t_iter
            stats = tracker.update(batch)
            if p.reset_each_batch:
                tracker.reset()  # the next batch starts from fresh scenarios
            if cfg.cost_critic:
                if stats["aircraft_done"]:  # J_c: the batch's per-aircraft LOS rate, as train's
                    loss.lagrange.update(stats["los"])
                loss.estimate(batch)  # the reward's and the cost's GAE
            else:
                with torch.no_grad():
                    loss.value_estimator(
                        batch,
                        params=loss.critic_network_params,
                        target_params=loss.target_critic_network_params,
                    )
            buffer.extend(batch.reshape(-1))
            t0, losses = time.time(), []
            for _ in range(p.epochs * max(1, batch.numel() // p.minibatch_size)):
                out = loss(buffer.sample())
                total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
                if cfg.cost_critic:
                    total = total + out["loss_cost_critic"]
                optim.zero_grad()
                total.backward()
                torch.nn.utils.clip_grad_norm_(loss.parameters(), p.max_grad_norm)
                optim.step()
                losses.append(out.select(*LOGGED_LOSSES, strict=False).detach())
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
            if cfg.cost_critic:
                live["lam"] = f"{row['lagrangian']:.2f}"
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

    # ---- final evaluation of the deterministic policy (eval.json) and the policy file
    final, res = final_evaluation(
        TensorDictSequential(actor, filt),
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


@hydra.main(config_path=CONF, config_name="mappo", version_base=None)
def hydra_main(cfg: DictConfig) -> None:
    sys.exit(one_line_errors("torchrl-maf train-mappo", run, cfg, set_keys=command_line_keys()))


def main(argv: list[str] | None = None) -> int:
    return run_hydra(
        hydra_main,
        "torchrl-maf train-mappo",
        argv,
        config_dir=CONF,
        config_name="mappo",
        open_keys=("env.overrides",),  # AirspaceConfig fields, validated when the config is built
        check=check_config,
    )


if __name__ == "__main__":
    sys.exit(main())
