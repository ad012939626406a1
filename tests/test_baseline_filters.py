"""The library baselines behind a filter: ``train-mappo`` (MAPPO, IPPO, the
Lagrangian PPO) and ``train-maddpg`` take ``filter=NAME`` like ``train``. The env flies the
filtered action; PPO keeps the sampled action and its log-probability for its ratio, DDPG's
critic judges the filtered action; the run folder, eval.json and policy.pt carry the filter."""

from __future__ import annotations

import json

import pytest
import torch
from storm_airspace import Outcome
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, TanhNormal
from torchrl.objectives import ClipPPOLoss, DDPGLoss, ValueEstimators
from torchrl_maf_recipes import mappo

from torchrl_maf.cli import main as cli
from torchrl_maf.envs import make_config
from torchrl_maf.evaluation import EvaluationResult
from torchrl_maf.evaluation.labels import method_label
from torchrl_maf.filters import ACTION_KEY, RAW_ACTION_KEY, make_filter
from torchrl_maf.objectives import LagrangeMultiplier, PPOLagrangianLoss
from torchrl_maf.policies import load_policy
from torchrl_maf.training import load_checkpoint, read_progress

TINY = ["schedule.iterations=2", "schedule.n_envs=2", "env.preset=paper-n4", "eval.runs=3"]
TINY += ["progress_bar=false", "figures=false", "logger.backend=none", "network.num_cells=16"]
MADDPG = ["ddpg.frames_per_batch=200", "ddpg.updates_per_batch=2", "ddpg.batch_size=8"]
PPO = ["ppo.frames_per_batch=300", "ppo.minibatch_size=100", "ppo.epochs=1"]
LOG_PROB = ("agents", "action_log_prob")


def _spy(monkeypatch, cls) -> list:
    """Record the first minibatch ``cls`` (a loss) sees, with the log-probability the actor
    gives its sampled action then (before any update: the policy that collected it)."""
    seen, real = [], cls.forward

    def forward(self, td):
        if not seen:
            logp = None
            if isinstance(self, ClipPPOLoss):
                with torch.no_grad(), self.actor_network_params.to_module(self.actor_network):
                    dist = self.actor_network.get_dist(td.clone())
                    logp, raw = dist.log_prob(td[RAW_ACTION_KEY]), dist.log_prob(td[ACTION_KEY])
                    logp = (logp, raw)
            seen.append((td.clone(), logp))
        return real(self, td)

    monkeypatch.setattr(cls, "forward", forward)
    return seen


@pytest.mark.parametrize(
    "command, argv, name, loss_cls",
    [
        ("train-mappo", [*PPO, "filter=maf"], "mappo+maf", ClipPPOLoss),
        (
            "train-mappo",
            [*PPO, "variant=ippo", "cost_critic=true", "filter=projection"],
            "ippo_lag+projection",
            ClipPPOLoss,  # PPOLagrangianLoss's forward calls ClipPPOLoss's
        ),
        ("train-maddpg", [*MADDPG, "filter=maf"], "maddpg+maf", DDPGLoss),
    ],
)
def test_a_baseline_trains_behind_the_filter_and_its_policy_flies_it(
    tmp_path, monkeypatch, command, argv, name, loss_cls
):
    seen = _spy(monkeypatch, loss_cls)
    monkeypatch.chdir(tmp_path)
    assert cli([command, *TINY, *argv]) == 0
    (run_dir,) = (tmp_path / "runs" / name).iterdir()  # runs/ALGORITHM+FILTER/<stamp>
    filt_name = name.rsplit("+", 1)[1]

    # the env received the filter's output of the action the policy produced (and noise)
    td, logp = seen[0]
    filt = make_filter(filt_name, config=make_config(preset="paper-n4"))
    filt.explore_escape = False  # train_escape=false, the default
    again = td.clone()
    again[ACTION_KEY] = td[RAW_ACTION_KEY]
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():  # as collected
        torch.testing.assert_close(filt(again)[ACTION_KEY], td[ACTION_KEY], rtol=0, atol=1e-6)
    if filt_name == "maf":
        assert (td[ACTION_KEY] != td[RAW_ACTION_KEY]).any()  # the filter acted
    if logp is not None:  # PPO: the stored log-prob is that of the sampled action
        of_sampled, of_filtered = logp
        torch.testing.assert_close(td[LOG_PROB], of_sampled, rtol=0, atol=1e-4)
        if filt_name == "maf":
            assert not torch.allclose(td[LOG_PROB], of_filtered, atol=1e-3)

    # the name everywhere: eval.json's method, the policy file, the report label
    res = EvaluationResult.load(run_dir / "eval.json")
    assert res.method == f"policy:{name}" and res.n_runs == 3
    policy = load_policy(run_dir / "policy.pt")
    assert policy.filter_name == filt_name and policy.info["method"] == name
    assert method_label(f"policy:runs/{name}/{run_dir.name}").endswith(f", run {run_dir.name}")
    assert "+" in method_label(f"policy:{name}")  # "MAPPO (TorchRL) + MAF-Net", ...
    rows = read_progress(run_dir)
    assert [r["iteration"] for r in rows] == [1.0, 2.0]
    if "_lag" in name:  # the Lagrangian PPO logs its multiplier and cost critic
        assert {"lagrangian", "loss_cost_critic", "cost_advantage"} <= set(rows[0])

    # evaluate flies the exported file behind its filter: eval.json's counts again
    out = tmp_path / "eval"
    argv = ["evaluate", "--methods", f"policy:{run_dir}", "--presets", "paper-n4"]
    assert cli([*argv, "--runs", "3", "--seed", "1000", "--out", str(out)]) == 0
    (path,) = out.glob("*.json")
    assert json.loads(path.read_text())["counts"] == res.counts


