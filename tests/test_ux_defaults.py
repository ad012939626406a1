"""Defaults and output a researcher can trust: ``--version``, no schema among
the algorithm choices, a held-out default evaluation seed stated in ``--help``, a missing
logger backend refused before any run folder, and ``train``'s closing table and command."""

from __future__ import annotations

import shlex
import sys

import pytest
from conftest import TINY_TRAIN

from torchrl_maf import __version__, cli
from torchrl_maf.evaluation import cli as evaluate_cli
from torchrl_maf.evaluation.protocol import EvaluationResult


def test_version(capsys):
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"torchrl-maf {__version__}"
    assert cli.main(["--help"]) == 0
    assert "--version" in capsys.readouterr().out


def test_train_help_lists_no_schema_and_choosing_one_is_one_line(capsys):
    assert cli.main(["train", "--help"]) == 0
    groups = capsys.readouterr().out.split("== Config ==")[0]
    (line,) = [ln for ln in groups.splitlines() if ln.startswith("algorithm:")]
    options = line.removeprefix("algorithm: ").split(", ")
    assert {"ddpg", "iddpg", "iddpg_lag", "iddpg_maf"} <= set(options)
    assert "_schema" not in groups
    assert cli.main(["train", "algorithm=ddpg_schema"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "schema" in err and "'iddpg_maf'" in err
    assert cli.main(["train", "algorithm=nope"]) == 2  # hydra's own error: no schema either
    err = capsys.readouterr().err.strip()
    assert "iddpg_maf" in err and "_schema" not in err


def test_evaluate_defaults_to_a_held_out_seed_and_says_every_default():
    p = evaluate_cli._parser()
    seed = p.get_default("seed")
    assert seed == evaluate_cli.DEFAULT_SEED == 4242
    assert seed not in evaluate_cli.RESERVED_SEEDS and set(evaluate_cli.RESERVED_SEEDS) >= {
        0,
        1000,
        2026,
    }
    helps = {a.dest: " ".join(a.help.split()) for a in p._actions if a.dest != "help"}
    assert "default 4242" in helps["seed"] and "seed 0" in helps["seed"]
    assert "1000" in helps["seed"] and "2026" in helps["seed"]
    assert "default paper-n4,paper-n6,paper-n8" in helps["presets"]
    assert "default 100" in helps["runs"]
    assert "default straight,mvp,fmt" in helps["methods"]
    for dest, text in helps.items():  # every option states its default
        assert "default" in text, dest


def test_evaluate_flies_the_default_seed(tmp_path):
    argv = ["--methods", "straight", "--presets", "paper-n4", "--runs", "2"]
    assert evaluate_cli.main([*argv, "--out", str(tmp_path)]) == 0
    (path,) = tmp_path.glob("*.json")
    assert EvaluationResult.load(path).seed == 4242


def test_a_missing_logger_backend_is_one_line_before_any_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "wandb", None)  # `import wandb` now fails
    run_dir = tmp_path / "run"
    tiny = [o for o in TINY_TRAIN if not o.startswith("logger.backend=")]
    rc = cli.main(["train", *tiny, "logger.backend=wandb", f"run_dir={run_dir}"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert "wandb" in err and "not installed" in err and "Traceback" not in err
    assert not run_dir.exists()
    for recipe in ("train-mappo", "train-maddpg"):
        assert cli.main([recipe, "logger.backend=wandb", f"run_dir={run_dir}"]) == 2
        assert "not installed" in capsys.readouterr().err
    assert not run_dir.exists()


def test_train_ends_with_a_table_and_the_command_that_evaluates_it_again(
    tmp_path, monkeypatch, capsys
):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["train", *TINY_TRAIN, "algorithm=iddpg", "env.n_aircraft=3"]) == 0
    out = capsys.readouterr().out
    tail = out[out.index("final evaluation") :].splitlines()
    header = next(ln for ln in tail if "goal reach %" in ln).split()
    assert header[:3] == ["method", "sigma", "per"]
    assert ["aircraft", "LOS", "%", "storm", "LOS", "%"] == header[-6:]
    rows = [ln.split() for ln in tail if ln.split()[:1] == ["iddpg"]]
    assert [r[2] for r in rows] == ["aircraft-run", "episode"]
    assert all(r[1] == "0" and r[4].startswith("[") and len(r) == 12 for r in rows)
    table = tail[: next(i for i, ln in enumerate(tail) if "run folder" in ln)]
    assert max(len(ln) for ln in table) < 100  # no 270-character line
    (command,) = [ln.strip() for ln in tail if ln.strip().startswith("torchrl-maf evaluate")]
    args = shlex.split(command)
    assert args[2:4][0] == "--methods" and args[3].startswith("policy:runs/iddpg/")
    assert "--set" in args and "n_aircraft=3" in args
    # the command runs as printed (fewer runs) and flies the held-out default seed
    args[args.index("--runs") + 1] = "2"
    assert cli.main([*args[1:], "--out", "again"]) == 0
    (path,) = (tmp_path / "again").glob("*.json")
    res = EvaluationResult.load(path)
    assert res.seed == 4242 and res.n_aircraft == 3


@pytest.mark.parametrize("backend", ["csv", "none"])
def test_installed_backends_pass_the_check(backend):
    from torchrl_maf.training.logging import check_logger_backend

    check_logger_backend(backend)
