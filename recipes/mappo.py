"""MAPPO and IPPO from TorchRL's building blocks on StormAirspaceEnv (a library baseline).

Read top to bottom like TorchRL's sota-implementations/multiagent/mappo_ippo.py: env, policy
(shared-parameter MultiAgentMLP, TanhNormal on [-1, 1]), critic (centralised on the global
``"state"`` for MAPPO, local for IPPO), collector, ClipPPOLoss with GAE, the loop, and the
final score with the project's evaluation protocol (``eval.json`` in the run folder).
Unconstrained: the only safety signal is the reward's LOS penalties (paper Eq. 12).

    python -m torchrl_maf_recipes.mappo                       # MAPPO, paper-n8, ~30 iterations
    python -m torchrl_maf_recipes.mappo variant=ippo env.preset=paper-n4 iterations=100
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from torchrl_maf.cli import run_hydra
from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.evaluation import evaluate
from torchrl_maf.training.checkpoint import new_run_dir
from torchrl_maf.training.metrics import batch_outcomes

CONF = str(Path(__file__).resolve().parent / "conf")
A = "agents"


def make_env(cfg: DictConfig, num_envs: int, seed: int) -> StormAirspaceEnv:
    overrides = OmegaConf.to_container(cfg.env.overrides, resolve=True) or {}
    return StormAirspaceEnv(preset=cfg.env.preset, num_envs=num_envs, seed=seed, **overrides)


def make_policy(env: StormAirspaceEnv, cfg: DictConfig) -> ProbabilisticActor:
    net = torch.nn.Sequential(
        MultiAgentMLP(
            n_agent_inputs=env.sim.obs_dim,
            n_agent_outputs=2,
            n_agents=env.n_agents,
            centralized=False,
            share_params=True,
            depth=cfg.network.depth,
            num_cells=cfg.network.num_cells,
            activation_class=torch.nn.Tanh,
        ),
        NormalParamExtractor(),
    )
    module = TensorDictModule(
        net, in_keys=[(A, "observation")], out_keys=[(A, "loc"), (A, "scale")]
    )
    return ProbabilisticActor(
        module,
        in_keys=[(A, "loc"), (A, "scale")],
        out_keys=[(A, "action")],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0},
        return_log_prob=True,
        spec=env.full_action_spec[A, "action"],
    )


def make_critic(env: StormAirspaceEnv, cfg: DictConfig, centralised: bool) -> TensorDictModule:
    if centralised:
        # MAPPO: every aircraft's value from the global state (shared, so one MLP of the state)
        net = torch.nn.Sequential(
            _StateToAgents(env.n_agents),
            MultiAgentMLP(
                n_agent_inputs=env.sim.state_dim + env.n_agents,
                n_agent_outputs=1,
                n_agents=env.n_agents,
                centralized=False,
                share_params=True,
                depth=cfg.network.depth,
                num_cells=cfg.network.num_cells,
                activation_class=torch.nn.Tanh,
            ),
        )
        return TensorDictModule(net, in_keys=["state"], out_keys=[(A, "state_value")])
    net = MultiAgentMLP(
        n_agent_inputs=env.sim.obs_dim,
        n_agent_outputs=1,
        n_agents=env.n_agents,
        centralized=False,
        share_params=True,
        depth=cfg.network.depth,
        num_cells=cfg.network.num_cells,
        activation_class=torch.nn.Tanh,
    )
    return TensorDictModule(net, in_keys=[(A, "observation")], out_keys=[(A, "state_value")])


class _StateToAgents(torch.nn.Module):
    """[..., state] -> [..., n_agents, state + n_agents]: the global state plus a one-hot of
    the aircraft, so a shared critic can tell the aircraft apart."""

    def __init__(self, n_agents: int) -> None:
        super().__init__()
        self.n = n_agents
        self.register_buffer("eye", torch.eye(n_agents))

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        s = state.unsqueeze(-2).expand(*state.shape[:-1], self.n, state.shape[-1])
        eye = self.eye.expand(*state.shape[:-1], self.n, self.n)
        return torch.cat([s, eye], -1)


def run(cfg: DictConfig) -> dict:
    if cfg.variant not in ("mappo", "ippo"):
        raise ValueError(f"variant={cfg.variant!r} is invalid: expected 'mappo' or 'ippo'")
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.torch_threads)
    run_dir = Path(cfg.run_dir) if cfg.run_dir else new_run_dir(Path("runs") / str(cfg.variant))
    run_dir.mkdir(parents=True, exist_ok=True)
    run_dir.mkdir(parents=True, exist_ok=True)
    env = make_env(cfg, cfg.env.n_envs, cfg.seed)
    policy = make_policy(env, cfg)
    critic = make_critic(env, cfg, centralised=cfg.variant == "mappo")
    p = cfg.ppo
    collector = Collector(
        env,
        policy,
        frames_per_batch=p.frames_per_batch,
        total_frames=p.frames_per_batch * cfg.iterations,
    )
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(p.frames_per_batch),
        sampler=SamplerWithoutReplacement(),
        batch_size=p.minibatch_size,
    )
    loss = ClipPPOLoss(
        actor_network=policy,
        critic_network=critic,
        clip_epsilon=p.clip_epsilon,
        entropy_coeff=p.entropy_coef,
        normalize_advantage=False,
    )
    # per-aircraft reward and done flags: the aircraft's own episode ends when it finishes
    loss.set_keys(
        reward=(A, "reward"),
        action=(A, "action"),
        sample_log_prob=(A, "action_log_prob"),
        value=(A, "state_value"),
        done=(A, "done"),
        terminated=(A, "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.GAE, gamma=p.gamma, lmbda=p.lmbda)
    optim = torch.optim.Adam(loss.parameters(), lr=p.lr)
    log = []
    t0 = time.time()
    for it, batch in enumerate(collector):
        with torch.no_grad():
            loss.value_estimator(
                batch,
                params=loss.critic_network_params,
                target_params=loss.target_critic_network_params,
            )
        flat = batch.reshape(-1)
        buffer.extend(flat)
        for _ in range(p.epochs * (flat.numel() // p.minibatch_size)):
            out = loss(buffer.sample())
            total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
            optim.zero_grad()
            total.backward()
            torch.nn.utils.clip_grad_norm_(loss.parameters(), p.max_grad_norm)
            optim.step()
        collector.update_policy_weights_()
        row = {
            "iteration": it,
            "frames": (it + 1) * p.frames_per_batch,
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
    res = evaluate(
        policy,
        preset=cfg.env.preset,
        config=OmegaConf.to_container(cfg.env.overrides, resolve=True) or None,
        n_runs=cfg.eval.runs,
        seed=cfg.eval.seed,
        method=f"policy:{cfg.variant}",
    )
    res.save(run_dir / "eval.json")
    torch.save(
        {"policy": policy.state_dict(), "config": OmegaConf.to_container(cfg)},
        run_dir / "policy.pt",
    )
    (run_dir / "progress.json").write_text(__import__("json").dumps(log, indent=1))
    print(res.summary())
    print(f"run folder: {run_dir}")
    return {"eval": res, "log": log, "run_dir": str(run_dir)}


@hydra.main(config_path=CONF, config_name="mappo", version_base=None)
def hydra_main(cfg: DictConfig) -> None:
    try:
        run(cfg)
    except ValueError as err:
        print(f"torchrl-maf train-mappo: {err}", file=sys.stderr)
        sys.exit(2)


def main(argv: list[str] | None = None) -> int:
    return run_hydra(
        hydra_main,
        "torchrl-maf train-mappo",
        argv,
        config_dir=CONF,
        config_name="mappo",
        open_keys=("env.overrides",),  # AirspaceConfig fields, validated when the config is built
    )


if __name__ == "__main__":
    sys.exit(main())
