"""The library-baseline recipes (``train-maddpg``, ``train-mappo``) share the main recipe's
plumbing: a run folder with ``progress.csv`` (``plot-curves`` draws it), ``eval.json`` and a
``policy.pt`` that ``torchrl-maf evaluate --methods policy:PATH`` scores again."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl_maf_recipes import maddpg, mappo

from torchrl_maf.cli import main as cli
from torchrl_maf.evaluation import EvaluationResult
from torchrl_maf.modules import make_actor
from torchrl_maf.policies import load_policy
from torchrl_maf.training import read_progress

TINY = ["iterations=2", "env.n_envs=2", "env.preset=paper-n4", "eval.runs=3"]
MADDPG = ["ddpg.frames_per_batch=200", "ddpg.updates_per_batch=2", "ddpg.batch_size=8"]
PPO = ["ppo.frames_per_batch=300", "ppo.minibatch_size=100", "ppo.epochs=1"]


@pytest.mark.parametrize(
    "command, overrides, name",
    [
        ("train-maddpg", MADDPG, "maddpg"),
        ("train-maddpg", [*MADDPG, "critic=local"], "iddpg_torchrl"),
        ("train-mappo", PPO, "mappo"),
        ("train-mappo", [*PPO, "variant=ippo"], "ippo"),
    ],
)
def test_trained_baseline_is_logged_exported_and_evaluated_again(
    tmp_path, command, overrides, name
):
    run_dir = tmp_path / "run"
    assert cli([command, *TINY, *overrides, f"run_dir={run_dir}"]) == 0

    # the main recipe's logger: progress.csv (one row per iteration), the CSV logger's logs/
    rows = read_progress(run_dir)
    assert [r["iteration"] for r in rows] == [1.0, 2.0]
    for key in ("frames", "episodes", "episode_reward", "reached", "los", "wall_s"):
        assert key in rows[0], key
    assert rows[-1]["frames"] > rows[0]["frames"] > 0
    assert any((run_dir / "logs").rglob("*.csv"))
    assert (run_dir / "config.yaml").is_file()
    assert cli(["plot-curves", str(run_dir)]) == 0
    assert (run_dir / "learning_curves.png").stat().st_size > 0

    # the final score, and the policy file the usual loader reads
    res = EvaluationResult.load(run_dir / "eval.json")
    assert res.method == f"policy:{name}" and res.n_runs == 3 and res.n_aircraft == 4
    policy = load_policy(run_dir / "policy.pt")
    assert policy.filter_name == "identity" and policy.info["algorithm"] == name
    assert policy.env_config["n_aircraft"] == 4

    # the evaluation CLI scores the exported file: same scenarios, same counts as eval.json
    out = tmp_path / "eval"
    argv = ["evaluate", "--methods", f"policy:{run_dir / 'policy.pt'}", "--presets", "paper-n4"]
    assert cli([*argv, "--runs", "3", "--seed", "1000", "--out", str(out)]) == 0
    (path,) = out.glob("*.json")
    again = json.loads(path.read_text())
    assert again["counts"] == res.counts and sum(res.counts.values()) == 12

    # a shared actor flies any aircraft count
    assert cli([*argv[:-1], "paper-n6", "--runs", "2", "--out", str(out / "n6")]) == 0


def test_a_run_folder_is_not_overwritten(tmp_path, capsys):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "progress.csv").write_text("iteration\n1\n")
    for recipe in (maddpg, mappo):
        assert recipe.main([*TINY, f"run_dir={run_dir}"]) == 2
        err = capsys.readouterr().err.strip()
        assert "already holds a run" in err and len(err.splitlines()) == 1
    assert sorted(p.name for p in run_dir.iterdir()) == ["progress.csv"]


@pytest.mark.parametrize(
    "recipe, argv, words",
    [
        (maddpg, ["critic=both"], "critic='both'"),
        (mappo, ["variant=mappo2"], "variant='mappo2'"),
        (mappo, ["logger.backend=tensorboard"], "logger.backend"),
        (maddpg, ["iterations=0"], "iterations=0"),
        (maddpg, ["+env.overrides.max_turn_dg=15"], "max_turn_dg"),
    ],
)
def test_bad_values_are_one_line_before_any_work(tmp_path, capsys, recipe, argv, words):
    run_dir = tmp_path / "run"
    assert recipe.main([*argv, f"run_dir={run_dir}"]) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and len(err.splitlines()) == 1, err
    assert not run_dir.exists()


def test_mappo_policy_flies_the_exported_actor_deterministically():
    """The exported make_actor is the PPO policy's deterministic action, tanh(loc)."""
    torch.manual_seed(0)
    actor = make_actor(obs_dim=7, n_agents=3, num_cells=16, depth=2)
    policy = mappo.make_policy(actor, Bounded(-1.0, 1.0, (3, 1)))
    td = TensorDict({("agents", "observation"): 3 * torch.randn(5, 3, 7)}, [5])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        mode = policy(td.clone())["agents", "action"]
    torch.testing.assert_close(mode, actor(td.clone())["agents", "action"])
    with set_exploration_type(ExplorationType.RANDOM):
        sample = policy(td.clone())
    assert sample["agents", "action"].abs().max() <= 1.0
    assert sample["agents", "action_log_prob"].shape[:2] == (5, 3)
    # one set of weights: training the policy trains the exported actor
    assert {id(p) for p in actor.parameters()} <= {id(p) for p in policy.parameters()}
