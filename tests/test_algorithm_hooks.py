"""A new constrained algorithm through the DDPG family's build hooks: TD3-Lag.

TD3 (Fujimoto et al. 2018) with the cost critic and the Lagrange multiplier, as OmniSafe's
``TD3Lag(TD3)``: twin reward critics whose minimum the targets bootstrap from, a smoothed
target action, and an actor stepped every ``policy_delay`` updates. It is what a user writes
(the loss, the algorithm class and its config, docs/architecture.md "Adding an algorithm"),
registered from this file and trained through the recipe.
"""

from __future__ import annotations

from dataclasses import dataclass

import pytest
import torch
from conftest import TINY_TRAIN
from tensordict.nn import TensorDictSequential
from torchrl.objectives.utils import distance_loss
from torchrl_maf_recipes.train import main as train

from torchrl_maf.algorithms import (
    ALGORITHMS,
    FAMILIES,
    Algorithm,
    DDPGLagrangian,
    DDPGLagrangianConfig,
    ScheduleConfig,
    make_algorithm,
    register_algorithm,
    register_family,
)
from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.filters import make_filter
from torchrl_maf.keys import ACTION, STATE, agents
from torchrl_maf.modules import make_critic
from torchrl_maf.objectives import DDPGLagrangianLoss, masked_mean
from torchrl_maf.training import read_progress

TWIN = agents("state_action_value_twin")


# ---- the loss file
class TD3LagrangianLoss(DDPGLagrangianLoss):
    """DDPGLagrangianLoss with TD3's targets: the twin critics' minimum at a smoothed action.

    The reward critic is ``TensorDictSequential(q1, q2)`` (``q2`` writes ``TWIN``); the actor
    maximises ``q1`` as in TD3. The smoothing noise is added to the target actor's output,
    after its filter: exact TD3 with the identity filter.
    """

    policy_noise = 0.2
    noise_clip = 0.5

    def next_values(self, next_td):
        k, keys = self.tensor_keys, self.network_in_keys()
        td = self._net("actor_network", "target")(next_td.select(*keys, strict=False).copy())
        a = td.get(ACTION)
        eps = (torch.randn_like(a) * self.policy_noise).clamp(-self.noise_clip, self.noise_clip)
        td.set(ACTION, (a + eps).clamp(-1.0, 1.0))
        td = self._net("value_network", "target")(td)
        q_r = torch.minimum(td.get(k.state_action_value), td.get(TWIN))
        q_c = self._net("cost_network", "target")(td).get(k.cost_value) if self.use_cost else None
        return q_r, q_c

    def critic_loss(self, name, key, tensordict, target, mask):
        if name != "value_network":  # the cost critic is single, as in OmniSafe's TD3Lag
            return super().critic_loss(name, key, tensordict, target, mask)
        net = self._net(name)
        td = net(tensordict.select(*net.in_keys, strict=False).copy())
        err = sum(distance_loss(td.get(q), target, self.loss_function) for q in (key, TWIN))
        return masked_mean(err, mask), td.get(key)


# ---- the algorithm class and its config
@dataclass(kw_only=True)
class TD3LagConfig(DDPGLagrangianConfig):
    """The DDPG family's config plus TD3's three settings."""

    family: str = "td3_lag"
    cost_critic: bool = True
    policy_delay: int = 2
    policy_noise: float = 0.2
    noise_clip: float = 0.5


