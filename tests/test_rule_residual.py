"""IDDPG-RR: the goal-naming actor over the safe-bin rule, its critics on the intent, the
filter on the env side, the intervention penalty; trained, exported and evaluated by name."""

from __future__ import annotations

import pytest
import torch
from conftest import TINY_TRAIN
from torchrl_maf_recipes.train import main as train_main

from torchrl_maf import keys
from torchrl_maf.algorithms import (
    RuleResidualConfig,
    RuleResidualDDPG,
    ScheduleConfig,
    algorithm_config,
)
from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.evaluation.cli import main as evaluate_main
from torchrl_maf.filters import make_filter
from torchrl_maf.planners import SafeBinPolicy
from torchrl_maf.policies import load_policy


def _algo(env, filt="projection", **cfg):
    return RuleResidualDDPG(
        RuleResidualConfig(name="iddpg_rr", cost_critic=True, **cfg),
        env=env,
        filter=make_filter(filt, config=env.config),
        schedule=ScheduleConfig(),
        network={"num_cells": 16, "depth": 2},
    )


def test_an_untrained_actor_flies_the_safe_bin_rule_exactly():
    env = StormAirspaceEnv(preset="paper-n8", num_envs=4, seed=3)
    algo = _algo(env)
    rule = SafeBinPolicy(config=env.config)
    td = env.reset()
    for _ in range(40):
        a = algo.actor(td.clone())
        assert torch.equal(a[keys.INTENT], torch.zeros_like(a[keys.INTENT]))
        assert torch.allclose(a[keys.ACTION], rule(td.clone())[keys.ACTION], atol=1e-6)
        td = env.step(algo.policy(td))["next"]


def test_the_critics_judge_the_intent_and_the_filter_is_outside_the_gradient():
    env = StormAirspaceEnv(preset="paper-n4", num_envs=2, seed=0)
    algo = _algo(env, filt="maf")
    loss = algo.loss
    assert (
        keys.INTENT in loss.value_network.in_keys and keys.ACTION_MASK in loss.value_network.in_keys
    )
    assert keys.ACTION not in loss.value_network.in_keys
    # the loss's actor writes the intent only: no filter and no turn head in it
    assert loss.actor_network.out_keys == [keys.INTENT]
    td = algo.exploration_policy(env.reset())
    assert {keys.INTENT, keys.ACTION, keys.ACTION_RAW} <= set(td.keys(True))
    # the noise perturbs the intent (sigma_scale x the schedule's sigma), not the action
    assert algo.noise.action_key == keys.INTENT
    assert float(algo.noise.sigma) == pytest.approx(0.25)


def test_the_intervention_penalty_charges_the_steps_the_filter_changed():
    env = StormAirspaceEnv(preset="paper-n4", num_envs=2, seed=0)
    algo = _algo(env, intervention_penalty=2.0)
    algo.loss.set_keys(reward=keys.REWARD)
    td = algo.exploration_policy(env.reset())
    td = env.step(td)
    batch = td.unsqueeze(-1)  # [E, T=1]
    out = algo.replay_data(batch)
    reward = ("next", *keys.REWARD)
    changed = (batch[keys.ACTION] - batch[keys.ACTION_RAW]).abs() > 1e-3
    want = batch[reward] - 2.0 * changed.float()
    assert torch.equal(out[reward], want)
    untouched = _algo(env).replay_data(batch)
    assert torch.equal(untouched[reward], batch[reward])


@pytest.mark.parametrize(
    ("key", "value"),
    [("residual_deg", 0.0), ("residual_deg", 270.0), ("sigma_scale", -1.0)]
    + [("intervention_penalty", -0.5), ("intervention_penalty", True)],
)
def test_bad_settings_are_one_line_errors(key, value):
    with pytest.raises(ValueError, match=f"algorithm.{key}") as err:
        algorithm_config({"name": "x", "family": "rule_residual", key: value})
    assert len(str(err.value).splitlines()) == 1


def test_trains_exports_and_evaluates_by_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    run = tmp_path / "rr"
    assert train_main(["algorithm=iddpg_rr", f"run_dir={run}", *TINY_TRAIN]) == 0
    policy = load_policy(run / "policy.pt")
    assert policy.filter_name == "maf"
    env = StormAirspaceEnv(preset="paper-n6", num_envs=2, seed=1)  # any aircraft count
    td = policy(env.reset())
    assert td[keys.ACTION].shape == (2, 6, 1) and keys.INTENT in td.keys(True)
    out = tmp_path / "eval"
    rc = evaluate_main(
        ["--methods", f"policy:{run},policy:{run}+projection", "--presets", "paper-n4"]
        + ["--runs", "2", "--out", str(out)]
    )
    assert rc == 0 and len(list(out.glob("*.json"))) == 2


def _batch(env, algo, steps=3):
    algo.loss.set_keys(reward=keys.REWARD)
    with torch.no_grad():  # as a collector flies
        data = env.rollout(steps, algo.exploration_policy, break_when_any_done=False)
    data = data.reshape(-1)
    return data.select(*algo.loss.in_keys, strict=False)


def test_only_the_critics_learn_during_the_warmup_then_the_rule_term_holds_the_actor():
    env = StormAirspaceEnv(preset="paper-n4", num_envs=4, seed=2)
    algo = _algo(env, actor_warmup=1, rule_weight=1.0)
    batch = _batch(env, algo)
    before = [p.detach().clone() for p in algo.actor_params]
    critic_before = [p.detach().clone() for p in algo.critic_params]
    algo.on_batch({"aircraft_done": 0, "los": 0.0}, frames=12)  # batch 1: still warming up
    out = algo.update(batch)
    assert "loss_rule" not in out.keys()
    assert all(torch.equal(a, b) for a, b in zip(before, algo.actor_params, strict=True))
    assert not all(
        torch.equal(a, b) for a, b in zip(critic_before, algo.critic_params, strict=True)
    )
    algo.on_batch({"aircraft_done": 0, "los": 0.0}, frames=12)  # batch 2: the actor learns
    out = algo.update(batch)
    assert float(out["loss_rule"]) == 0.0  # a zero-initialised actor asks for the rule
    assert not all(torch.equal(a, b) for a, b in zip(before, algo.actor_params, strict=True))
    # resume keeps the count, so a resumed run does not warm up again
    state = algo.state_dict()
    again = _algo(env, actor_warmup=1)
    again.load_state_dict(state)
    assert again.batches_seen == 2
