"""DDPGLagrangianLoss, the Lagrange multipliers and the actor/critic builders."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictSequential
from torchrl.objectives import SoftUpdate, ValueEstimators

from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.filters import IdentityFilter
from torchrl_maf.modules import make_actor, make_critic
from torchrl_maf.objectives import DDPGLagrangianLoss, LagrangeMultiplier, PIDLagrangeMultiplier

N_AGENTS = 4
COST_KEY = ("agents", "state_action_cost_value")


@pytest.fixture(scope="module")
def batch():
    """Real transitions of StormAirspaceEnv (random actions), flattened to [B]."""
    torch.manual_seed(0)
    env = StormAirspaceEnv(num_envs=8, n_aircraft=N_AGENTS, seed=0)
    td = env.rollout(40, break_when_any_done=False).reshape(-1)
    return td[td["agents", "active"].squeeze(-1).any(-1)]


def _loss(batch, *, filt=None, cost=True, lagrange=None, share=True, central=True):
    torch.manual_seed(1)
    obs_dim = batch["agents", "observation"].shape[-1]
    state_dim = batch["state"].shape[-1]
    kw = dict(obs_dim=obs_dim, n_agents=N_AGENTS, num_cells=32, share_params=share)
    actor = make_actor(**kw)
    critic = make_critic(state_dim=state_dim, centralised=central, **kw)
    cost_critic = (
        make_critic(state_dim=state_dim, centralised=central, out_key=COST_KEY, **kw)
        if cost
        else None
    )
    policy = TensorDictSequential(actor, filt if filt is not None else IdentityFilter())
    loss = DDPGLagrangianLoss(policy, critic, cost_critic, lagrange=lagrange)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=0.95)
    return loss, actor


def test_loss_outputs_and_keys(batch):
    loss, _ = _loss(batch)
    out = loss(batch[:64])
    for k in ("loss_actor", "loss_value", "loss_cost_value", "lagrangian"):
        assert out[k].shape == torch.Size([]) and torch.isfinite(out[k])
    assert ("next", "agents", "cost") in loss.in_keys
    assert ("agents", "active") in loss.in_keys


def test_plain_ddpg_has_no_cost_term(batch):
    loss, _ = _loss(batch, cost=False, share=False, central=False)
    out = loss(batch[:32])
    assert "loss_cost_value" not in out.keys()
    assert float(out["lagrangian"]) == 0.0


def test_critic_loss_decreases_on_fixed_batch(batch):
    loss, _ = _loss(batch)
    data = batch[:48]
    critic = list(loss.value_network_params.values(True, True))
    critic += list(loss.cost_network_params.values(True, True))
    opt = torch.optim.Adam(critic, lr=3e-3)
    first = None
    for _ in range(60):
        out = loss(data)
        total = out["loss_value"] + out["loss_cost_value"]
        first = float(total.detach()) if first is None else first
        opt.zero_grad()
        total.backward()
        opt.step()
    assert float(total) < 0.3 * first


def test_actor_loss_decreases_on_fixed_batch(batch):
    loss, _ = _loss(batch)
    data = batch[:48]
    params = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]
    opt = torch.optim.Adam(params, lr=1e-2)
    first = float(loss(data)["loss_actor"])
    for _ in range(20):
        out = loss(data)
        opt.zero_grad()
        out["loss_actor"].backward()
        opt.step()
    assert float(loss(data)["loss_actor"]) < first


def test_lambda_weights_the_cost_critic(batch):
    lag = LagrangeMultiplier(cost_limit=0.01, lr=1.0)
    loss, _ = _loss(batch, lagrange=lag)
    data = batch[:64]
    base = loss(data)
    lag.lambda_.fill_(3.0)
    out = loss(data)
    q_r = base["loss_actor"]  # = -mean Q_r at lambda 0
    expected = (q_r + 3.0 * out["actor_cost_value"]) / 4.0
    torch.testing.assert_close(out["loss_actor"], expected, rtol=1e-5, atol=1e-6)
    assert float(out["lagrangian"]) == 3.0


def test_lambda_is_not_trained_by_the_actor(batch):
    lag = LagrangeMultiplier(lr=1.0, init=2.0)
    loss, _ = _loss(batch, lagrange=lag)
    loss(batch[:32])["loss_actor"].backward()
    assert not lag.lambda_.requires_grad
    assert all("lagrang" not in n for n, _ in loss.named_parameters())
    assert "lagrange.lambda_" in loss.state_dict()


def test_inactive_aircraft_contribute_nothing(batch):
    loss, _ = _loss(batch)
    data = batch[:64].clone()
    # aircraft 0 inactive in the first and the next state of every transition
    data["agents", "active"][:, 0] = False
    data["next", "agents", "active"][:, 0] = False
    ref = loss(data)
    poked = data.clone()
    g = torch.Generator().manual_seed(3)
    for key in (
        ("agents", "observation"),
        ("agents", "action"),
        ("next", "agents", "observation"),
        ("next", "agents", "reward"),
        ("next", "agents", "cost"),
    ):
        t = poked.get(key).clone()
        t[:, 0] = torch.randn(t[:, 0].shape, generator=g) * 5
        poked.set(key, t)
    poked["next", "agents", "terminated"][:, 0] = ~poked["next", "agents", "terminated"][:, 0]
    out = loss(poked)
    for k in ("loss_actor", "loss_value", "loss_cost_value"):
        torch.testing.assert_close(out[k], ref[k])
    # and an inactive aircraft's reward has no gradient path at all
    reward = data["next", "agents", "reward"].clone().requires_grad_(True)
    data["next", "agents", "reward"] = reward
    loss(data)["loss_value"].backward()
    assert reward.grad is None or float(reward.grad[:, 0].abs().sum()) == 0.0


def test_all_inactive_batch_gives_zero_not_nan(batch):
    loss, _ = _loss(batch)
    data = batch[:8].clone()
    data["agents", "active"][:] = False
    out = loss(data)
    assert float(out["loss_value"]) == 0.0 and float(out["loss_actor"]) == 0.0


def _actor_grad(loss) -> float:
    total = 0.0
    for p in loss.actor_network_params.values(True, True):
        if p.grad is not None:
            total += float(p.grad.abs().sum())
    return total


def test_gradient_reaches_actor_through_mafnet_not_projection(batch):
    from torchrl_maf.filters import MAFNet, make_filter

    maf = MAFNet().freeze()  # untrained but frozen: the gradient path is what matters
    loss, _ = _loss(batch, filt=maf)
    loss(batch[:32])["loss_actor"].backward()
    assert _actor_grad(loss) > 0
    # the filter's own parameters stay frozen
    assert all(not p.requires_grad for p in maf.parameters())

    loss_p, _ = _loss(batch, filt=make_filter("projection"))
    out = loss_p(batch[:32])
    # the projection cuts the graph: the actor loss carries no gradient to the actor at all
    assert not out["loss_actor"].requires_grad
    (out["loss_actor"] + out["loss_value"]).backward()
    assert _actor_grad(loss_p) == 0.0


def test_optimiser_steps_update_the_collectors_actor(batch):
    loss, actor = _loss(batch)
    before = {k: v.clone() for k, v in actor.state_dict().items()}
    params = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]
    opt = torch.optim.SGD(params, lr=0.1)
    loss(batch[:32])["loss_actor"].backward()
    opt.step()
    changed = [not torch.equal(before[k], v) for k, v in actor.state_dict().items()]
    assert any(changed)


def test_soft_update_moves_targets(batch):
    loss, _ = _loss(batch)
    upd = SoftUpdate(loss, tau=0.5)
    with torch.no_grad():
        for p in loss.cost_network_params.values(True, True):
            p.add_(1.0)
    tgt = [t.clone() for t in loss.target_cost_network_params.values(True, True)]
    upd.step()
    new = list(loss.target_cost_network_params.values(True, True))
    assert all(not torch.equal(a, b) for a, b in zip(tgt, new, strict=True))


def test_set_keys_renames_reward(batch):
    loss, _ = _loss(batch)
    data = batch[:16].clone()
    data["next", "agents", "r2"] = data["next", "agents", "reward"] * 0 + 100.0
    loss.set_keys(reward=("agents", "r2"))
    assert ("next", "agents", "r2") in loss.in_keys
    out = loss(data)
    assert float(out["target_value"]) > 50.0


def test_bad_arguments(batch):
    with pytest.raises(ValueError, match="loss_function"):
        _loss_fn = DDPGLagrangianLoss(
            make_actor(obs_dim=3, n_agents=2),
            make_critic(obs_dim=3, n_agents=2, centralised=False),
            loss_function="huber",
        )
        del _loss_fn
    loss, _ = _loss(batch)
    with pytest.raises(ValueError, match="TD0"):
        loss.make_value_estimator(ValueEstimators.GAE, gamma=0.9)
    with pytest.raises(ValueError, match="gamma"):
        loss.make_value_estimator(ValueEstimators.TD0, gamma=1.5)
    with pytest.raises(ValueError, match="cost_network"):
        DDPGLagrangianLoss(
            make_actor(obs_dim=3, n_agents=2),
            make_critic(obs_dim=3, n_agents=2, centralised=False),
            lagrange=LagrangeMultiplier(),
        )
    with pytest.raises(ValueError, match="state_dim"):
        make_critic(obs_dim=3, n_agents=2, centralised=True)
    with pytest.raises(ValueError, match="n_agents"):
        make_actor(obs_dim=3, n_agents=0)


# ---------------------------------------------------------------- multipliers
@pytest.mark.parametrize(
    "make",
    [
        lambda: LagrangeMultiplier(cost_limit=0.01, lr=0.5),
        lambda: PIDLagrangeMultiplier(cost_limit=0.01, kp=0.5, ki=0.5, kd=0.5, delay=3),
    ],
    ids=["dual", "pid"],
)
def test_lambda_rises_above_limit_and_returns_to_zero_below(make):
    lag = make()
    values = [float(lag.update(0.2)) for _ in range(20)]
    assert values[-1] > 0.5 and values[-1] > values[0]
    assert all(b >= a - 1e-6 for a, b in zip(values[:-1], values[1:], strict=True))  # keeps rising
    below = [float(lag.update(0.0)) for _ in range(400)]
    assert below[-1] == 0.0
    assert min(below) >= 0.0


def test_multiplier_state_round_trips():
    pid = PIDLagrangeMultiplier(delay=2)
    for c in (0.3, 0.1, 0.2):
        pid.update(c)
    other = PIDLagrangeMultiplier(delay=2)
    other.load_state_dict(pid.state_dict())
    assert float(other.update(0.05)) == float(pid.update(0.05))


def test_multiplier_bad_values():
    with pytest.raises(ValueError, match="lr"):
        LagrangeMultiplier(lr=0.0)
    with pytest.raises(ValueError, match="cost_limit"):
        LagrangeMultiplier(cost_limit=-1)
    with pytest.raises(ValueError, match="delay"):
        PIDLagrangeMultiplier(delay=0)
    with pytest.raises(ValueError, match="ema_alpha"):
        PIDLagrangeMultiplier(ema_alpha=1.5)
    with pytest.raises(ValueError, match="measured cost"):
        LagrangeMultiplier().update(float("nan"))


def test_multiplier_state_from_before_the_rename_loads():
    """The buffer is lambda_ now; older checkpoints call it lagrangian."""
    from torchrl_maf.objectives import LagrangeMultiplier, PIDLagrangeMultiplier

    for cls in (LagrangeMultiplier, PIDLagrangeMultiplier):
        new = cls(cost_limit=0.01)
        old = {("lagrangian" if k == "lambda_" else k): v for k, v in new.state_dict().items()}
        old["lagrangian"] = torch.tensor(2.5)
        new.load_state_dict(old)
        assert float(new.value) == 2.5


def test_loss_terms_share_one_return_type_and_out_keys_name_them(batch):
    td = batch[:32]
    for cost in (False, True):
        loss, _ = _loss(batch, cost=cost)
        value, actor = loss.loss_value(td), loss.loss_actor(td)
        assert isinstance(value, dict) and isinstance(actor, dict)
        assert sorted(loss(td).keys()) == sorted(loss.out_keys)


def test_set_keys_reaches_the_value_estimators(batch):
    loss, _ = _loss(batch, cost=True)
    td = batch[:32].clone()
    td.set(("next", "agents", "my_reward"), td.get(("next", "agents", "reward")) + 1.0)
    before = float(loss(td)["target_value"])
    loss.set_keys(reward=("agents", "my_reward"))
    assert loss._value_estimator.tensor_keys.reward == ("agents", "my_reward")
    assert loss._cost_estimator.tensor_keys.reward == ("agents", "cost")  # its own reward
    assert ("next", "agents", "my_reward") in loss.in_keys
    after = float(loss(td)["target_value"])
    assert after == pytest.approx(before + 1.0, abs=1e-5)  # every target one reward higher