@register_family("td3_lag")
class TD3Lag(DDPGLagrangian):
    """TD3 with the cost critic: twin critics, smoothed targets, a delayed actor."""

    config_class = TD3LagConfig
    loss_class = TD3LagrangianLoss
    n_updates = actor_steps = 0

    def make_networks(self, env):
        nets = super().make_networks(env)
        twin = make_critic(
            obs_dim=self.obs_dim, n_agents=self.n_agents, out_key=TWIN,
            state_dim=int(env.observation_spec[STATE].shape[-1]),
            centralised=self.config.centralised_critic, share_params=self.config.share_params,
            num_cells=self._net_kw["num_cells"], depth=self._net_kw["depth"],
        )  # fmt: skip
        return nets | {"critic": TensorDictSequential(nets["critic"], twin)}

    def make_loss(self, nets, *, lagrange):
        loss = super().make_loss(nets, lagrange=lagrange)
        loss.policy_noise, loss.noise_clip = self.config.policy_noise, self.config.noise_clip
        return loss

    def actor_learns(self) -> bool:
        return self.n_updates % int(self.config.policy_delay) == 0

    def update(self, batch):
        self.n_updates += 1
        self.actor_steps += self.actor_learns()
        return super().update(batch)

    @property
    def log_values(self):
        return super().log_values | {"actor_updates": float(self.actor_steps)}

    def postfix(self, row):
        return super().postfix(row) | {"actor": f"{row['actor_updates']:.0f}"}


@pytest.fixture
def td3_lag():
    register_algorithm("td3_lag", TD3Lag, config=TD3LagConfig(name="td3_lag"), overwrite=True)
    yield "td3_lag"
    ALGORITHMS.pop("td3_lag")
    FAMILIES.pop("td3_lag")


def _build(name, **config):
    env = StormAirspaceEnv(num_envs=2, n_aircraft=3, seed=0)
    algo = make_algorithm({"name": name, "family": name, **config}, env=env,
                          filter=make_filter("identity"), schedule=ScheduleConfig(),
                          network={"num_cells": 8, "depth": 1})  # fmt: skip
    return env, algo


def test_the_family_decorator_registers_a_class():
    assert FAMILIES["ddpg"] is DDPGLagrangian  # the shipped families register themselves
    assert FAMILIES["rule_residual"].__name__ == "RuleResidualDDPG"
    with pytest.raises(ValueError, match="already DDPGLagrangian"):
        register_family("ddpg")(TD3Lag)
    with pytest.raises(ValueError, match="not an Algorithm"):
        register_family("not_one")(int)


def test_the_hooks_build_the_td3_form(td3_lag):
    env, algo = _build(td3_lag)
    assert isinstance(algo.loss, TD3LagrangianLoss) and algo.loss.use_cost
    assert algo.loss.lagrange is not None  # make_multiplier: the config's dual ascent
    # both twins are trained by the critic optimiser and have targets
    q1, q2 = (sum(p.numel() for p in m.parameters()) for m in algo.loss.value_network)
    assert q1 == q2 > 0
    n_cost = sum(p.numel() for p in algo.loss.cost_network_params.values(True, True))
    assert sum(p.numel() for p in algo.critic_params) == q1 + q2 + n_cost
    # the log names are the algorithm's: the base class shows none, the DDPG family lambda
    assert Algorithm.postfix(algo, {}) == {}
    assert algo.postfix({"lagrangian": 0.5, "actor_updates": 3}) == {"lam": "0.50", "actor": "3"}


def test_a_new_constrained_algorithm_trains_through_the_recipe(td3_lag, tmp_path):
    run = tmp_path / "run"
    rc = train([*TINY_TRAIN, f"algorithm={td3_lag}", "algorithm.policy_delay=3",
                "progress_bar=true", f"run_dir={run}"])  # fmt: skip
    assert rc == 0
    rows = read_progress(run)
    assert [r["iteration"] for r in rows] == [1, 2]
    assert rows[-1]["updates"] >= 3
    assert rows[-1]["actor_updates"] == rows[-1]["updates"] // 3  # the delayed actor
    assert {"loss_value", "loss_cost_value", "loss_actor", "lagrangian"} <= set(rows[-1])
    # a key of the new config reaches it from the command line; a bad one is refused
    assert train([*TINY_TRAIN, f"algorithm={td3_lag}", "+algorithm.bogus=1",
                  f"run_dir={tmp_path / 'bad'}"]) == 2  # fmt: skip
