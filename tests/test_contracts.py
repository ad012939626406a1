"""The contracts declared once: the outcome enum, the key table, the env's simulator API."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import storm_airspace
import torch
from storm_airspace import FINAL_OUTCOMES, OUTCOMES, Outcome

from torchrl_maf import keys
from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.evaluation import OUTCOME_KEYS, evaluate
from torchrl_maf.planners import StraightLinePolicy

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"


def test_outcome_codes_and_one_spelling():
    assert [int(o) for o in Outcome] == [0, 1, 2, 3, 4, 5]
    assert OUTCOMES == {0: "flying", 1: "reached", 2: "aircraft_los", 3: "storm_los",
                        4: "left_airspace", 5: "timeout"}  # fmt: skip
    assert OUTCOME_KEYS == {o.key: int(o) for o in FINAL_OUTCOMES}
    assert Outcome.from_key("left_airspace") is Outcome.LEFT_AIRSPACE
    assert [o for o in Outcome if o.is_los] == [Outcome.AIRCRAFT_LOS, Outcome.STORM_LOS]
    # the old module-level names are the members
    assert storm_airspace.LEFT is Outcome.LEFT_AIRSPACE and storm_airspace.REACHED == 1


def test_outcome_keys_are_what_stored_results_hold():
    files = sorted(RESULTS.rglob("*.json"))
    stored = [json.loads(f.read_text()) for f in files[:200]]
    counts = [d["counts"] for d in stored if d.get("format") == "torchrl-maf/evaluation"]
    assert counts, "no stored evaluation result found"
    assert all(set(c) == set(OUTCOME_KEYS) for c in counts)


def test_outcome_module_imports_neither_numpy_nor_torch():
    code = (
        "import importlib.util, sys; p = sys.argv[1]; "
        "s = importlib.util.spec_from_file_location('o', p); m = importlib.util.module_from_spec(s); "
        "s.loader.exec_module(m); print('numpy' in sys.modules, 'torch' in sys.modules)"
    )
    path = Path(storm_airspace.__file__).with_name("outcomes.py")
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True)
    assert out.stdout.split() == ["False", "False"], out.stderr


def test_key_table_is_a_leaf_and_matches_the_env():
    # what importing the table pulls in beyond the package root itself: only the table
    probe = "import sys, {}; print(sorted(m for m in sys.modules if m.startswith('torchrl_maf.')))"
    run = [subprocess.run([sys.executable, "-c", probe.format(m)], capture_output=True, text=True)
           for m in ("torchrl_maf", "torchrl_maf.keys")]  # fmt: skip
    root, table = (eval(r.stdout) for r in run)
    assert sorted(set(table) - set(root)) == ["torchrl_maf.keys"], run[1].stderr
    env = StormAirspaceEnv(num_envs=2, n_aircraft=3, seed=0)
    obs_keys = set(env.observation_spec.keys(True, True))
    for k in (keys.OBSERVATION, keys.ACTION_MASK, keys.ACTIVE, keys.OUTCOME, keys.COST,
              keys.AGENT_DONE, keys.AGENT_TERMINATED, keys.AGENT_TRUNCATED, keys.STATE):  # fmt: skip
        assert k in obs_keys, k
    assert keys.ACTION in set(env.action_spec.keys(True, True))
    assert keys.REWARD in set(env.reward_spec.keys(True, True))
    assert {keys.DONE, keys.TERMINATED, keys.TRUNCATED} <= set(env.done_spec.keys(True, True))
    from torchrl_maf.filters import ACTION_KEY, MASK_KEY, OBSERVATION_KEY, RAW_ACTION_KEY

    assert (ACTION_KEY, MASK_KEY, OBSERVATION_KEY, RAW_ACTION_KEY) == (
        keys.ACTION, keys.ACTION_MASK, keys.OBSERVATION, keys.ACTION_RAW)  # fmt: skip


def test_env_exposes_what_callers_took_from_sim():
    env = StormAirspaceEnv(num_envs=2, n_aircraft=3, seed=0)
    assert env.obs_dim == env.observation_spec[keys.OBSERVATION].shape[-1]
    assert env.state_dim == env.observation_spec[keys.STATE].shape[-1]
    assert env.obs_layout["active"].stop <= env.obs_dim
    state = env.rng_state()
    a = env.reset()["state"].clone()
    env.set_rng_state(state)
    assert torch.equal(env.reset()["state"], a)  # the same scenarios again
    env.rng = np.random.default_rng(5)
    rec = env.recorder(1)
    td = env.reset()
    rec()
    assert not env.all_done and (env.outcomes() == Outcome.FLYING).all()
    env.step(StraightLinePolicy(config=env.config)(td))
    rec()
    assert rec.recording.n_frames == 2 and set(env.metrics()) >= {"outcome", "flown_nm"}


def test_env_read_only_views_of_aircraft_and_storms():
    # what the experiments read: copies, so writing to them changes nothing
    env = StormAirspaceEnv(num_envs=2, n_aircraft=3, seed=0)
    td = env.reset()
    E, N, S = 2, 3, env.config.n_storms
    pos, hdg, exits = env.positions, env.headings_rad, env.exits
    assert pos.shape == exits.shape == (E, N, 2) and hdg.shape == (E, N)
    assert env.entry_steps.shape == (E, N) and (env.time_steps == 0).all()
    # the observation's exit vector is (exit - position) / larger side
    ly, side = env.obs_layout, max(env.config.size_nm)
    vec = td[keys.OBSERVATION][..., ly["exit_vector"]].double().numpy()
    np.testing.assert_allclose(vec, (exits - pos) / side, atol=1e-5)
    pos[:] = 0.0
    hdg[:] = 0.0
    assert not (env.positions == 0).all() and env.headings_rad.any()
    d = env.storm_distance_nm()
    assert d.shape == (E, N, S) and (d >= 0).all()
    at_exits = env.storm_distance_nm(env.exits)
    assert at_exits.shape == (E, N, S)
    np.testing.assert_allclose(env.storm_distance_nm(env.positions), d)
    env.step(StraightLinePolicy(config=env.config)(td))
    assert (env.time_steps == 1).all()
    with pytest.raises(ValueError, match="points has shape"):
        env.storm_distance_nm(np.zeros((E, 2)))


def test_evaluate_on_an_env_uses_its_own_scenarios():
    pol = StraightLinePolicy(config=StormAirspaceEnv(n_aircraft=3).config)
    env = StormAirspaceEnv(num_envs=3, n_aircraft=3, seed=4)
    res = evaluate(pol, env=env, record_runs=())
    assert res.n_runs == 3 and sum(res.counts.values()) == 9
    assert res.reward["mean"] < 0  # per-step costs
    env.set_seed(4)
    again = evaluate(pol, env=env, record_runs=())
    assert again.counts == res.counts and again.reward == res.reward
