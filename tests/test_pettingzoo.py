"""The PettingZoo ParallelEnv: API and seed tests, agent life cycle, spaces, infos, errors."""

from __future__ import annotations

import warnings

import matplotlib
import numpy as np
import pytest
import storm_airspace
from gymnasium import spaces
from pettingzoo.test import parallel_api_test, parallel_seed_test
from storm_airspace.pettingzoo_env import StormAirspaceParallelEnv

matplotlib.use("Agg")  # headless: rendering never needs a display


def _scenario(aircraft, storms=(), size=(200, 200)):
    return {"size_nm": list(size), "aircraft": list(aircraft), "storms": list(storms)}


def _random_actions(env, rng):
    return {a: rng.uniform(-1, 1, size=1).astype(np.float32) for a in env.agents}


def test_parallel_api_test_passes_over_whole_episodes():
    env = storm_airspace.parallel_env(preset="paper-n8", seed=0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        # 200 cycles > the 150-step cap: both resets of the test run to the end
        parallel_api_test(env, num_cycles=200)
    messages = [str(w.message) for w in caught]
    assert not [m for m in messages if "agent" in m.lower()], messages


def test_parallel_seed_test_passes():
    parallel_seed_test(lambda: storm_airspace.parallel_env(preset="paper-n4"), num_cycles=50)


def test_same_seed_and_actions_give_the_same_episode():
    envs = [storm_airspace.parallel_env(preset="paper-n6", sigma=0.2) for _ in range(2)]
    rngs = [np.random.default_rng(3), np.random.default_rng(3)]
    outs = [env.reset(seed=11) for env in envs]
    for a, b in zip(outs[0][0].values(), outs[1][0].values(), strict=True):
        np.testing.assert_array_equal(a, b)
    while envs[0].agents:
        steps = [env.step(_random_actions(env, rng)) for env, rng in zip(envs, rngs, strict=True)]
        (o1, r1, te1, tr1, i1), (o2, r2, te2, tr2, i2) = steps
        assert r1 == r2 and te1 == te2 and tr1 == tr2
        for k in o1:
            np.testing.assert_array_equal(o1[k], o2[k])
            np.testing.assert_array_equal(i1[k]["heading_mask"], i2[k]["heading_mask"])
        assert envs[0].agents == envs[1].agents
    np.testing.assert_array_equal(envs[0].state(), envs[1].state())
    # another seed gives another scenario
    other, _ = envs[1].reset(seed=12)
    first, _ = envs[0].reset(seed=11)
    assert not np.array_equal(first["aircraft_0"], other["aircraft_0"])


def test_constructor_seed_and_reset_seed_agree():
    a, _ = storm_airspace.parallel_env(preset="paper-n4", seed=5).reset()
    b, _ = storm_airspace.parallel_env(preset="paper-n4").reset(seed=5)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])


def test_spaces_infos_and_state():
    env = storm_airspace.parallel_env(preset="paper-n4", seed=0)
    assert env.possible_agents == [f"aircraft_{i}" for i in range(4)]
    obs, infos = env.reset()
    assert env.agents == env.possible_agents
    for agent in env.possible_agents:
        act = env.action_space(agent)
        assert isinstance(act, spaces.Box) and act.shape == (1,) and act.dtype == np.float32
        assert act.low[0] == -1 and act.high[0] == 1
        space = env.observation_space(agent)
        assert space.shape == (env.sim.obs_dim,) and obs[agent].dtype == np.float32
        info = infos[agent]
        assert set(info) >= {"heading_mask", "outcome", "active", "cost"}
        assert info["heading_mask"].shape == (12,)
        assert set(np.unique(info["heading_mask"])) <= {0.0, 0.5, 1.0}
        assert info["outcome"] == 0
    state = env.state()
    assert state.shape == env.state_space.shape == (env.sim.state_dim,)
    assert env.metadata["name"] == "storm_airspace_v0"
    assert set(env.metadata["render_modes"]) == {"human", "rgb_array"}


def test_observations_stay_in_the_observation_space():
    env = storm_airspace.parallel_env(preset="paper-n8", sigma=0.3)
    rng = np.random.default_rng(0)
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        while True:
            for agent, o in obs.items():
                assert env.observation_space(agent).contains(o), agent
            if not env.agents:
                break
            obs, *_ = env.step(_random_actions(env, rng))


def test_waiting_aircraft_are_agents_and_ignore_actions():
    sc = _scenario(
        [
            {"entry": [0, 100], "exit": [200, 100], "entry_step": 0},
            {"entry": [100, 0], "exit": [100, 200], "entry_step": 5},
        ]
    )
    env = storm_airspace.parallel_env(scenario=sc)
    obs, infos = env.reset()
    act = env.sim.layout["active"]
    assert "aircraft_1" in env.agents
    assert obs["aircraft_1"][act][0] == 0 and infos["aircraft_1"]["active"] is False
    assert obs["aircraft_0"][act][0] == 1 and infos["aircraft_0"]["active"] is True
    hdg0 = env.sim.hdg[0, 1]
    for _ in range(3):
        _, rewards, *_ = env.step({"aircraft_0": np.zeros(1), "aircraft_1": np.ones(1)})
        assert rewards["aircraft_1"] == 0.0
    assert env.sim.hdg[0, 1] == hdg0  # the hard right turn was ignored
    np.testing.assert_allclose(env.sim.pos[0, 1], [100, 0])


