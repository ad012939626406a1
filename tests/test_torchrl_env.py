"""StormAirspaceEnv: specs, seeding, partial resets, errors and TorchRL plumbing."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from conftest import scene
from storm_airspace import AirspaceConfig
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import ParallelEnv, RewardSum, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_maf.envs import StormAirspaceEnv

torch.set_num_threads(1)

SMALL = dict(n_aircraft=3, n_storms=2)


def _env(**kw):
    return StormAirspaceEnv(**{**dict(num_envs=2, seed=0), **SMALL, **kw})


def _actions(env, gen):
    shape = env.action_spec[("agents", "action")].shape
    return (torch.rand(shape, generator=gen) * 2 - 1).float()


def _rollout(env, steps, seed=0):
    """Rollout with seeded random actions (the env's own rand_action uses the global RNG)."""
    gen = torch.Generator().manual_seed(seed)

    def policy(td):
        td["agents", "action"] = _actions(env, gen)
        return td

    return env.rollout(steps, policy, break_when_any_done=False)


def test_specs_pass_torchrl_check():
    check_env_specs(_env(), break_when_any_done="both")
    check_env_specs(
        StormAirspaceEnv(num_envs=1, preset="paper-n4", seed=1), break_when_any_done="both"
    )


def test_keys_and_shapes():
    env = _env(num_envs=3)
    td = env.reset()
    E, N = 3, 3
    assert td.batch_size == torch.Size([E])
    assert td["agents"].batch_size == torch.Size([E, N])
    obs_dim, state_dim = env.sim.obs_dim, env.sim.state_dim
    expect = {
        ("agents", "observation"): ((E, N, obs_dim), torch.float32),
        ("agents", "action_mask"): ((E, N, 12), torch.float32),
        ("agents", "active"): ((E, N, 1), torch.bool),
        ("agents", "outcome"): ((E, N, 1), torch.int64),
        ("agents", "done"): ((E, N, 1), torch.bool),
        ("agents", "cost"): ((E, N, 1), torch.float32),
        "state": ((E, state_dim), torch.float32),
        "done": ((E, 1), torch.bool),
        "terminated": ((E, 1), torch.bool),
        "truncated": ((E, 1), torch.bool),
    }
    for key, (shape, dtype) in expect.items():
        assert td[key].shape == shape and td[key].dtype == dtype, key
    td["agents", "action"] = torch.zeros(E, N, 1)
    out = env.step(td)["next"]
    assert out["agents", "reward"].shape == (E, N, 1)
    assert out["agents", "cost"].shape == (E, N, 1)
    # per-agent flags are observations, not done keys: a finished aircraft never resets
    assert ("agents", "done") not in env.done_keys
    assert set(env.done_keys) == {"done", "terminated", "truncated"}
    assert env.reward_keys == [("agents", "reward")]


def test_same_seed_same_rollout_different_seed_differs():
    a = _rollout(_env(seed=3), 30)
    b = _rollout(_env(seed=3), 30)
    c = _rollout(_env(seed=4), 30)
    assert (a == b).all()
    assert not torch.equal(a["agents", "observation"], c["agents", "observation"])
    # set_seed after construction restores the same draws
    env = _env(seed=99)
    env.set_seed(3)
    d = _rollout(env, 30)
    assert torch.equal(a["next", "agents", "reward"], d["next", "agents", "reward"])


def test_partial_reset_only_restarts_flagged_envs():
    env = _env(num_envs=3)
    td = env.reset()
    gen = torch.Generator().manual_seed(0)
    for _ in range(10):
        td["agents", "action"] = _actions(env, gen)
        td = env.step_mdp(env.step(td))
    before = td.clone()
    sim_t = env.sim.t.copy()
    # as a collector does: the current data with a "_reset" entry
    td["_reset"] = torch.tensor([[False], [True], [False]])
    after = env.reset(td)
    assert env.sim.t.tolist() == [sim_t[0], 0, sim_t[2]]
    for k in (("agents", "observation"), ("agents", "action_mask"), "state"):
        assert torch.equal(after[k][[0, 2]], before[k][[0, 2]])
        assert not torch.equal(after[k][1], before[k][1])


def test_done_flags_follow_the_aircraft_outcomes():
    env = _env(num_envs=4)
    td = _rollout(env, env.config.episode_steps + 1)
    nxt = td["next"]
    oc = nxt["agents", "outcome"]
    assert torch.equal(nxt["agents", "done"], oc != 0)
    assert torch.equal(nxt["agents", "truncated"], oc == 5)
    assert torch.equal(nxt["agents", "terminated"], (oc != 0) & (oc != 5))
    assert torch.equal(nxt["done"][..., 0], (oc != 0).all(-2)[..., 0])
    # every scenario finishes within the cap; an aircraft's last step costs 1 exactly when
    # it ended in a loss of separation (aircraft or storm)
    assert nxt["done"].any(1).all()
    ends = nxt["agents", "done"] & ~td["agents", "done"]
    assert ends.any()
    los = (oc == 2) | (oc == 3)
    assert torch.equal(nxt["agents", "cost"][ends] > 0, los[ends])
    # the outcome of a finished episode survives the automatic reset that follows it
    assert (oc[nxt["done"][..., 0]] != 0).all()


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_action_raises_value_error(bad):
    env = _env()
    td = env.reset()
    td["agents", "action"] = torch.zeros(2, 3, 1)
    td["agents", "action"][1, 0, 0] = bad
    with pytest.raises(ValueError, match=r"\(1, 0\)"):
        env.step(td)


def test_wrong_action_shape_raises_value_error():
    env = _env()
    td = env.reset()
    td.set("agents", TensorDict({"action": torch.zeros(2, 3, 2)}, batch_size=[2, 3]))
    with pytest.raises(ValueError, match=r"\(2, 3, 2\).*expected \(2, 3, 1\)"):
        env._step(td)


def test_out_of_range_actions_are_clipped():
    outs = []
    for scale in (5.0, 1.0):
        env = _env()
        td = env.reset()
        td["agents", "action"] = torch.tensor([[[1.0], [-1.0], [0.5]]] * 2) * torch.tensor(
            [scale, scale, 1.0]
        ).view(1, 3, 1)
        outs.append(env.step(td)["next"])
    assert torch.equal(outs[0]["agents", "observation"], outs[1]["agents", "observation"])
    assert torch.equal(outs[0]["agents", "reward"], outs[1]["agents", "reward"])


def test_constructor_arguments():
    env = StormAirspaceEnv(AirspaceConfig(n_aircraft=2), num_envs=1, n_storms=1)
    assert (env.n_agents, env.sim.S) == (2, 1)
    assert StormAirspaceEnv(preset="scale-300").n_agents == 12
    assert StormAirspaceEnv({"n_aircraft": 5}).n_agents == 5
    with pytest.raises(ValueError, match="num_envs=0"):
        StormAirspaceEnv(num_envs=0)
    with pytest.raises(ValueError, match="n_aircraft"):
        StormAirspaceEnv(n_aircraft=-1)
    with pytest.raises(ValueError, match="unknown AirspaceConfig field"):
        StormAirspaceEnv(n_planes=3)


def test_scenario_replay_in_every_form(tmp_path):
    sc = scene([((0.0, 50.0), (200.0, 120.0)), ((60.0, 0.0), (140.0, 200.0), 2)])
    path = tmp_path / "s.yaml"
    sc.save(path)
    rolls = [
        _rollout(StormAirspaceEnv(scenario=s, num_envs=1, seed=i), 20)
        for i, s in enumerate((sc, sc.to_dict(), path, str(path)))
    ]
    for r in rolls[1:]:
        assert torch.equal(r["agents", "observation"], rolls[0]["agents", "observation"])
    with pytest.raises(TypeError):
        StormAirspaceEnv(scenario=42)


def test_reward_sum_transform():
    env = TransformedEnv(
        _env(), RewardSum(in_keys=[("agents", "reward")], out_keys=[("agents", "episode_reward")])
    )
    td = _rollout(env, 12)
    ep = td["next", "agents", "episode_reward"]
    np.testing.assert_allclose(ep[:, -1], td["next", "agents", "reward"].sum(1), rtol=1e-5)


def test_serial_env_and_collector():
    penv = SerialEnv(2, lambda: _env(num_envs=2))
    td = penv.rollout(5, break_when_any_done=False)
    assert td["agents", "observation"].shape[:4] == (2, 2, 5, 3)
    col = Collector(_env(num_envs=4), policy=None, frames_per_batch=40, total_frames=80)
    n = 0
    for batch in col:
        assert batch["next", "agents", "reward"].shape == (4, 10, 3, 1)
        n += batch.numel()
    col.shutdown()
    assert n == 80


def test_collector_resets_finished_scenarios():
    # 80-step cap: a 150-frame collection must pass at least one reset
    env = _env(num_envs=1, size_nm=(100.0, 100.0), max_steps=80, entry_spread_steps=10)
    col = Collector(env, policy=None, frames_per_batch=150, total_frames=150)
    batch = next(iter(col))
    col.shutdown()
    assert batch["next", "done"].any()
    t = batch["agents", "observation"][..., 0, -2]  # the "time" feature of aircraft 0
    assert (t.diff(dim=-1) < 0).any()  # time went back to 0 after the reset


def test_parallel_env_matches_serial_env():
    # about 6 s here: two worker processes
    make = functools.partial(_env, num_envs=2)
    penv = ParallelEnv(2, make, mp_start_method="fork")
    try:
        penv.set_seed(0)
        a = penv.rollout(5, break_when_any_done=False)
    finally:
        penv.close()
    senv = SerialEnv(2, make)
    senv.set_seed(0)
    b = senv.rollout(5, break_when_any_done=False)
    assert a["agents", "observation"].shape == b["agents", "observation"].shape
    assert torch.equal(a[..., 0]["agents", "observation"], b[..., 0]["agents", "observation"])


def test_floor_env_mirrors_the_layout_and_returns_zeros():
    from torchrl_maf.bench.env import FloorEnv

    env = _env()
    floor = FloorEnv(ref=env)
    check_env_specs(floor)
    td = floor.rand_step(floor.reset())
    real = env.rand_step(env.reset())
    assert set(td.keys(True, True)) == set(real.keys(True, True))
    for key in td.keys(True, True):
        assert td[key].shape == real[key].shape and td[key].dtype == real[key].dtype, key
    assert td["next", "agents", "observation"].abs().sum() == 0


def test_bench_env_command_writes_its_table_and_json(tmp_path, capsys):
    import json

    from torchrl_maf.bench.env import main

    out = tmp_path / "bench.json"
    argv = ["--num-envs", "2", "--n-aircraft", "3", "--steps", "2", "--repeats", "1"]
    assert main([*argv, "--warmup", "2", "--json", str(out)]) == 0
    assert "| 2 | 3 |" in capsys.readouterr().out
    (r,) = json.loads(out.read_text())["results"]
    assert r["num_envs"] == 2 and r["ratio_to_floor"]["step"] > 0
    with pytest.raises(SystemExit):
        main(["--num-envs", "0"])