@pytest.mark.parametrize(
    "command, argv, loss_cls",
    [("train-mappo", PPO, ClipPPOLoss), ("train-maddpg", MADDPG, DDPGLoss)],
)
def test_a_baseline_learns_train_s_reward_with_the_leave_penalty(
    tmp_path, monkeypatch, command, argv, loss_cls
):
    """The library recipes learn from train's learning reward: Eq. 12 minus
    ``leave_penalty`` in the step an aircraft flew out of the box (fair comparison)."""
    seen, real = [], loss_cls.forward

    def forward(self, td):
        seen.append(td.clone())
        return real(self, td)

    monkeypatch.setattr(loss_cls, "forward", forward)
    run = tmp_path / "run"
    assert cli([command, *TINY, *argv, "leave_penalty=7", f"run_dir={run}"]) == 0
    left = 0
    for td in seen:
        nxt = td["next"]
        out = (nxt["agents", "outcome"] == Outcome.LEFT_AIRSPACE) & ~td["agents", "done"]
        expected = nxt["agents", "reward"] - 7.0 * out.float()
        torch.testing.assert_close(nxt["agents", "learning_reward"], expected)
        left += int(out.sum())
    assert left > 0  # an untrained policy flies some aircraft out: the penalty was applied


def test_a_filtered_lagrangian_run_resumes_with_its_filter(tmp_path):
    run = tmp_path / "run"
    argv = [*TINY, *PPO, "cost_critic=true", "filter=projection", "filter.margin_deg=4"]
    assert cli(["train-mappo", *argv, "stop_after=1", f"run_dir={run}"]) == 0
    ck = load_checkpoint(run, recipe="train-mappo", keys=mappo.KEYS)
    assert any(k.startswith("lagrange.") for k in ck["loss"])  # lambda is in the checkpoint
    assert cli(["train-mappo", f"resume={run}"]) == 0  # the stored config: its filter too
    assert [r["iteration"] for r in read_progress(run)] == [1.0, 2.0]
    policy = load_policy(run / "policy.pt")
    assert policy.filter_name == "projection" and policy.info["iterations"] == 2
    assert abs(policy.module[1].module.margin * policy.module[1].module.max_turn_deg - 4.0) < 1e-9


