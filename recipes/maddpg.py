"""MADDPG from TorchRL's building blocks on StormAirspaceEnv (a library baseline).

Follows TorchRL's sota-implementations/multiagent/maddpg_iddpg.py: a shared deterministic
actor (MultiAgentMLP on the local observation, tanh), a Q critic per aircraft that reads
every aircraft's observation and action (``critic=centralised``, MADDPG) or only its own
(``critic=local``), AdditiveGaussianModule exploration annealed 1 -> 0.03, a replay buffer,
DDPGLoss with TD(0) targets and soft updates. Unconstrained (no cost critic, no filter):
the project's IDDPG-MAF recipe is recipes/train.py. Scored at the end with the evaluation
protocol (``eval.json`` in the run folder).

    python -m torchrl_maf_recipes.maddpg                      # MADDPG, paper-n8
    python -m torchrl_maf_recipes.maddpg critic=local env.preset=paper-n4
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import AdditiveGaussianModule, MultiAgentMLP
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators

from torchrl_maf.cli import run_hydra
from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.evaluation import evaluate
from torchrl_maf.training.checkpoint import new_run_dir
from torchrl_maf.training.metrics import batch_outcomes

CONF = str(Path(__file__).resolve().parent / "conf")
A = "agents"


def make_actor(env: StormAirspaceEnv, cfg: DictConfig) -> TensorDictModule:
    net = torch.nn.Sequential(
        MultiAgentMLP(
            n_agent_inputs=env.sim.obs_dim,
            n_agent_outputs=1,
            n_agents=env.n_agents,
            centralized=False,
            share_params=True,
            depth=cfg.network.depth,
            num_cells=cfg.network.num_cells,
            activation_class=torch.nn.Tanh,
        ),
        torch.nn.Tanh(),
    )
    return TensorDictModule(net, in_keys=[(A, "observation")], out_keys=[(A, "action")])


class _Cat(torch.nn.Module):
    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return torch.cat([obs, action], -1)


def make_critic(env: StormAirspaceEnv, cfg: DictConfig) -> TensorDictSequential:
    centralised = cfg.critic == "centralised"
    cat = TensorDictModule(
        _Cat(), in_keys=[(A, "observation"), (A, "action")], out_keys=[(A, "obs_action")]
    )
    q = TensorDictModule(
        MultiAgentMLP(
            n_agent_inputs=env.sim.obs_dim + 1,
            n_agent_outputs=1,
            n_agents=env.n_agents,
            centralized=centralised,
            share_params=True,
            depth=cfg.network.depth,
            num_cells=cfg.network.num_cells,
            activation_class=torch.nn.Tanh,
        ),
        in_keys=[(A, "obs_action")],
        out_keys=[(A, "state_action_value")],
    )
    return TensorDictSequential(cat, q)


def run(cfg: DictConfig) -> dict:
    if cfg.critic not in ("centralised", "local"):
        raise ValueError(f"critic={cfg.critic!r} is invalid: expected 'centralised' or 'local'")
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.torch_threads)
    run_dir = (
        Path(cfg.run_dir) if cfg.run_dir else new_run_dir(Path("runs") / f"maddpg_{cfg.critic}")
    )
    run_dir.mkdir(parents=True, exist_ok=True)
    run_dir.mkdir(parents=True, exist_ok=True)
    overrides = OmegaConf.to_container(cfg.env.overrides, resolve=True) or {}
    env = StormAirspaceEnv(
        preset=cfg.env.preset, num_envs=cfg.env.n_envs, seed=cfg.seed, **overrides
    )
    actor = make_actor(env, cfg)
    critic = make_critic(env, cfg)
    d = cfg.ddpg
    noise = AdditiveGaussianModule(
        spec=env.full_action_spec[A, "action"],
        sigma_init=d.noise_init,
        sigma_end=d.noise_end,
        annealing_num_steps=d.noise_steps,
        action_key=(A, "action"),
    )
    explore = TensorDictSequential(actor, noise)
    collector = Collector(
        env,
        explore,
        frames_per_batch=d.frames_per_batch,
        total_frames=d.frames_per_batch * cfg.iterations,
    )
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(d.buffer_size), batch_size=d.batch_size
    )
    loss = DDPGLoss(actor_network=actor, value_network=critic, delay_value=True, loss_function="l2")
    # per-aircraft reward and flags: each aircraft's own episode ends when it finishes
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
    log = []
    t0 = time.time()
    for it, batch in enumerate(collector):
        buffer.extend(batch.reshape(-1))
        for _ in range(d.updates_per_batch):
            sample = buffer.sample()
            out = loss(sample)
            # the actor loss reads detached critic parameters: one backward serves both
            opt_critic.zero_grad()
            opt_actor.zero_grad()
            (out["loss_value"] + out["loss_actor"]).backward()
            opt_critic.step()
            opt_actor.step()
            target.step()
        noise.step(batch.numel())
        collector.update_policy_weights_()
        row = {
            "iteration": it,
            "frames": (it + 1) * d.frames_per_batch,
            **batch_outcomes(batch),
            "wall_s": time.time() - t0,
        }
        log.append(row)
        print(
            f"it {it:4d}  reward {row['reward']:+.3f}  reached {row['reached']:.2f}  "
            f"LOS {row['los']:.2f}  ({row['wall_s']:.0f} s)",
            flush=True,
        )
    collector.shutdown()
    name = "maddpg" if cfg.critic == "centralised" else "iddpg_torchrl"
    res = evaluate(
        actor,
        preset=cfg.env.preset,
        config=overrides or None,
        n_runs=cfg.eval.runs,
        seed=cfg.eval.seed,
        method=f"policy:{name}",
    )
    res.save(run_dir / "eval.json")
    torch.save(
        {"actor": actor.state_dict(), "config": OmegaConf.to_container(cfg)}, run_dir / "policy.pt"
    )
    (run_dir / "progress.json").write_text(json.dumps(log, indent=1))
    print(res.summary())
    print(f"run folder: {run_dir}")
    return {"eval": res, "log": log, "run_dir": str(run_dir)}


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
    )


if __name__ == "__main__":
    sys.exit(main())
