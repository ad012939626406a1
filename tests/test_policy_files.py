"""Policy files: weights-only loading, clear errors for foreign files, any aircraft count."""

from __future__ import annotations

import doctest
import json
import pickle

import numpy as np
import pytest
import torch
from storm_airspace import AirspaceConfig
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.modules import MultiAgentMLP

import torchrl_maf
from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.evaluation import evaluate
from torchrl_maf.filters import DEFAULT_CHECKPOINT, make_filter
from torchrl_maf.modules import make_actor
from torchrl_maf.modules.actor_critic import AnyAgentCountMLP
from torchrl_maf.policies import (
    POLICY_DIR,
    export_policy,
    list_pretrained,
    load_policy,
)
from torchrl_maf.policies import files as pretrained
from torchrl_maf.training.checkpoint import rng_state, save_checkpoint

ACTION = ("agents", "action")
SHARED = "iddpg_maf"  # a shipped shared-parameter policy with the MAF-Net filter


def _one_line_error(path, match: str | None = None) -> str:
    with pytest.raises(ValueError, match=match) as err:
        load_policy(path)
    msg = str(err.value)
    assert str(path) in msg and "\n" not in msg, msg
    return msg


class _Payload:
    """Unpickling this runs code: it creates the marker file."""

    def __init__(self, marker) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _tiny_policy_state(n_agents: int = 4, share_params: bool = False):
    cfg = AirspaceConfig(n_aircraft=n_agents)
    obs_dim = StormAirspaceEnv(cfg, num_envs=1).sim.obs_dim
    kwargs = dict(obs_dim=obs_dim, n_agents=n_agents, share_params=share_params, num_cells=8)
    torch.manual_seed(0)
    actor = make_actor(depth=1, **kwargs)
    return cfg, actor, {**kwargs, "depth": 1}


def _export_tiny(path, n_agents: int = 4, share_params: bool = False, info=None):
    cfg, actor, kwargs = _tiny_policy_state(n_agents, share_params)
    return export_policy(
        path,
        actor=actor,
        actor_kwargs=kwargs,
        filter_name="identity",
        filt=make_filter("identity", config=cfg),
        env_config=cfg.to_dict(),
        info=info,
    )


# ---------------------------------------------------------------------------- untrusted files
def test_a_pickle_payload_is_refused_and_never_runs(tmp_path):
    marker = tmp_path / "payload-ran"
    # the payload where a policy file keeps plain values, in a well-formed torch archive
    path = tmp_path / "evil.pt"
    state = torch.load(POLICY_DIR / "iddpg.pt", weights_only=True)
    state["info"] = {"note": _Payload(marker)}
    torch.save(state, path)
    msg = _one_line_error(path, "refused")
    assert "tensors and plain values" in msg
    # and as a bare pickle
    bare = tmp_path / "bare.pt"
    bare.write_bytes(pickle.dumps(_Payload(marker)))
    _one_line_error(bare)
    assert not marker.exists()


def test_shipped_policy_files_hold_only_tensors_and_plain_values():
    assert set(list_pretrained()) >= {"ddpg", "iddpg", "iddpg_maf"}
    for name in list_pretrained():
        state = torch.load(POLICY_DIR / f"{name}.pt", map_location="cpu", weights_only=True)
        assert state["format"] == 1, name


