"""Errors before work: a bad training command fails in one line, exit 2, before the first frame."""

from __future__ import annotations

import time

import pytest
from omegaconf import OmegaConf
from torchrl_maf_recipes import maddpg, mappo, pretrain_filter, train

from torchrl_maf.algorithms import make_lagrange
from torchrl_maf.objectives import LagrangeMultiplier, PIDLagrangeMultiplier
from torchrl_maf.training import check_train_config


def _composed(*overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=train.CONF, version_base=None):
        return compose("train", overrides=list(overrides))


def _fails_fast(main, argv, capsys, *words, tmp_path=None):
    t0 = time.perf_counter()
    rc = main(argv)
    took = time.perf_counter() - t0
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1, err
    for w in words:
        assert w in err, err
    assert took < 20, f"{argv} took {took:.1f} s to be rejected"
    return err


@pytest.mark.parametrize(
    "argv, words",
    [
        (["+env.n_aircrafts=4"], ["env.n_aircrafts", "n_aircraft"]),
        (["env.n_aircrafts=4"], ["env.n_aircrafts", "n_aircraft"]),
        (["+foo=1"], ["foo", "added with '+'"]),
        (["+algorithm.lagrange.kq=1"], ["algorithm.lagrange.kq"]),
        (["+env.overrides.sigmaa=0.2"], ["sigmaa", "sigma"]),
        (["schedule=nope"], ["schedule/nope", "cpu"]),
        (["schedule.iterations=["], ["["]),
        (["eval.final_runs=-3"], ["eval.final_runs=-3", "integer >= 1"]),
        (["eval.runs=0"], ["eval.runs=0"]),
        (["eval.every=1.5"], ["eval.every=1.5"]),
        (["eval.runs=abc"], ["eval.runs='abc'", "integer >= 1"]),  # typed: a wrong type
        (["collector.timeout=soon"], ["collector.timeout='soon'", "seconds > 0"]),
        (["eval=often"], ["eval='often'", "mapping"]),
        (["schedule=schedule_schema"], ["schema", "'paper'"]),
        (["checkpoint.save_buffer=maybe"], ["checkpoint.save_buffer"]),
        (["schedule.batch_size=100000"], ["schedule.batch_size", "buffer_size"]),
        (["env.preset=paper-n9"], ["paper-n9"]),
        (["env.n_aircraft=0"], ["n_aircraft"]),
        (["algorithm.lagrange.type=pid", "algorithm.lagrange.kp=-1"], ["kp=-1"]),
        (["algorithm.lagrange.type=pi"], ["lagrange.type='pi'"]),
        (["logger.wandb_mode=on"], ["logger.wandb_mode"]),
    ],
)
def test_bad_training_command_is_one_line_before_any_work(argv, words, capsys, tmp_path):
    run_dir = tmp_path / "run"
    _fails_fast(train.main, [*argv, f"run_dir={run_dir}"], capsys, *words)
    assert not run_dir.exists(), "nothing may be written for a rejected command"


@pytest.mark.parametrize(
    "main, argv, word",
    [
        (pretrain_filter.main, ["+env.max_turn_dg=15"], "max_turn_dg"),
        (pretrain_filter.main, ["train.steps=0"], "train.steps=0"),
        (pretrain_filter.main, ["+model.width=3"], "model.width"),
        (maddpg.main, ["+env.foo=1"], "env.foo"),
        (mappo.main, ["+ppo.foo=1"], "ppo.foo"),
    ],
)
def test_other_recipes_reject_unknown_keys_and_bad_values(main, argv, word, capsys, tmp_path):
    _fails_fast(main, [*argv, f"run_dir={tmp_path / 'run'}"], capsys, word)


def test_check_train_config_accepts_every_shipped_combination():
    from hydra import compose, initialize_config_dir

    from torchrl_maf.filters import FILTERS

    with initialize_config_dir(config_dir=train.CONF, version_base=None):
        for alg in ("ddpg", "iddpg", "iddpg_lag", "iddpg_maf"):
            for sched in ("cpu", "paper", "tiny"):
                for filt in FILTERS:
                    over = [f"algorithm={alg}", f"schedule={sched}", f"filter={filt}"]
                    check_train_config(compose("train", overrides=over))


def test_lagrange_block_builds_either_kind():
    # the algorithm yamls leave the block to LagrangeConfig's defaults: the composed one
    block = OmegaConf.to_container(_composed("algorithm=iddpg_maf").algorithm.lagrange)
    dual = make_lagrange(block, cost_limit=0.01)
    assert type(dual) is LagrangeMultiplier and dual.lr == block["lr"]
    pid = make_lagrange({**block, "type": "pid", "kp": 0.2}, cost_limit=0.01)
    assert type(pid) is PIDLagrangeMultiplier and pid.kp == 0.2 and pid.delay == block["delay"]
    with pytest.raises(ValueError, match="unknown key"):
        make_lagrange({**block, "gain": 1.0}, cost_limit=0.01)


def test_pid_multiplier_trains_as_documented(tmp_path):
    # docs/training.md: `algorithm.lagrange.type=pid` (it used to fail on the dual's `lr`)
    rc = train.main(
        [
            "schedule=tiny",
            "algorithm.lagrange.type=pid",
            "eval.every=0",
            "eval.runs=2",
            "eval.final_runs=2",
            "checkpoint.every=0",
            "progress_bar=false",
            "figures=false",
            "logger.backend=none",
            f"run_dir={tmp_path}",
        ]
    )
    assert rc == 0
    assert (tmp_path / "progress.csv").is_file()


def test_recipes_with_run_dir_leave_nothing_else_behind(tmp_path, monkeypatch):
    # hydra writes no .hydra/ folder, log or output folder of its own: the run folder is all
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out"
    argv = [
        "train.steps=2",
        "data.n_states=500",
        "data.heldout_states=200",
        "train.batch_size=64",
        "progress_bar=false",
        "logger.backend=none",
        f"run_dir={out}",
    ]
    assert pretrain_filter.main(argv) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert not any(p.name == ".hydra" for p in out.rglob("*"))
    assert (out / "mafnet.pt").is_file()
