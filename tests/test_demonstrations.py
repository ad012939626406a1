"""Demonstrations from FMT* for the rule-residual actor: the teacher's intent names the
teacher's action exactly, recording keeps every active aircraft-step, the hindsight choice
replays its scenarios, and cloning fits the intent network."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchrl_maf import keys
from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.filters import make_filter
from torchrl_maf.modules import make_actor
from torchrl_maf.planners import FMTPolicy, SafeBinPolicy
from torchrl_maf.training.demonstrations import (
    TEACHER_INTENT,
    FMTTeacher,
    fit_intent,
    hindsight_choice,
    intent_of,
    record_demonstrations,
)


def _actor(env, residual_deg=180.0):
    lay = env.obs_layout
    return make_actor(
        obs_dim=lay["active"].stop,
        n_agents=env.n_agents,
        num_cells=16,
        depth=1,
        mask_bins=env.config.n_probes,
        rule_residual_deg=residual_deg,
        heading_index=lay["heading"].start,
        exit_index=lay["exit_bearing_rel"].start,
        max_turn_deg=env.config.max_turn_deg,
        any_agent_count=True,
    )


def test_intent_of_wraps_and_clips():
    rule = torch.tensor([0.0, 350.0, 0.0])
    got = intent_of(torch.tensor([90.0, 10.0, 170.0]), rule, 90.0)
    assert torch.allclose(got, torch.tensor([1.0, 20.0 / 90.0, 1.0]))


def test_the_mode_fmt_teacher_flies_fmt_and_its_intent_names_its_action_exactly():
    env = StormAirspaceEnv(preset="paper-n4", num_envs=2, seed=5)
    teacher = FMTTeacher(config=env.config, mode="fmt", n_samples=300)
    fmt = FMTPolicy(config=env.config, n_samples=300)
    actor = _actor(env)
    head = actor[1]
    td = env.reset()
    for _ in range(30):
        a = teacher(td.clone())
        b = fmt(td.clone())
        active = td[keys.ACTIVE]
        assert torch.allclose(a[keys.ACTION][active], b[keys.ACTION][active], atol=1e-5)
        # the rule-residual head turns the teacher's intent into the teacher's action
        probe = a.clone().set(keys.INTENT, a[TEACHER_INTENT])
        assert torch.allclose(head(probe)[keys.ACTION][active], a[keys.ACTION][active], atol=1e-4)
        td = env.step(b)["next"]


def test_the_mix_teacher_takes_fmt_where_its_bin_is_safe_else_the_rule():
    env = StormAirspaceEnv(preset="paper-n8", num_envs=3, seed=1)
    fmt = FMTTeacher(config=env.config, mode="fmt", n_samples=300)
    mix = FMTTeacher(config=env.config, mode="mix", n_samples=300)
    rule = SafeBinPolicy(config=env.config)
    td = env.reset()
    for _ in range(40):
        target, _, _ = fmt.targets(td.clone())
        intent = mix(td.clone())[TEACHER_INTENT].squeeze(-1)
        fmt_intent = fmt(td.clone())[TEACHER_INTENT].squeeze(-1)
        mask = td[keys.ACTION_MASK]
        safe = mask.gather(-1, (target // 30).long().unsqueeze(-1)).squeeze(-1) > 0.25
        active = td[keys.ACTIVE].squeeze(-1)
        fallback = active & ~safe & (mask > 0.25).any(-1)
        assert bool((intent[fallback] == 0).all())
        assert torch.allclose(intent[active & safe], fmt_intent[active & safe])
        td = env.step(rule(td))["next"]


def test_record_demonstrations_keeps_every_active_aircraft_step():
    env = StormAirspaceEnv(preset="paper-n4", num_envs=2, seed=0)
    teacher = FMTTeacher(config=env.config, mode="mix", n_samples=300)
    filt = make_filter("projection", config=env.config)
    demos = record_demonstrations(teacher, filt, config=env.config, episodes=2, seed=3, num_envs=2)
    assert demos["observation"].shape[-1] == env.obs_layout["active"].stop
    assert demos["action_mask"].shape[-1] == env.config.n_probes
    assert demos["intent"].shape == (demos.shape[0], 1)
    assert bool((demos["intent"].abs() <= 1).all()) and bool(demos["flown_by_teacher"].all())
    # only flying aircraft: the observation's active flag is set on every row
    assert bool((demos["observation"][:, env.obs_layout["active"].start] > 0.5).all())
    again = record_demonstrations(
        FMTTeacher(config=env.config, mode="mix", n_samples=300),
        filt,
        config=env.config,
        episodes=2,
        seed=3,
        num_envs=2,
    )
    assert torch.equal(again["intent"], demos["intent"])  # seeded: the same demonstrations


def test_a_student_flies_the_dagger_share_and_the_teacher_labels_it():
    env = StormAirspaceEnv(preset="paper-n4", num_envs=4, seed=0)
    actor = _actor(env).eval()
    filt = make_filter("projection", config=env.config)
    demos = record_demonstrations(
        FMTTeacher(config=env.config, mode="mix", n_samples=300),
        filt,
        config=env.config,
        episodes=4,
        seed=4,
        num_envs=4,
        student=actor,
        beta=0.0,
    )
    assert not bool(demos["flown_by_teacher"].any())


def test_the_hindsight_choice_replays_its_scenarios():
    env = StormAirspaceEnv(preset="paper-n4", num_envs=3, seed=0)
    filt = make_filter("projection", config=env.config)
    state = np.random.default_rng(11).bit_generator.state
    a = hindsight_choice(env.config, filt, num_envs=3, state=state, n_samples=300)
    b = hindsight_choice(env.config, filt, num_envs=3, state=state, n_samples=300)
    assert a.shape == (3, env.n_agents) and a.dtype == torch.bool and torch.equal(a, b)
    with pytest.raises(ValueError, match="mode 'pick'"):
        record_demonstrations(
            FMTTeacher(config=env.config, mode="mix", n_samples=300),
            filt,
            config=env.config,
            episodes=1,
            seed=3,
            num_envs=1,
            hindsight=True,
        )


def test_fit_intent_regresses_the_intent_network():
    torch.manual_seed(0)
    env = StormAirspaceEnv(preset="paper-n4", num_envs=2, seed=0)
    demos = record_demonstrations(
        FMTTeacher(config=env.config, mode="fmt", n_samples=300),
        make_filter("projection", config=env.config),
        config=env.config,
        episodes=2,
        seed=3,
        num_envs=2,
    )
    net = _actor(env)[0].module
    losses = fit_intent(net, demos, epochs=15, batch_size=256, lr=3e-3)
    assert losses[-1] < 0.5 * losses[0]


def test_bad_teacher_options_are_one_line_errors():
    env = StormAirspaceEnv(preset="paper-n4", num_envs=1, seed=0)
    with pytest.raises(ValueError, match="mode='nope'"):
        FMTTeacher(config=env.config, mode="nope")
    with pytest.raises(ValueError, match="residual_deg=0"):
        FMTTeacher(config=env.config, residual_deg=0)


def _rr(env, **cfg):
    from torchrl_maf.algorithms import RuleResidualConfig, RuleResidualDDPG, ScheduleConfig

    return RuleResidualDDPG(
        RuleResidualConfig(name="iddpg_rr", cost_critic=True, **cfg),
        env=env,
        filter=make_filter("projection", config=env.config),
        schedule=ScheduleConfig(),
        network={"num_cells": 16, "depth": 1},
    )


def _bc_file(env, path, residual_deg=180.0):
    """A policy file of a (randomly perturbed) rule-residual actor, as fmt_demos.py bc writes."""
    from torchrl_maf.policies import export_policy

    torch.manual_seed(1)
    actor = _actor(env, residual_deg)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.1 * torch.randn_like(p))
    lay = env.obs_layout
    kwargs = dict(
        obs_dim=lay["active"].stop, n_agents=env.n_agents, share_params=True, num_cells=16,
        depth=1, mask_bins=env.config.n_probes, rule_residual_deg=residual_deg,
        heading_index=lay["heading"].start, exit_index=lay["exit_bearing_rel"].start,
        max_turn_deg=env.config.max_turn_deg,
    )  # fmt: skip
    filt = make_filter("projection", config=env.config)
    export_policy(path, actor=actor, actor_kwargs=kwargs, filter_name="projection", filt=filt,
                  env_config=env.config.to_dict())  # fmt: skip
    return actor


def test_bc_start_starts_the_actor_from_the_file_and_the_rule_term_pulls_toward_it(tmp_path):
    env = StormAirspaceEnv(preset="paper-n4", num_envs=4, seed=2)
    cloned = _bc_file(env, tmp_path / "bc.pt")
    algo = _rr(env, bc_start=str(tmp_path / "bc.pt"), actor_warmup=0, rule_weight=1.0)
    td = env.reset()
    assert torch.allclose(algo.actor(td.clone())[keys.INTENT], cloned(td.clone())[keys.INTENT])
    algo.loss.set_keys(reward=keys.REWARD)
    with torch.no_grad():
        data = env.rollout(3, algo.exploration_policy, break_when_any_done=False).reshape(-1)
    batch = data.select(*algo.loss.in_keys, strict=False)
    algo.on_batch({"aircraft_done": 0, "los": 0.0}, frames=12)
    out = algo.update(batch)
    assert float(out["loss_rule"]) == 0.0  # at the start the actor is its anchor
    plain = _rr(env, actor_warmup=0, rule_weight=1.0)
    plain.actor.load_state_dict(algo.actor.state_dict())  # same weights, anchored at 0
    plain.on_batch({"aircraft_done": 0, "los": 0.0}, frames=12)
    assert float(plain.update(batch)["loss_rule"]) > 0.0


def test_a_bc_start_that_does_not_fit_is_a_one_line_error(tmp_path):
    env = StormAirspaceEnv(preset="paper-n4", num_envs=2, seed=2)
    _bc_file(env, tmp_path / "bc90.pt", residual_deg=90.0)
    with pytest.raises(ValueError, match="residual_deg=180") as err:
        _rr(env, bc_start=str(tmp_path / "bc90.pt"))
    assert len(str(err.value).splitlines()) == 1
    with pytest.raises(ValueError, match="does not exist"):
        _rr(env, bc_start=str(tmp_path / "missing.pt"))
    from torchrl_maf.algorithms import algorithm_config

    with pytest.raises(ValueError, match="algorithm.bc_start"):
        algorithm_config({"name": "x", "family": "rule_residual", "bc_start": 3})


def test_trains_from_a_bc_start_exports_and_evaluates(tmp_path, monkeypatch):
    from conftest import TINY_TRAIN
    from torchrl_maf_recipes.train import main as train_main

    from torchrl_maf.evaluation.cli import main as evaluate_main

    monkeypatch.chdir(tmp_path)
    env = StormAirspaceEnv(preset="paper-n4", num_envs=2, seed=2)
    _bc_file(env, tmp_path / "bc.pt")
    run = tmp_path / "rr_bc"
    args = ["algorithm=iddpg_rr", f"algorithm.bc_start={tmp_path / 'bc.pt'}", "network.depth=1"]
    assert train_main([*args, f"run_dir={run}", *TINY_TRAIN]) == 0
    out = tmp_path / "eval"
    rc = evaluate_main(
        ["--methods", f"policy:{run}", "--presets", "paper-n4", "--runs", "2", "--out", str(out)]
    )
    assert rc == 0 and len(list(out.glob("*.json"))) == 1
