"""The training recipe end to end (tiny sizes), checkpoints and resume, policy files, figures."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import TINY_TRAIN
from hydra import compose, initialize_config_dir
from torchrl_maf_recipes.train import CONF, main, run

from torchrl_maf.policies import list_pretrained, load_policy
from torchrl_maf.training import check_train_config as check_config
from torchrl_maf.training import (
    load_checkpoint,
    read_progress,
    rollout_rates,
    save_checkpoint,
)

TINY = TINY_TRAIN


def _cfg(*overrides):
    with initialize_config_dir(config_dir=CONF, version_base=None):
        return compose("train", overrides=[*TINY, *overrides])


@pytest.fixture(scope="module")
def maf_ckpt(tmp_path_factory):
    """An (untrained) MAF-Net checkpoint, so the maf algorithms run without the shipped one."""
    from torchrl_maf.filters import MAFNet
    from torchrl_maf.filters import save_checkpoint as save_maf

    path = tmp_path_factory.mktemp("maf") / "maf.pt"
    save_maf(MAFNet(), path)
    return str(path)


#: every shipped algorithm yaml, and the ablation as a filter choice of iddpg_maf
ALGORITHMS = ["ddpg", "iddpg", "iddpg_lag", "iddpg_maf", "iddpg_maf filter=maf_h1"]


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_every_algorithm_trains_end_to_end(algorithm, maf_ckpt, tmp_path):
    name, *choice = algorithm.split()
    extra = [*choice, f"filter.path={maf_ckpt}"] if "maf" in algorithm else []
    res = run(_cfg(f"algorithm={name}", *extra), run_dir=tmp_path)
    assert res["counters"]["iteration"] == 2 and res["counters"]["updates"] > 0
    rows = read_progress(tmp_path)
    assert len(rows) == 2 and all(math.isfinite(r["loss_value"]) for r in rows[1:])
    has_cost = name not in ("ddpg", "iddpg")
    assert ("loss_cost_value" in rows[-1]) == has_cost
    ev = res["eval"]
    assert 0.0 <= ev["reached"] + ev["aircraft_los"] + ev["storm_los"] <= 1.0
    policy = load_policy(tmp_path / "policy.pt")
    assert policy.filter_name == _cfg(f"algorithm={name}", *choice).filter.name
    assert policy.filter_name == {"iddpg_maf": "maf", "iddpg_maf filter=maf_h1": "maf_h1"}.get(
        algorithm, "identity"
    )
    assert (tmp_path / "checkpoint.pt").is_file()


def test_filter_is_a_config_choice(tmp_path):
    res = run(_cfg("algorithm=iddpg", "filter=projection"), run_dir=tmp_path)
    assert load_policy(tmp_path / "policy.pt").filter_name == "projection"
    assert res["counters"]["updates"] > 0


def test_resumed_run_is_bit_identical_to_the_uninterrupted_run(tmp_path):
    common = ["algorithm=iddpg_lag", "schedule.iterations=3", "checkpoint.save_buffer=true"]
    straight = run(_cfg(*common), run_dir=tmp_path / "straight")
    run(_cfg(*common, "stop_after=2"), run_dir=tmp_path / "first")
    ck = load_checkpoint(tmp_path / "first")  # the checkpoint at iteration 2
    # resume continues in the checkpoint's own folder (run_dir left unset)
    resumed = run(_cfg(*common, f"resume={tmp_path / 'first' / 'checkpoint.pt'}"))
    assert resumed["run_dir"] == str(tmp_path / "first")
    assert resumed["counters"]["iteration"] == 3
    assert len(resumed["losses"]) == len(straight["losses"]) > 0
    for a, b in zip(resumed["losses"], straight["losses"], strict=True):
        for k in ("loss_actor", "loss_value", "loss_cost_value", "lagrangian"):
            assert a[k] == b[k], k
    end_a, end_b = load_checkpoint(tmp_path / "first"), load_checkpoint(tmp_path / "straight")
    assert all(torch.equal(end_a["loss"][k], end_b["loss"][k]) for k in end_b["loss"])
    assert [r["iteration"] for r in read_progress(tmp_path / "first")] == [1, 2, 3]
    assert {"loss", "opt_actor", "opt_critic", "noise", "counters", "rng", "buffer"} <= set(ck)
    assert ck["format"] == "torchrl-maf-train-checkpoint" and ck["format_version"] == 1
    assert ck["counters"]["iteration"] == 2
    assert any(k.startswith("target_value_network_params") for k in ck["loss"])
    assert "lagrange.lambda_" in ck["loss"]


def test_checkpoint_write_is_atomic(tmp_path):
    path = tmp_path / "ck.pt"
    save_checkpoint(path, {"a": torch.ones(2)})

    class Unpicklable:
        def __reduce__(self):
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        save_checkpoint(path, {"a": Unpicklable()})
    assert torch.equal(torch.load(path, weights_only=True)["a"], torch.ones(2))  # old intact
    assert [p.name for p in tmp_path.iterdir()] == ["ck.pt"]  # no temporary left behind
    with pytest.raises(ValueError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")


@pytest.mark.parametrize(
    "override, match",
    [
        ("schedule.n_envs=0", "schedule.n_envs"),
        ("schedule.lr_actor=-1", "schedule.lr_actor"),
        ("filter.name=bogus", "filter='bogus'"),
        ("+filter.margin=3", "has no option"),
        ("algorithm.family=nope", "algorithm.family"),
        ("algorithm.lagrange.type=magic", "lagrange.type"),
        ("cost_limit=2", "cost_limit"),
        ("logger.backend=tensorboard", "logger.backend"),
        ("train_escape=maybe", "train_escape"),
    ],
)
def test_bad_config_values_fail_up_front(override, match):
    with pytest.raises(ValueError, match=match):
        check_config(_cfg("algorithm=iddpg_lag", override))


def test_train_escape_off_while_learning_on_for_evaluation(maf_ckpt, tmp_path, monkeypatch):
    """train_escape=false: collection and the updates (ExplorationType.RANDOM) fly the filter
    without its escape turn, the evaluations (deterministic) with it."""
    from torchrl.envs.utils import ExplorationType, exploration_type

    from torchrl_maf.filters.base import FilterCore

    calls, real = [], FilterCore.forward

    def forward(self, action, mask, observation):
        escaped = self.escape and (
            self.explore_escape or exploration_type() != ExplorationType.RANDOM
        )
        calls.append((exploration_type(), escaped))
        return real(self, action, mask, observation)

    monkeypatch.setattr(FilterCore, "forward", forward)
    res = run(
        _cfg("algorithm=iddpg_maf", f"filter.path={maf_ckpt}", "train_escape=false",
             "eval.every=1", "schedule.iterations=3"),
        run_dir=tmp_path,
    )  # fmt: skip
    assert res["counters"]["iteration"] == 3 and res["counters"]["updates"] > 0
    learning = [e for t, e in calls if t == ExplorationType.RANDOM]
    evaluating = [e for t, e in calls if t == ExplorationType.DETERMINISTIC]
    assert learning and not any(learning)  # collection and updates without the escape turn
    assert evaluating and all(evaluating)  # periodic and final evaluations with it
    calls.clear()
    run(
        _cfg("algorithm=iddpg_maf", f"filter.path={maf_ckpt}", "train_escape=true"),
        run_dir=tmp_path / "on",
    )
    assert all(e for _, e in calls)  # train_escape=true: the escape turn everywhere


def test_cli_reports_bad_overrides_without_training(capsys, tmp_path):
    assert main([*TINY, "schedule.n_envs=0", f"run_dir={tmp_path}"]) == 2
    assert "schedule.n_envs=0" in capsys.readouterr().err
    assert main([*TINY, "env.n_aircraft=0", f"run_dir={tmp_path}"]) == 2
    assert "n_aircraft" in capsys.readouterr().err
    assert main([*TINY, "algorithm=nope", f"run_dir={tmp_path}"]) != 0  # hydra's own error
    assert not (tmp_path / "progress.csv").exists()


def test_cli_train_and_plot_curves(tmp_path, capsys):
    from torchrl_maf.plotting import main as plot_main

    assert main([*TINY, "algorithm=iddpg", "figures=true", f"run_dir={tmp_path}"]) == 0
    out = capsys.readouterr().out
    assert "goal reach" in out and (tmp_path / "learning_curves.png").is_file()
    assert plot_main([str(tmp_path), "--out", str(tmp_path / "c.png")]) == 0
    assert (tmp_path / "c.png").stat().st_size > 1000
    assert plot_main([str(tmp_path / "nowhere")]) == 2


def test_policy_file_round_trip_matches_actions(tmp_path):
    from torchrl_maf.envs import StormAirspaceEnv

    run(_cfg("algorithm=iddpg"), run_dir=tmp_path)
    policy = load_policy(tmp_path / "policy.pt")
    again = load_policy(tmp_path / "policy.pt")
    env = StormAirspaceEnv(num_envs=2, n_aircraft=4, seed=3)
    td = env.reset()
    a = policy(td.clone())["agents", "action"]
    b = again(td.clone())["agents", "action"]
    assert torch.equal(a, b) and a.abs().max() <= 1
    with pytest.raises(ValueError, match="does not exist"):
        load_policy(tmp_path / "missing.pt")


def test_unknown_pretrained_name():
    import torchrl_maf

    with pytest.raises(ValueError, match="unknown pretrained policy"):
        torchrl_maf.load_pretrained_policy("no-such-policy")


@pytest.mark.parametrize("name", list_pretrained())
def test_shipped_policies_load_and_fly(name):
    import torchrl_maf
    from torchrl_maf.envs import StormAirspaceEnv

    policy = torchrl_maf.load_pretrained_policy(name)
    env = StormAirspaceEnv(policy.env_config, num_envs=4, seed=7)
    rates = rollout_rates(policy, env)
    assert 0.0 <= rates["reached"] <= 1.0
    assert set(policy.info) >= {"algorithm", "eval", "frames", "wall_s"}


@pytest.mark.slow
def test_shipped_iddpg_maf_meets_the_paper_targets():
    """The targets on 300 held-out paper-n8 runs (seed 2026: neither training's seed 0
    nor its periodic evaluation's 1000): reach >= 95 %, aircraft LOS <= 1 %, storm LOS <= 2 %,
    and learning adds to the filter: at least 3 points more reach than straight flight behind
    the same filter, with no more LOS of either kind."""
    from storm_airspace import preset_config
    from tensordict.nn import TensorDictSequential

    import torchrl_maf
    from torchrl_maf.evaluation import evaluate
    from torchrl_maf.filters import make_filter
    from torchrl_maf.planners import StraightLinePolicy

    cfg = preset_config("paper-n8")
    policy = torchrl_maf.load_pretrained_policy("iddpg_maf", config=cfg)
    res = evaluate(policy, config=cfg, n_runs=300, seed=2026)
    base = evaluate(
        TensorDictSequential(StraightLinePolicy(config=cfg), make_filter("maf", config=cfg)),
        config=cfg,
        n_runs=300,
        seed=2026,
    )
    assert res.rate("reached") >= 0.95
    assert res.rate("aircraft_los") <= 0.01
    assert res.rate("storm_los") <= 0.02
    assert res.rate("reached") >= base.rate("reached") + 0.03
    assert res.counts["aircraft_los"] <= base.counts["aircraft_los"]
    assert res.counts["storm_los"] <= base.counts["storm_los"]


@pytest.mark.slow
def test_iddpg_learns_on_paper_n8(tmp_path):
    """The default CPU schedule of IDDPG beats flying straight on paper-n8 (about 5 min alone)."""
    from torchrl_maf.evaluation import evaluate, resolve_method

    res = run(
        _cfg(
            "algorithm=iddpg",
            "schedule=cpu",
            "schedule.iterations=200",
            "env.preset=paper-n8",
            "network.num_cells=128",
            "eval.final_runs=100",
        ),
        run_dir=tmp_path,
    )
    straight = evaluate(
        resolve_method("straight"), preset="paper-n8", n_runs=100, seed=1000, record_runs=()
    )
    assert res["eval"]["reached"] > straight.rates["reached"]["rate"] + 0.05


def test_plot_curves_overlays_runs(tmp_path):
    from torchrl_maf.plotting import plot_curves
    from torchrl_maf.training import RunLogger

    for name in ("a", "b"):
        log = RunLogger(tmp_path / name, backend="none")
        for i in range(4):
            row = {"episodes": 10 * i, "episode_reward": -i, "los": 0.05}
            if i == 3:
                row["eval_los"] = 0.02  # evaluation columns appear later: the CSV widens
            log.log(row, step=i)
    assert read_progress(tmp_path / "a")[-1]["eval_los"] == 0.02
    assert math.isnan(read_progress(tmp_path / "a")[0]["eval_los"])
    out = plot_curves([tmp_path / "a", tmp_path / "b"], out=tmp_path / "both.png")
    assert out.stat().st_size > 1000
    with pytest.raises(ValueError, match="out=PATH"):
        plot_curves([tmp_path / "a", tmp_path / "b"])


def test_leaving_the_airspace_is_penalised_in_the_learning_reward_only():
    from tensordict import TensorDict

    from torchrl_maf.training import LEARNING_REWARD, LeavePenalty

    flag = torch.tensor([[[False], [True], [False]]])
    td = TensorDict(
        {
            ("agents", "done"): flag,
            "next": TensorDict(
                {
                    ("agents", "outcome"): torch.tensor([[[4], [4], [1]]]),
                    ("agents", "reward"): torch.ones(1, 3, 1),
                },
                [1],
            ),
        },
        [1],
    )
    LeavePenalty(penalty=10.0)(td)
    # only the aircraft that left in this step; one that left earlier or reached is untouched
    assert td.get(("next", *LEARNING_REWARD)).flatten().tolist() == [-9.0, 1.0, 1.0]
    assert td["next", "agents", "reward"].flatten().tolist() == [1.0, 1.0, 1.0]  # Eq. 12 kept
    with pytest.raises(ValueError, match="leave_penalty"):
        check_config(_cfg("leave_penalty=-1"))


def test_pruned_timeout_penalty_is_an_unknown_key(capsys, tmp_path):
    """timeout_penalty gave nothing when measured (docs/results/training.md) and was removed."""
    assert main([*TINY, "timeout_penalty=1", f"run_dir={tmp_path}"]) == 2
    assert "timeout_penalty" in capsys.readouterr().err


def test_keep_best_exports_the_policy_of_the_best_periodic_evaluation(tmp_path):
    res = run(
        _cfg("algorithm=iddpg", "checkpoint.keep_best=true", "eval.every=1",
             "schedule.iterations=4"),
        run_dir=tmp_path,
    )  # fmt: skip
    rows = read_progress(tmp_path)[:-1]  # periodic evaluations run before the last iteration
    scores = [r["eval_reached"] - r["eval_los"] for r in rows]
    best = load_policy(tmp_path / "policy_best.pt")
    assert best.info["eval"]["iteration"] == 1 + scores.index(max(scores))  # the first best
    ck = load_checkpoint(tmp_path)
    assert ck["best"]["score"] == pytest.approx(max(scores))
    assert res["counters"]["iteration"] == 4
    assert not (tmp_path / "off").exists()
    run(_cfg("algorithm=iddpg", "eval.every=1", "schedule.iterations=2"), run_dir=tmp_path / "off")
    assert not (tmp_path / "off" / "policy_best.pt").exists()  # off by default


def test_cost_measure_deterministic_feeds_the_multiplier_the_deterministic_los(tmp_path):
    common = ["algorithm=iddpg_lag", "schedule.iterations=3"]
    run(_cfg(*common, "cost_measure=deterministic"), run_dir=tmp_path / "det")
    run(_cfg(*common), run_dir=tmp_path / "batch")
    det, batch = read_progress(tmp_path / "det"), read_progress(tmp_path / "batch")
    assert [r["cost_measured"] for r in batch] == [r["los"] for r in batch]  # the default
    assert det[0]["los"] == batch[0]["los"]  # same first batch, another J_c
    assert [r["cost_measured"] for r in det] != [r["los"] for r in det]
    with pytest.raises(ValueError, match="cost_measure='eval'"):
        check_config(_cfg("cost_measure=eval"))
