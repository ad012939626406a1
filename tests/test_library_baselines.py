"""The library-baseline recipes (``train-maddpg``, ``train-mappo``) share the main recipe's
plumbing: a run folder with ``progress.csv`` (``plot-curves`` draws it), ``eval.json`` and a
``policy.pt`` that ``torchrl-maf evaluate --methods policy:PATH`` scores again, and
``policy:iddpg_torchrl`` (the newest run of ``runs/iddpg_torchrl/``) too; the shipped names
(``policy:mappo``, ``policy:maddpg_maf``, ...) are the trained baselines."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl_maf_recipes import maddpg, mappo

from torchrl_maf.cli import main as cli
from torchrl_maf.evaluation import EvaluationResult, resolve_method
from torchrl_maf.evaluation.labels import method_key, method_label
from torchrl_maf.evaluation.methods import policy_file
from torchrl_maf.modules import make_actor
from torchrl_maf.policies import POLICY_DIR, load_policy
from torchrl_maf.training import load_checkpoint, read_progress

TINY = ["schedule.iterations=2", "schedule.n_envs=2", "env.preset=paper-n4", "eval.runs=3"]
TINY += ["progress_bar=false", "figures=false"]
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


@pytest.fixture(scope="module")
def maddpg_run(tmp_path_factory):
    """One train-maddpg run (local critics: a name no shipped policy has) in its default
    folder, trained from a fresh working directory."""
    cwd = tmp_path_factory.mktemp("cwd")
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(cwd)
        assert cli(["train-maddpg", *TINY, *MADDPG, "critic=local"]) == 0
    (run_dir,) = (cwd / "runs" / "iddpg_torchrl").iterdir()
    assert re.fullmatch(r"\d{8}-\d{6}(-\d+)?", run_dir.name), run_dir
    return cwd, run_dir


def _evaluate(method, out):
    argv = ["evaluate", "--methods", method, "--presets", "paper-n4", "--runs", "3"]
    assert cli([*argv, "--seed", "1000", "--out", str(out)]) == 0
    (path,) = out.glob("*.json")
    return json.loads(path.read_text())


def test_policy_name_and_run_folder_evaluate_the_run(maddpg_run, monkeypatch, tmp_path):
    cwd, run_dir = maddpg_run
    monkeypatch.chdir(cwd)
    res = EvaluationResult.load(run_dir / "eval.json")
    assert policy_file("iddpg_torchrl") == run_dir.relative_to(cwd) / "policy.pt"

    # policy:iddpg_torchrl: the run's counts, under the name its eval.json has
    again = _evaluate("policy:iddpg_torchrl", tmp_path / "name")
    assert again["method"] == res.method == "policy:iddpg_torchrl"
    assert again["counts"] == res.counts and sum(res.counts.values()) == 12

    # policy:<run folder>: the same, labelled with the algorithm and the run's stamp
    folder = f"policy:runs/iddpg_torchrl/{run_dir.name}"
    again = _evaluate(folder, tmp_path / "folder")
    assert again["method"] == folder and again["counts"] == res.counts
    assert method_key(folder) == method_key(f"{folder}/policy.pt") == "iddpg_torchrl"
    assert method_label(folder) == f"DDPG, local critics (TorchRL), run {run_dir.name}"

    # a shipped baseline's name is the trained baseline, not this run
    for name in ("maddpg", "maddpg_maf", "mappo", "mappo_maf", "ippo", "ippo_maf"):
        assert policy_file(name) == POLICY_DIR / f"{name}.pt"
        info = load_policy(POLICY_DIR / f"{name}.pt").info
        assert info["frames"] == 480_000 and info["iterations"] == info["schedule_iterations"]
        assert (info["method"].endswith("+maf")) == name.endswith("_maf")


def test_the_newest_run_is_taken_and_a_shipped_name_wins(maddpg_run, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    policy = maddpg_run[1] / "policy.pt"
    for alg, stamp in [
        ("iddpg_torchrl", "20260101-120000"),
        ("iddpg_torchrl", "20260101-120000-2"),
        ("iddpg_torchrl", "20260101-120000-10"),  # the 10th run of that second: newer than -2
        ("iddpg_torchrl", "20250101-000000"),
        ("iddpg", "20260101-120000"),
    ]:
        (tmp_path / "runs" / alg / stamp).mkdir(parents=True)
        shutil.copy(policy, tmp_path / "runs" / alg / stamp / "policy.pt")
    runs = tmp_path / "runs" / "iddpg_torchrl"
    (runs / "20270101-000000").mkdir()  # not finished: no policy.pt
    (runs / "zz-latest").mkdir()  # not a run folder's name
    shutil.copy(policy, runs / "zz-latest" / "policy.pt")
    newest = "runs/iddpg_torchrl/20260101-120000-10/policy.pt"
    assert policy_file("iddpg_torchrl").as_posix() == newest

    # a shipped name loads the shipped file; the run of that name is picked by its folder
    assert resolve_method("policy:iddpg").policy_path == POLICY_DIR / "iddpg.pt"
    run = resolve_method("policy:runs/iddpg/20260101-120000")
    assert run.policy_path.as_posix() == "runs/iddpg/20260101-120000/policy.pt"
    assert load_policy(run.policy_path).info["algorithm"] == "iddpg_torchrl"


def test_an_unknown_policy_is_one_line_naming_what_was_searched(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs" / "nosuch" / "20260101-120000").mkdir(parents=True)  # no policy.pt
    argv = ["evaluate", "--presets", "paper-n4", "--runs", "1", "--out", str(tmp_path / "o")]
    assert cli([*argv, "--methods", "policy:nosuch"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "policy:nosuch" in err and "iddpg_maf" in err and "ddpg," in err  # shipped names
    assert f"runs/nosuch/<YYYYmmdd-HHMMSS>[-N]/policy.pt under {Path.cwd()}" in err
    assert "newest" in err
    for method, words in [
        ("policy:runs/nosuch/20260101-120000", "holds no policy.pt"),
        ("policy:runs/nosuch/20990101-000000", "no such file or folder"),
        ("policy:gone.pt", "no such file or folder"),
    ]:
        assert cli([*argv, "--methods", method]) == 2
        err = capsys.readouterr().err.strip()
        assert words in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "o").exists()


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
        (maddpg, ["schedule.iterations=0"], "schedule.iterations=0"),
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


# ---- resume: stop_after=1 of 2 iterations, then resume=RUN_DIR
TIMING = {"wall_s", "fps", "ups"}  # seconds: never equal between two runs
NAME = {"train-mappo": "mappo", "train-maddpg": "maddpg"}


def _stop_and_resume(tmp_path, command, argv):
    """The same tiny run twice: straight through, and stopped after 1 of 2 then resumed."""
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    argv = [*TINY, "logger.backend=csv", "network.num_cells=16", *argv]
    assert cli([command, *argv, f"run_dir={straight}"]) == 0
    assert cli([command, *argv, "stop_after=1", f"run_dir={resumed}"]) == 0
    assert (
        load_checkpoint(resumed, recipe=command, keys=_keys(command))["counters"]["iteration"] == 1
    )
    assert [r["iteration"] for r in read_progress(resumed)] == [1.0]
    assert cli([command, f"resume={resumed}"]) == 0  # nothing else: the stored config
    return straight, resumed


def _keys(command):
    return mappo.KEYS if command == "train-mappo" else maddpg.KEYS


def _values(row):
    return {k: v for k, v in row.items() if k not in TIMING}


@pytest.mark.parametrize(
    "command, argv",
    [
        ("train-mappo", [*PPO, "ppo.reset_each_batch=true"]),
        ("train-maddpg", [*MADDPG, "ddpg.reset_each_batch=true", "checkpoint.save_buffer=true"]),
    ],
)
def test_a_resumed_baseline_repeats_the_uninterrupted_run_bit_for_bit(tmp_path, command, argv):
    """Every batch from fresh scenarios (reset_each_batch) and, for MADDPG, the replay buffer
    saved: the state between two iterations is complete, so the resumed run logs the same
    rows and ends with the same networks and optimiser states as the run never stopped."""
    straight, resumed = _stop_and_resume(tmp_path, command, argv)
    rows_a, rows_b = read_progress(straight), read_progress(resumed)
    assert [r["iteration"] for r in rows_b] == [1.0, 2.0]  # each iteration once
    for ra, rb in zip(rows_a, rows_b, strict=True):
        assert _values(ra) == pytest.approx(_values(rb), nan_ok=True, rel=0, abs=0)
    keys = _keys(command)
    a, b = (load_checkpoint(d, recipe=command, keys=keys) for d in (straight, resumed))
    assert {k: a["counters"][k] for k in a["counters"] if k != "wall_s"} == {
        k: b["counters"][k] for k in b["counters"] if k != "wall_s"
    }
    for k, v in a["loss"].items():
        assert torch.equal(v, b["loss"][k]), k
    opts = ["optim"] if command == "train-mappo" else ["opt_actor", "opt_critic"]
    for part in opts:
        for i, st in a[part]["state"].items():
            for k, v in st.items():
                assert torch.equal(b[part]["state"][i][k], v), (part, i, k)
    scalars = resumed / "logs" / NAME[command] / "scalars" / "iteration.csv"
    assert [ln.split(",")[0] for ln in scalars.read_text().splitlines()] == ["1", "2"]
    assert load_policy(resumed / "policy.pt").info["iterations"] == 2
    assert not list(resumed.rglob("*.tmp"))


@pytest.mark.parametrize(
    "command, argv",
    [("train-mappo", PPO), ("train-maddpg", [*MADDPG, "checkpoint.save_buffer=true"])],
)
def test_a_resumed_baseline_continues_from_fresh_scenarios_by_default(tmp_path, command, argv):
    """By default (TorchRL's collector) scenarios carry over from one batch to the next; a
    checkpoint does not hold the scenarios in flight, so the resumed run flies fresh ones
    from the saved scenario stream: it continues the schedule (same iterations, frames and
    updates, networks and optimisers from the checkpoint, each row once), but its batches
    after the resume are other batches than the uninterrupted run's (docs/training.md)."""
    straight, resumed = _stop_and_resume(tmp_path, command, argv)
    rows_a, rows_b = read_progress(straight), read_progress(resumed)
    assert [r["iteration"] for r in rows_b] == [1.0, 2.0]
    assert _values(rows_a[0]) == pytest.approx(_values(rows_b[0]), nan_ok=True, rel=0, abs=0)
    for k in ("iteration", "frames", "updates"):
        assert rows_a[1][k] == rows_b[1][k], k
    assert rows_b[1]["episodes"] >= rows_b[0]["episodes"]  # counted on from the checkpoint
    ck = load_checkpoint(resumed, recipe=command, keys=_keys(command))
    assert ck["counters"]["iteration"] == 2 and ck["counters"]["frames"] == rows_b[1]["frames"]
    saved = (resumed / "config.yaml").read_text()  # the stored config, not the defaults
    assert "iterations: 2" in saved and "stop_after: null" in saved and "runs: 3" in saved
