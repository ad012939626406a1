"""The TorchRL baselines are first-class: ``train-mappo`` / ``train-maddpg``
show train's progress bar, write learning_curves.png with a caption true to the algorithm, take
the same ``schedule.*`` keys, refuse bad keys in one line, end with train's table, and resume
like train (``resume=RUN_DIR``, ``stop_after``, ``checkpoint.every``, the same one-line
refusals)."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import pytest
import torch

from torchrl_maf import cli
from torchrl_maf.plotting import run_label, training_note
from torchrl_maf.training import TrainingState, load_checkpoint
from torchrl_maf.training.checkpoint import ALGORITHM_KEYS, claim_run_dir, save_checkpoint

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


# ---- resume like train (resume=RUN_DIR, stop_after, checkpoint.every): one-line refusals
KEYS = {"train-mappo": ("loss", "optim"), "train-maddpg": ALGORITHM_KEYS}
SIZES = {"train-mappo": PPO, "train-maddpg": MADDPG}
CHANGED = {"train-mappo": ("ppo.lr=0.01", "ppo.lr: 0.0003 -> 0.01")}
CHANGED["train-maddpg"] = ("critic=local", "critic: 'centralised' -> 'local'")


def _snapshot(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def stopped(tmp_path_factory):
    """A train-mappo and a train-maddpg run stopped after 1 of 2 iterations, to copy."""
    base = tmp_path_factory.mktemp("stopped")
    for command, sizes in SIZES.items():
        argv = [*TINY, *sizes, "progress_bar=false", "figures=false", "stop_after=1"]
        assert cli.main([command, *argv, f"run_dir={base / command}"]) == 0
    return base


@pytest.mark.parametrize("command", list(SIZES))
@pytest.mark.parametrize(
    "case", ["no checkpoint", "other recipe", "train", "other version", "changed", "run_dir"]
)
def test_a_bad_resume_is_one_line_and_touches_nothing(stopped, tmp_path, capsys, command, case):
    run = tmp_path / "run"
    shutil.copytree(stopped / command, run)
    ck = run / "checkpoint.pt"
    good = torch.load(ck, weights_only=True)
    argv, words = [f"resume={run}"], ""
    if case == "no checkpoint":  # a run folder (or any folder) without checkpoint.pt
        ck.unlink()
        words = (
            f"no such checkpoint file (expected a checkpoint.pt written by torchrl-maf {command}"
        )
    elif case == "other recipe":
        other = next(c for c in SIZES if c != command)
        shutil.copy(stopped / other / "checkpoint.pt", ck)
        words = f"is a checkpoint of torchrl-maf {other}, not of torchrl-maf {command}"
    elif case == "train":  # torchrl-maf train's checkpoints before the recipe entry
        save_checkpoint(ck, {k: v for k, v in good.items() if k != "recipe"})
        words = f"is a checkpoint of torchrl-maf train, not of torchrl-maf {command}"
    elif case == "other version":
        save_checkpoint(ck, {**good, "format_version": 99})
        words = "format_version 99"
    elif case == "changed":  # a key that may not change (only how it runs now may)
        override, words = CHANGED[command]
        argv += ["eval.runs=3", override]
    else:
        argv.append(f"run_dir={tmp_path / 'elsewhere'}")
        words = "continues in its own run folder"
    before = _snapshot(run)
    assert cli.main([command, *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"torchrl-maf {command}: ") and len(err.splitlines()) == 1, err
    assert words in err, err
    assert _snapshot(run) == before
    assert not (tmp_path / "elsewhere").exists()


def test_train_refuses_a_baselines_checkpoint_and_a_running_folder_is_held(stopped, capsys):
    run = stopped / "train-mappo"
    before = _snapshot(run)
    assert cli.main(["train", f"resume={run}"]) == 2
    err = capsys.readouterr().err.strip()
    assert "is a checkpoint of torchrl-maf train-mappo, not of torchrl-maf train" in err, err
    with claim_run_dir(run, resuming=True):  # as if another process were running it
        assert cli.main(["train-mappo", f"resume={run}"]) == 2
    err = capsys.readouterr().err.strip()
    assert "in use by another running torchrl-maf train-mappo" in err and "\n" not in err
    assert _snapshot(run) == before


@pytest.mark.parametrize("command", list(SIZES))
@pytest.mark.parametrize("every, at", [(1, [1, 2, 3, 4]), (3, [2, 3, 4]), (0, [2, 4])])
def test_checkpoints_every_n_iterations_and_at_the_stop(tmp_path, monkeypatch, command, every, at):
    """``checkpoint.every=N``: a checkpoint after every N-th iteration and one after the last
    iteration run now (before the final evaluation), atomically (no temporary file left)."""
    saved = []
    real = TrainingState.save

    def save(self, path, **kw):
        saved.append(int(self.counters["iteration"]))
        real(self, path, **kw)

    monkeypatch.setattr(TrainingState, "save", save)
    run = tmp_path / "run"
    argv = [*TINY, *SIZES[command], "progress_bar=false", "figures=false", "schedule.iterations=4"]
    assert cli.main([command, *argv, f"checkpoint.every={every}", "stop_after=2"]
                    + [f"run_dir={run}"]) == 0  # fmt: skip
    assert cli.main([command, f"resume={run}", "stop_after=5"]) == 0  # the schedule stays 4
    assert saved == at
    ck = load_checkpoint(run, recipe=command, keys=KEYS[command])
    assert ck["counters"]["iteration"] == 4 and ck["recipe"] == command
    assert ck["config"]["checkpoint"]["every"] == every and ck["config"]["stop_after"] == 5
    assert not list(run.rglob("*.tmp"))
