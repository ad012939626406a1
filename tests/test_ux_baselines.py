"""The TorchRL baselines are first-class (issue 20, item 5): ``train-mappo`` / ``train-maddpg``
show train's progress bar, write learning_curves.png with a caption true to the algorithm, take
the same ``schedule.*`` keys, refuse bad keys in one line and end with train's table."""

from __future__ import annotations

import pytest

from torchrl_maf import cli
from torchrl_maf.plotting import run_label, training_note

TINY = ["schedule.iterations=2", "schedule.n_envs=2", "env.preset=paper-n4", "eval.runs=2"]
TINY += ["logger.backend=none", "network.num_cells=16"]
MADDPG = ["ddpg.frames_per_batch=200", "ddpg.updates_per_batch=2", "ddpg.batch_size=8"]
PPO = ["ppo.frames_per_batch=300", "ppo.minibatch_size=100", "ppo.epochs=1"]


@pytest.mark.parametrize(
    "command, overrides, name, says, never",
    [
        ("train-mappo", PPO, "mappo", ["MAPPO", "ClipPPOLoss", "stochastic"], ["sigma"]),
        ("train-maddpg", MADDPG, "maddpg", ["DDPGLoss", "sigma annealed 1 -> 0.03"], ["PPO"]),
    ],
)
def test_baseline_has_bar_curves_caption_and_table(
    tmp_path, capsys, command, overrides, name, says, never
):
    run_dir = tmp_path / "run"
    assert cli.main([command, *TINY, *overrides, f"run_dir={run_dir}"]) == 0
    out, err = capsys.readouterr()
    assert f"{name}: 100%" in err and "2/2" in err  # tqdm's bar, like train's
    assert "it    1" not in out  # no plain per-iteration lines beside the bar
    assert (run_dir / "learning_curves.png").stat().st_size > 0
    note = training_note(run_dir)
    assert all(w in note for w in says) and not any(w in note for w in never), note
    assert "no filter" in note and run_label(run_dir) == name
    rows = [ln.split() for ln in out.splitlines() if ln.split()[:1] == [name]]
    assert [r[2] for r in rows] == ["aircraft-run", "episode"]
    assert f"torchrl-maf evaluate --methods policy:{run_dir}" in out


def test_without_the_bar_one_line_per_iteration(tmp_path, capsys):
    run_dir = tmp_path / "run"
    argv = [*TINY, *PPO, "progress_bar=false", "figures=false", f"run_dir={run_dir}"]
    assert cli.main(["train-mappo", *argv]) == 0
    out = capsys.readouterr().out
    assert sum(ln.startswith("it ") for ln in out.splitlines()) == 2
    assert not (run_dir / "learning_curves.png").exists()


@pytest.mark.parametrize("command", ["train-mappo", "train-maddpg"])
@pytest.mark.parametrize(
    "argv, words",
    [
        (["schedule.iterations=0"], "schedule.iterations=0"),
        (["schedule.n_envs=-1"], "schedule.n_envs=-1"),
        (["schedule.itrations=5"], "'schedule.itrations'"),  # a typo: the keys it has
        (["iterations=5"], "'schedule'"),  # the old key: one line naming where it went
        (["progress_bar=maybe"], "progress_bar"),
    ],
)
def test_schedule_keys_and_one_line_errors(tmp_path, capsys, command, argv, words):
    run_dir = tmp_path / "run"
    assert cli.main([command, *argv, f"run_dir={run_dir}"]) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and len(err.splitlines()) == 1, err
    assert "Could not override" not in err
    assert not run_dir.exists()
