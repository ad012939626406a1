"""Per-aircraft n-step targets (algorithm.n_steps) and detour loss weights
(algorithm.detour_weight): the transform against a brute-force loop on a real collected batch,
the loss's targets and weighted means, and the recipe option."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import TINY_TRAIN
from hydra import compose, initialize_config_dir
from torchrl.collectors import Collector
from torchrl_maf_recipes.train import CONF, run

from torchrl_maf import keys
from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.filters import make_filter
from torchrl_maf.modules import make_actor, make_critic
from torchrl_maf.objectives import STEPS_TO_NEXT_OBS, DDPGLagrangianLoss, NStepReturns
from torchrl_maf.training import check_train_config as check_config
from torchrl_maf.training import read_progress

GAMMA = 0.9


@pytest.fixture(scope="module")
def batch():
    """One collected [E, T] batch of paper-n4 with a short cap, so that scenarios end and
    restart inside it and aircraft finish at different steps."""
    torch.manual_seed(0)
    env = StormAirspaceEnv(
        preset="paper-n4",
        max_steps=40,
        entry_spread_steps=8,
        time_budget=None,
        size_nm=(60.0, 60.0),
        num_envs=3,
        seed=4,
    )
    actor = make_actor(obs_dim=env.obs_dim, n_agents=4, num_cells=8)
    col = Collector(env, actor, frames_per_batch=3 * 60, total_frames=3 * 60)
    data = next(iter(col))
    col.shutdown()
    assert data.batch_size == (3, 60) and data["next", "done"].sum() >= 3
    return data


def _brute(data, n):
    """Window sums, window ends and lengths by explicit loops."""
    E, T = data.batch_size
    r = data["next", "agents", "reward"]
    done = data["next", "done"].reshape(E, T)
    sums, ends, ks = torch.zeros_like(r), torch.zeros(E, T, dtype=torch.long), torch.zeros(E, T)
    for e in range(E):
        for t in range(T):
            j = 0
            while True:
                sums[e, t] += GAMMA**j * r[e, t + j]
                if done[e, t + j] or j + 1 == n or t + j + 1 == T:
                    break
                j += 1
            ends[e, t], ks[e, t] = t + j, j + 1
    return sums, ends, ks


@pytest.mark.parametrize("n", [1, 4])
def test_n_step_batch_matches_a_brute_force_loop(batch, n):
    key = ("agents", "reward")
    out = NStepReturns(n_steps=n, gamma=GAMMA, reward_keys=[key, keys.COST])(batch)
    sums, ends, ks = _brute(batch, n)
    torch.testing.assert_close(out["next", "agents", "reward"], sums)
    E, T = batch.batch_size
    rows = torch.arange(E)[:, None].expand(E, T)
    for k in (keys.OBSERVATION, keys.STATE, keys.AGENT_TERMINATED, keys.DONE):
        assert torch.equal(out["next", k], batch["next", k][rows, ends])
    steps = out[STEPS_TO_NEXT_OBS]
    assert steps.shape == batch["next", "agents", "reward"].shape
    assert torch.equal(steps[..., 0, 0], ks)
    if n == 1:  # TD(0): nothing moves
        assert torch.equal(out["next", keys.OBSERVATION], batch["next", keys.OBSERVATION])
    else:
        assert (ks > 1).any() and (ks < n).any()  # windows cut at done and at the end
    # the first state is untouched, and the input batch too
    assert torch.equal(out[keys.OBSERVATION], batch[keys.OBSERVATION])
    assert STEPS_TO_NEXT_OBS not in batch.keys(True)


def test_finished_aircraft_do_not_earn_after_the_end_of_their_flight(batch):
    """The window of an aircraft that ends inside it sums its rewards up to its end only,
    and its next terminated flag stops the bootstrap."""
    out = NStepReturns(n_steps=6, gamma=GAMMA, reward_keys=[keys.REWARD])(batch)
    term_now = batch["next", keys.AGENT_TERMINATED] & ~batch[keys.AGENT_DONE]
    assert term_now.any()
    e, t, i, _ = torch.nonzero(term_now)[0]
    after = batch["next", keys.REWARD][e, t + 1 : t + 6, i]
    assert torch.all(after == 0) or batch["next", "done"][e, t]
    assert out["next", keys.AGENT_TERMINATED][e, max(int(t) - 2, 0), i]


def test_loss_targets_discount_the_bootstrap_by_gamma_to_the_window_length(batch):
    torch.manual_seed(1)
    env_obs = batch[keys.OBSERVATION].shape[-1]
    state_dim = batch[keys.STATE].shape[-1]
    actor = make_actor(obs_dim=env_obs, n_agents=4, num_cells=8)
    q_r = make_critic(obs_dim=env_obs, n_agents=4, state_dim=state_dim, num_cells=8)
    q_c = make_critic(obs_dim=env_obs, n_agents=4, state_dim=state_dim, num_cells=8,
                      out_key=keys.STATE_ACTION_COST_VALUE)  # fmt: skip
    loss = DDPGLagrangianLoss(actor, q_r, q_c)
    loss.make_value_estimator(gamma=GAMMA)
    nstep = NStepReturns(n_steps=5, gamma=GAMMA, reward_keys=[keys.REWARD, keys.COST])(batch)
    flat = nstep.reshape(-1)
    y_r, y_c = loss._targets(flat)
    # the bootstrap part alone: a TD(0) target with zero rewards on the same next states
    boot = flat.clone()
    boot.exclude(STEPS_TO_NEXT_OBS, inplace=True)
    boot["next", keys.REWARD] = torch.zeros_like(boot["next", keys.REWARD])
    boot["next", keys.COST] = torch.zeros_like(boot["next", keys.COST])
    b_r, b_c = loss._targets(boot)  # gamma * (1 - terminated) * Q'(next)
    k = flat[STEPS_TO_NEXT_OBS]
    torch.testing.assert_close(y_r, flat["next", keys.REWARD] + GAMMA ** (k - 1) * b_r)
    torch.testing.assert_close(y_c, flat["next", keys.COST] + GAMMA ** (k - 1) * b_c)
    assert STEPS_TO_NEXT_OBS in loss.in_keys
    out = loss(flat)
    assert all(math.isfinite(float(v)) for v in out.values())


def test_bad_n_steps_is_refused():
    with pytest.raises(ValueError, match="n_steps=0"):
        NStepReturns(n_steps=0, gamma=0.9, reward_keys=[keys.REWARD])
    with initialize_config_dir(config_dir=CONF, version_base=None):
        cfg = compose("train", overrides=[*TINY_TRAIN, "algorithm.n_steps=0"])
    with pytest.raises(ValueError, match="algorithm.n_steps=0"):
        check_config(cfg)


def test_recipe_trains_with_n_step_targets(tmp_path):
    with initialize_config_dir(config_dir=CONF, version_base=None):
        cfg = compose("train", overrides=[*TINY_TRAIN, "algorithm=iddpg_lag",
                                          "algorithm.n_steps=5"])  # fmt: skip
    res = run(cfg, run_dir=tmp_path)
    rows = read_progress(tmp_path)
    assert res["counters"]["updates"] > 0
    assert all(math.isfinite(r["loss_value"]) for r in rows[1:])


def test_detour_weight_weighs_the_aircraft_without_a_desired_heading(batch):
    """algorithm.detour_weight: replay data carries per-aircraft loss weights (w where the
    mask of the first state has no desired bin, 1 elsewhere), and the loss terms are the
    weighted means over the active aircraft."""
    from torchrl_maf.algorithms import DDPGLagrangian, DDPGLagrangianConfig, ScheduleConfig

    env = StormAirspaceEnv(preset="paper-n4", num_envs=2, seed=0)
    kw = dict(env=env, filter=make_filter("identity"), schedule=ScheduleConfig(),
              network={"num_cells": 8, "depth": 1})  # fmt: skip
    plain = DDPGLagrangian(DDPGLagrangianConfig(name="a", cost_critic=True), **kw)
    algo = DDPGLagrangian(DDPGLagrangianConfig(name="b", cost_critic=True, detour_weight=4.0),
                          **kw)  # fmt: skip
    assert plain.replay_data(batch) is batch  # the default adds nothing
    out = algo.replay_data(batch)
    w = out[keys.agents("loss_weight")]
    detour = ~(batch[keys.ACTION_MASK] == 1).any(-1, keepdim=True)
    assert detour.any() and (~detour).any()
    assert torch.equal(w, torch.where(detour, 4.0, 1.0))
    # weighted means: the critic loss with weights equals the hand-weighted squared error
    loss = algo.loss
    flat = out.reshape(-1)
    y_r, _ = loss._targets(flat)
    td = flat.select(*loss.value_network.in_keys, strict=False).copy()
    with loss.value_network_params.to_module(loss.value_network):
        pred = loss.value_network(td).get(keys.STATE_ACTION_VALUE)
    m = flat[keys.ACTIVE].float() * flat[keys.agents("loss_weight")]
    expected = ((pred - y_r) ** 2 * m).sum() / m.sum()
    torch.testing.assert_close(loss.loss_value(flat)["loss_value"], expected)
    unweighted = loss.loss_value(flat.exclude(keys.agents("loss_weight")))["loss_value"]
    assert not torch.isclose(unweighted, expected)
    with pytest.raises(ValueError, match="detour_weight=0"):
        DDPGLagrangianConfig(name="c", detour_weight=0)
