"""The lean update step: the same numbers as TorchRL's own code paths.

AgentMLP's direct forward, the loss's bound network copies and ForeachSoftUpdate replace
parameter swaps and TensorDict walks; each test compares against the TorchRL path it
replaces, bit for bit.
"""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import MultiAgentMLP
from torchrl.objectives import SoftUpdate, ValueEstimators

from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.filters import make_filter
from torchrl_maf.modules import make_actor, make_critic
from torchrl_maf.modules.actor_critic import AgentMLP
from torchrl_maf.objectives import DDPGLagrangianLoss, ForeachSoftUpdate
from torchrl_maf.training import sample_batches

N = 3
COST_KEY = ("agents", "state_action_cost_value")


@pytest.fixture(scope="module")
def batch():
    torch.manual_seed(0)
    env = StormAirspaceEnv(num_envs=6, n_aircraft=N, seed=0)
    td = env.rollout(30, break_when_any_done=False).reshape(-1)
    return td[td["agents", "active"].squeeze(-1).any(-1)][:64], env


def _loss(env, seed=1):
    torch.manual_seed(seed)
    kw = dict(obs_dim=env.obs_dim, n_agents=N, num_cells=16)
    actor = make_actor(**kw)
    critic = make_critic(state_dim=env.state_dim, **kw)
    cost = make_critic(state_dim=env.state_dim, out_key=COST_KEY, **kw)
    policy = TensorDictSequential(actor, make_filter("maf", config=env.config))
    loss = DDPGLagrangianLoss(policy, critic, cost)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=0.95)
    return loss


@pytest.mark.parametrize("centralized", [False, True])
def test_agent_mlp_direct_forward_equals_multiagent_mlp(centralized):
    torch.manual_seed(0)
    mlp = AgentMLP(
        n_agent_inputs=5,
        n_agent_outputs=2,
        n_agents=4,
        centralized=centralized,
        share_params=True,
        num_cells=8,
        depth=2,
    )
    x = torch.randn(7, 4, 5)
    assert torch.equal(mlp(x), MultiAgentMLP.forward(mlp, x))
    assert (mlp._direct_layers() is None) == centralized  # centralised: TorchRL's forward
    with pytest.raises(ValueError, match="shape"):
        mlp(torch.randn(7, 3, 5))


def test_agent_mlp_reads_swapped_parameters():
    torch.manual_seed(0)
    mlp = AgentMLP(
        n_agent_inputs=5, n_agent_outputs=1, n_agents=2, centralized=False, share_params=True
    )
    x = torch.randn(3, 2, 5)
    other = TensorDict.from_module(mlp).apply(torch.randn_like)
    with other.to_module(mlp):
        swapped = mlp(x)
        reference = MultiAgentMLP.forward(mlp, x)
    assert torch.equal(swapped, reference) and not torch.equal(swapped, mlp(x))


def test_independent_parameters_use_torchrl_forward():
    mlp = AgentMLP(
        n_agent_inputs=5, n_agent_outputs=1, n_agents=2, centralized=False, share_params=False
    )
    assert mlp._direct_layers() is None
    assert mlp(torch.randn(3, 2, 5)).shape == (3, 2, 1)


def test_loss_equals_torchrl_parameter_swaps(batch):
    """Every term of the loss equals TorchRL's ``to_module`` evaluation, after steps."""
    data, env = batch
    loss = _loss(env)
    updater = ForeachSoftUpdate(loss, tau=0.1)
    params = [p for p in loss.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=1e-2)
    for _ in range(3):  # targets and online weights now differ
        out = loss(data)
        opt.zero_grad()
        (out["loss_actor"] + out["loss_value"] + out["loss_cost_value"]).backward()
        opt.step()
        updater.step()
    nxt = data["next"].copy()
    with torch.no_grad():
        with loss.target_actor_network_params.to_module(loss.actor_network):
            ref = loss.actor_network(nxt.copy())
        with loss.target_value_network_params.to_module(loss.value_network):
            q_ref = loss.value_network(ref)["agents", "state_action_value"]
        bound = loss._net("actor_network", "target")(nxt.copy())
        q = loss._net("value_network", "target")(bound)["agents", "state_action_value"]
    assert torch.equal(bound["agents", "action"], ref["agents", "action"])
    assert torch.equal(q, q_ref)
    # the frozen critics follow the online weights, and carry no gradient to them
    with loss.value_network_params.detach().to_module(loss.value_network):
        q_ref = loss.value_network(data.copy())["agents", "state_action_value"]
    frozen = loss._net("value_network", "frozen")
    assert torch.equal(frozen(data.copy())["agents", "state_action_value"], q_ref)
    opt.zero_grad()
    loss.loss_actor(data)["loss_actor"].backward()
    assert all(p.grad is None for p in loss.value_network_params.values(True, True))
    actor_grads = [p.grad for p in loss.actor_network_params.values(True, True) if p.requires_grad]
    assert all(g is not None for g in actor_grads) and any(bool(g.abs().sum()) for g in actor_grads)


def test_loss_rebinds_after_a_dtype_move(batch):
    data, env = batch
    loss = _loss(env)
    loss(data)  # bind the copies
    loss.double()
    out = loss(data.apply(lambda t: t.double() if t.is_floating_point() else t))
    assert out["loss_value"].dtype == torch.float64
    nets = loss.__dict__["_bound_nets"].values()
    assert all(p.dtype == torch.float64 for net in nets for p in net.parameters())


def test_foreach_soft_update_equals_torchrl_soft_update(batch):
    _, env = batch
    ours = _loss(env)
    theirs = copy.deepcopy(ours)
    up_ours, up_theirs = ForeachSoftUpdate(ours, tau=0.05), SoftUpdate(theirs, tau=0.05)
    for loss in (ours, theirs):  # the same sources, away from the targets
        torch.manual_seed(3)
        with torch.no_grad():
            for p in loss.parameters():
                if p.requires_grad:
                    p.add_(torch.randn_like(p))
    before = ours.target_value_network_params.clone()
    for _ in range(4):
        up_ours.step()
        up_theirs.step()
    for name in ("actor_network", "value_network", "cost_network"):
        a = getattr(ours, f"target_{name}_params")
        b = getattr(theirs, f"target_{name}_params")
        assert all(
            torch.equal(x, y)
            for x, y in zip(a.values(True, True), b.values(True, True), strict=True)
        )
    moved = ours.target_value_network_params
    assert not all(
        torch.equal(x, y)
        for x, y in zip(before.values(True, True), moved.values(True, True), strict=True)
    )


def test_chunked_replay_batches_equal_separate_samples():
    buf = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=8)
    buf.extend(TensorDict({"x": torch.arange(777), ("n", "y"): torch.randn(777, 3)}, [777]))
    torch.manual_seed(5)
    separate = [buf.sample() for _ in range(11)]
    torch.manual_seed(5)
    chunked = list(sample_batches(buf, 11, 8, chunk=4))
    assert len(chunked) == 11
    assert all((a == b).all() for a, b in zip(separate, chunked, strict=True))
    with pytest.raises(ValueError, match="batch_size=0"):
        list(sample_batches(buf, 2, 0))