@pytest.mark.parametrize(
    "command, argv, words",
    [
        ("train-mappo", ["filter=nosuch"], "filter"),
        ("train-maddpg", ["+filter.margin=4", "filter=projection"], "filter.margin"),
        ("train-mappo", ["leave_penalty=-1"], "leave_penalty=-1"),
        ("train-maddpg", ["leave_penalty=x"], "leave_penalty='x'"),
        ("train-mappo", ["cost_critic=maybe"], "cost_critic='maybe'"),
        ("train-mappo", ["cost_limit=2"], "cost_limit=2"),
        ("train-mappo", ["lagrange.type=pi"], "lagrange.type"),
        ("train-maddpg", ["train_escape=1"], "train_escape=1"),
    ],
)
def test_bad_filter_and_cost_values_are_one_line(tmp_path, capsys, command, argv, words):
    run = tmp_path / "run"
    assert cli([command, *argv, f"run_dir={run}"]) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and len(err.splitlines()) == 1, err
    assert not run.exists()


def _ppo_parts():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 2), NormalParamExtractor())
    actor = ProbabilisticActor(
        TensorDictModule(net, in_keys=["obs"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        return_log_prob=True,
    )
    v_r = TensorDictModule(torch.nn.Linear(3, 1), ["obs"], ["state_value"])
    v_c = TensorDictModule(torch.nn.Linear(3, 1), ["obs"], ["state_cost_value"])
    flag = torch.zeros(8, 1, dtype=torch.bool)
    with torch.no_grad():
        td = actor(TensorDict({"obs": torch.randn(8, 3)}, [8]))
    td["next"] = TensorDict(
        {"obs": torch.randn(8, 3), "reward": torch.randn(8, 1), "done": flag,
         "terminated": flag, "cost": (torch.rand(8, 1) < 0.5).float()}, [8],
    )  # fmt: skip
    return actor, v_r, v_c, td


def test_the_lagrangian_ppo_is_clip_ppo_on_the_combined_advantage():
    """OmniSafe's PPOLag: the surrogate of (A_r - lambda A_c) / (1 + lambda), the reward
    critic's loss unchanged, the cost critic regressed on its GAE target; lambda by dual
    ascent on J_c, never by the gradient."""
    actor, v_r, v_c, td = _ppo_parts()
    loss = PPOLagrangianLoss(
        actor, v_r, v_c, lagrange=LagrangeMultiplier(cost_limit=0.01, lr=1.0),
        clip_epsilon=0.2, entropy_coeff=0.0, normalize_advantage=False,
    )  # fmt: skip
    loss.set_keys(cost="cost", cost_value="state_cost_value")
    loss.make_value_estimator(ValueEstimators.GAE, gamma=0.95, lmbda=0.9)
    loss.estimate(td)
    assert {"advantage", "value_target", "cost_advantage", "cost_value_target"} <= set(td.keys())
    assert float(loss.lagrange.update(0.51)) == pytest.approx(0.5)  # J_c above the limit
    out = loss(td)

    plain = ClipPPOLoss(actor, v_r, clip_epsilon=0.2, entropy_coeff=0.0,
                        normalize_advantage=False)  # fmt: skip
    mixed = td.clone()
    mixed["advantage"] = (td["advantage"] - 0.5 * td["cost_advantage"]) / 1.5
    ref = plain(mixed)
    torch.testing.assert_close(out["loss_objective"], ref["loss_objective"])
    torch.testing.assert_close(out["loss_critic"], ref["loss_critic"])
    v = v_c(td.select("obs"))["state_cost_value"]  # ClipPPOLoss's critic loss: smooth L1
    target = torch.nn.functional.smooth_l1_loss(v, td["cost_value_target"])
    torch.testing.assert_close(out["loss_cost_critic"], target)
    assert float(out["lagrangian"]) == pytest.approx(0.5)
    total = out["loss_objective"] + out["loss_critic"] + out["loss_cost_critic"]
    total.backward()
    assert all(p.grad is not None for p in v_c.parameters())  # loss.parameters() train V_c
    assert {id(p) for p in v_c.parameters()} <= {id(p) for p in loss.parameters()}
    assert "lagrange.lambda_" in loss.state_dict()  # checkpointed with the loss


def test_the_lagrangian_ppo_needs_its_cost_advantage():
    actor, v_r, v_c, td = _ppo_parts()
    loss = PPOLagrangianLoss(actor, v_r, v_c)
    loss.set_keys(cost="cost", cost_value="state_cost_value")
    loss.value_estimator(td)  # the reward's GAE only
    with pytest.raises(KeyError, match="loss.estimate"):
        loss(td)
    with pytest.raises(ValueError, match="GAE only"):
        loss.make_value_estimator(ValueEstimators.TD0)