def _foreign_files(tmp_path):
    src = (POLICY_DIR / "iddpg.pt").read_bytes()
    files = {}

    def write(name, data):
        p = tmp_path / name
        p.write_bytes(data) if isinstance(data, bytes) else p.write_text(data)
        files[name] = p

    write("truncated.pt", src[: len(src) // 2])
    write("empty.pt", b"")
    write("random.pt", np.random.default_rng(0).bytes(4096))
    write("policy.json", json.dumps({"format": 1, "actor_kwargs": {}}))
    files["mafnet"] = DEFAULT_CHECKPOINT
    # a training checkpoint: optimiser state, rng states (numpy arrays: not plain values)
    files["checkpoint.pt"] = save_checkpoint(
        tmp_path / "run" / "checkpoint.pt",
        {"loss": {"w": torch.zeros(2)}, "opt_actor": {}, "rng": rng_state()},
    )
    files["plain_checkpoint.pt"] = save_checkpoint(
        tmp_path / "plain_checkpoint.pt", {"loss": {"w": torch.zeros(2)}, "opt_actor": {}}
    )
    good = torch.load(POLICY_DIR / "iddpg.pt", weights_only=True)
    for name, edit in {
        "no_actor_state.pt": lambda s: s.pop("actor_state"),
        "no_env_config.pt": lambda s: s.pop("env_config"),
        "format2.pt": lambda s: s.update(format=2),
        "bad_weights.pt": lambda s: s["actor_kwargs"].update(num_cells=64),
        "bad_kwargs.pt": lambda s: s["actor_kwargs"].update(obs_dim="72"),
        "bad_config.pt": lambda s: s["env_config"].update(n_aircraft=0),
        "bad_filter.pt": lambda s: s.update(filter="no-such-filter"),
    }.items():
        s = {k: (dict(v) if isinstance(v, dict) else v) for k, v in good.items()}
        edit(s)
        torch.save(s, tmp_path / name)
        files[name] = tmp_path / name
    torch.save(torch.zeros(3), tmp_path / "tensor.pt")
    files["tensor.pt"] = tmp_path / "tensor.pt"
    (tmp_path / "folder.pt").mkdir()
    files["folder.pt"] = tmp_path / "folder.pt"
    files["missing.pt"] = tmp_path / "missing.pt"
    return files


EXPECTED = {
    "truncated.pt": "not a torch.save archive",
    "empty.pt": "is empty",
    "random.pt": "not a torch.save archive",
    "policy.json": "not a torch.save archive",
    "mafnet": "MAF-Net filter checkpoint",
    "checkpoint.pt": "training checkpoint",
    "plain_checkpoint.pt": "training checkpoint",
    "no_actor_state.pt": "damaged: no ['actor_state']",
    "no_env_config.pt": "damaged: no ['env_config']",
    "format2.pt": "format 2",
    "bad_weights.pt": "actor weights do not fit",
    "bad_kwargs.pt": "obs_dim",
    "bad_config.pt": "env_config is invalid",
    "bad_filter.pt": "no-such-filter",
    "tensor.pt": "holds a Tensor, not a dict",
    "folder.pt": "is not a file",
    "missing.pt": "does not exist",
}


def test_every_broken_or_foreign_file_is_a_one_line_value_error_naming_it(tmp_path):
    files = _foreign_files(tmp_path)
    assert set(files) == set(EXPECTED)
    for name, path in files.items():
        msg = _one_line_error(path)
        assert EXPECTED[name] in msg, (name, msg)
        if name not in ("missing.pt", "bad_filter.pt"):
            assert "expected a torchrl-maf policy file" in msg or "damaged" in msg, msg


def test_export_writes_plain_values_and_refuses_what_it_could_not_read_back(tmp_path):
    info = {"eval": {"reached": np.float64(0.5)}, "frames": np.int64(7), "curve": np.ones(2)}
    path = _export_tiny(tmp_path / "p.pt", info=info)
    policy = load_policy(path)
    assert policy.info == {"eval": {"reached": 0.5}, "frames": 7, "curve": [1.0, 1.0]}
    assert type(policy.info["frames"]) is int
    with pytest.raises(ValueError, match="not a tensor or a plain Python value"):
        _export_tiny(tmp_path / "q.pt", info={"x": object()})
    assert not (tmp_path / "q.pt").exists()


def test_docstring_examples_run():
    result = doctest.testmod(pretrained)
    assert result.attempted >= 3 and result.failed == 0
    import torchrl_maf.modules.actor_critic as ac

    result = doctest.testmod(ac)
    assert result.attempted >= 3 and result.failed == 0


# ---------------------------------------------------------------------------- any aircraft count
def test_any_agent_count_mlp_matches_the_fixed_count_network_exactly():
    torch.manual_seed(0)
    kw = dict(n_agent_inputs=72, n_agent_outputs=1, depth=2, num_cells=32)
    fixed = MultiAgentMLP(n_agents=8, centralized=False, share_params=True, **kw)
    anyn = AnyAgentCountMLP(**kw)
    assert {k: v.shape for k, v in fixed.state_dict().items()} == {
        k: v.shape for k, v in anyn.state_dict().items()
    }
    anyn.load_state_dict(fixed.state_dict())
    x = torch.randn(5, 3, 8, 72)
    assert torch.equal(anyn(x), fixed(x))
    for n in (1, 3, 12):
        other = MultiAgentMLP(n_agents=n, centralized=False, share_params=True, **kw)
        other.load_state_dict(fixed.state_dict())
        x = torch.randn(4, n, 72)
        assert torch.equal(anyn(x), other(x))
    with pytest.raises(ValueError, match="share_params=True"):
        make_actor(obs_dim=5, n_agents=3, share_params=False, any_agent_count=True)


@pytest.mark.parametrize("n", [3, 12])
def test_a_shipped_shared_policy_flies_any_aircraft_count_without_config(n):
    policy = torchrl_maf.load_pretrained_policy(SHARED)
    assert policy.env_config["n_aircraft"] == 8
    # evaluate: every aircraft-run gets an outcome
    res = evaluate(policy, config={"n_aircraft": n}, n_runs=2, seed=0, record_runs=())
    assert sum(res.counts.values()) == 2 * n and res.n_aircraft == n
    # the same as the policy rebuilt for this config (what the CLI passes)
    env = StormAirspaceEnv(num_envs=2, n_aircraft=n, seed=0)
    rebuilt = torchrl_maf.load_pretrained_policy(SHARED, config=env.config)
    again = evaluate(rebuilt, config={"n_aircraft": n}, n_runs=2, seed=0, record_runs=())
    assert again.counts == res.counts and again.distance_ratio == res.distance_ratio
    # env.rollout, and actions equal to those of an actor built for n aircraft
    with set_interaction_type(InteractionType.DETERMINISTIC), torch.no_grad():
        td = env.rollout(25, policy, break_when_any_done=False)
    assert td.shape == (2, 25) and td[ACTION].shape == (2, 25, n, 1)
    state = torch.load(POLICY_DIR / f"{SHARED}.pt", weights_only=True)
    fixed = make_actor(**{**state["actor_kwargs"], "n_agents": n})
    fixed.load_state_dict(state["actor_state"])
    obs = td.select(("agents", "observation")).clone()
    with torch.no_grad():
        assert torch.equal(policy[0](obs.clone())[ACTION], fixed(obs.clone())[ACTION])


def test_the_shared_policy_is_unchanged_on_its_own_aircraft_count():
    policy = torchrl_maf.load_pretrained_policy(SHARED)
    state = torch.load(POLICY_DIR / f"{SHARED}.pt", weights_only=True)
    fixed = make_actor(**state["actor_kwargs"])  # the N=8 network of the file
    fixed.load_state_dict(state["actor_state"])
    td = StormAirspaceEnv(num_envs=3, seed=1).reset()
    with torch.no_grad():
        assert torch.equal(policy[0](td.clone())[ACTION], fixed(td.clone())[ACTION])


def test_an_independent_actor_on_another_count_fails_before_any_step(tmp_path):
    path = _export_tiny(tmp_path / "ddpg4.pt", n_agents=4, share_params=False)
    policy = load_policy(path)
    ok = evaluate(policy, config={"n_aircraft": 4}, n_runs=1, record_runs=())
    assert sum(ok.counts.values()) == 4
    env = StormAirspaceEnv(num_envs=1, n_aircraft=3, seed=0)
    with pytest.raises(ValueError) as err:
        env.rollout(5, policy, break_when_any_done=False)
    msg = str(err.value)
    assert "one actor per aircraft" in msg and "n_aircraft=4" in msg and "cannot fly 3" in msg
    assert str(path) in msg and "\n" not in msg
    assert int(env.sim.t.max()) == 0  # not a single step was flown
    with pytest.raises(ValueError, match="one actor per aircraft"):
        evaluate(policy, config={"n_aircraft": 3}, n_runs=1)
    with pytest.raises(ValueError, match="one actor per aircraft.*cannot fly 3"):
        load_policy(path, config=env.config)


def test_what_cannot_be_adapted_is_a_one_line_error_saying_what_to_pass(tmp_path):
    policy = torchrl_maf.load_pretrained_policy(SHARED)
    with pytest.raises(ValueError, match=r"72 values \(n_probes=12, n_obs_storms=3") as err:
        evaluate(policy, config={"n_obs_storms": 2}, n_runs=1)
    assert "\n" not in str(err.value) and f"{SHARED}.pt" in str(err.value)
    with pytest.raises(ValueError, match=r"it needs n_obs_aircraft=3 \(the config has 4\)"):
        torchrl_maf.load_pretrained_policy(SHARED, config=AirspaceConfig(n_obs_aircraft=4))
    with pytest.raises(ValueError, match=r"MAF-Net.*max_turn_deg=30.0 \(the config has 45"):
        torchrl_maf.load_pretrained_policy(SHARED, config=AirspaceConfig(max_turn_deg=45.0))
    # the rule-based filters are exact for any mask layout: rebuilt for the config's
    cfg, actor, kwargs = _tiny_policy_state(4, True)
    path = export_policy(
        tmp_path / "projection.pt",
        actor=actor,
        actor_kwargs=kwargs,
        filter_name="projection",
        filt=make_filter("projection", config=cfg),
        env_config=cfg.to_dict(),
    )
    assert load_policy(path)[-1].config_layout == {"n_bins": 12, "max_turn_deg": 30.0}
    p = load_policy(path, config=AirspaceConfig(n_aircraft=6, max_turn_deg=45.0))
    assert p[-1].config_layout == {"n_bins": 12, "max_turn_deg": 45.0}