def test_agents_that_end_leave_agents_and_stay_gone():
    env = storm_airspace.parallel_env(preset="paper-n8", seed=1)
    rng = np.random.default_rng(1)
    env.reset()
    finished: set[str] = set()
    while env.agents:
        before = list(env.agents)
        obs, rewards, terms, truncs, infos = env.step(_random_actions(env, rng))
        # every agent alive before the step gets its last observation, reward and flags
        assert set(obs) == set(rewards) == set(terms) == set(truncs) == set(infos) == set(before)
        ended = {a for a in before if terms[a] or truncs[a]}
        for a in ended:
            assert infos[a]["outcome"] != 0 and infos[a]["active"] is False
        assert set(env.agents) == set(before) - ended
        assert not finished & set(env.agents)
        if ended and env.agents:
            gone = sorted(ended)[0]
            with pytest.raises(ValueError, match="not in agents"):
                env.step({gone: np.zeros(1)})
        finished |= ended
    assert finished == set(env.possible_agents)
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_loss_of_separation_terminates_with_cost_and_penalty():
    head_on = _scenario(
        [
            {"entry": [0, 100], "exit": [200, 100], "entry_step": 0},
            {"entry": [200, 100], "exit": [0, 100], "entry_step": 0},
        ]
    )
    env = storm_airspace.parallel_env(scenario=head_on)
    env.reset()
    while env.agents:
        obs, rewards, terms, truncs, infos = env.step({})
    assert terms == {"aircraft_0": True, "aircraft_1": True}
    assert truncs == {"aircraft_0": False, "aircraft_1": False}
    for a in terms:
        assert infos[a]["outcome"] == 2 and infos[a]["cost"] == 1.0
        assert rewards[a] < -9  # the separation penalty of -10


def test_step_cap_truncates():
    sc = _scenario([{"entry": [0, 100], "exit": [200, 100], "entry_step": 0}])
    # a 10-step cap must also be valid for the generator fields of the base config
    env = storm_airspace.parallel_env(
        scenario=sc, max_steps=10, entry_spread_steps=0, route_length_frac=(0.05, 0.05)
    )
    env.reset()
    for _ in range(10):
        _, _, terms, truncs, infos = env.step({})
    assert truncs == {"aircraft_0": True} and terms == {"aircraft_0": False}
    assert infos["aircraft_0"]["outcome"] == 5 and env.agents == []


def test_scenario_replay_gives_the_same_episode_each_reset():
    sc = _scenario(
        [{"entry": [0, 80], "exit": [200, 120], "entry_step": 0},
         {"entry": [40, 0], "exit": [160, 200], "entry_step": 3}],
        storms=[{"center": [100, 100], "velocity_kt": [-60, 0], "semi_major_nm": 12,
                 "semi_minor_nm": 6, "angle_deg": 30}],
    )  # fmt: skip
    env = storm_airspace.parallel_env(scenario=sc, seed=0)
    runs = []
    for _ in range(2):
        env.reset()
        traj = []
        while env.agents:
            obs, *_ = env.step({a: np.array([0.3]) for a in env.agents})
            traj.append(np.concatenate(list(obs.values())))
        runs.append(traj)
    assert len(runs[0]) == len(runs[1])
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a, b)


def test_config_and_preset_arguments():
    env = storm_airspace.parallel_env(preset="scale-300", n_storms=2)
    assert env.config.n_aircraft == 12 and env.config.n_storms == 2
    env = StormAirspaceParallelEnv(config=storm_airspace.AirspaceConfig(n_aircraft=2))
    assert env.possible_agents == ["aircraft_0", "aircraft_1"]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"render_mode": "rgb"}, "render_mode='rgb'"),
        ({"preset": "paper-n9"}, "unknown preset"),
        ({"n_aircraft": 0}, "n_aircraft"),
        ({"not_a_field": 1}, "not_a_field"),
        ({"scenario": 42}, "scenario=42"),
    ],
)
def test_bad_constructor_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        storm_airspace.parallel_env(**kwargs)


def test_bad_actions_raise():
    env = storm_airspace.parallel_env(preset="paper-n4", seed=0)
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset()
    with pytest.raises(ValueError, match="finite"):
        env.step({"aircraft_0": np.array([np.nan])})
    with pytest.raises(ValueError, match="shape"):
        env.step({"aircraft_0": np.zeros(2)})
    with pytest.raises(ValueError, match="aircraft_9"):
        env.step({"aircraft_9": np.zeros(1)})
    with pytest.raises(ValueError, match="aircraft_7"):
        env.observation_space("aircraft_7")


def test_aec_api_and_torchrl_wrapper_accept_the_env():
    """The infos carry no discrete 'action_mask' and no strings, so standard tools work."""
    from pettingzoo.test import api_test
    from pettingzoo.utils.conversions import parallel_to_aec
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper

    api_test(parallel_to_aec(storm_airspace.parallel_env(preset="paper-n4", seed=0)), num_cycles=30)
    td = PettingZooWrapper(storm_airspace.parallel_env(preset="paper-n4", seed=0)).rollout(5)
    assert td.batch_size[0] >= 1
