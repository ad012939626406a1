"""Typed config groups (torchrl_maf.training.config): the yamls state only what differs from
the groups' defaults, every range is data checked by one validator, and the messages are the
one-line ones the recipe has always printed."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import pytest
import yaml
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from torchrl_maf_recipes import mappo, train
from torchrl_maf_recipes._hydra import _compose

from torchrl_maf.algorithms import LagrangeConfig
from torchrl_maf.training import (
    CheckpointConfig,
    CollectorConfig,
    EvalConfig,
    LoggerConfig,
    TrainSchedule,
    check_train_config,
)
from torchrl_maf.training.checkpoint import resume_config
from torchrl_maf.training.config import NETWORK_KEYS, RUN_KEYS, TRAIN_GROUPS

CONF = Path(train.CONF)
GROUPS = {"schedule": TrainSchedule, **TRAIN_GROUPS}


def _cfg(*overrides, conf=CONF, name="train"):
    with initialize_config_dir(config_dir=str(conf), version_base=None):
        return compose(name, overrides=list(overrides))


def _plain(node) -> dict:
    return OmegaConf.to_container(node, resolve=True)


def test_defaults_are_the_shipped_composed_values():
    cfg = _cfg()  # schedule=cpu, the defaults list's choice
    for key, cls in GROUPS.items():
        assert dataclasses.asdict(cls()) == _plain(cfg[key]), key
        assert list(_plain(cfg[key])) == [f.name for f in dataclasses.fields(cls)], key
    # every top-level key is a group's, or has a rule, or is checked by hand (device, env, ...)
    by_hand = {"algorithm", "filter", "env", "network", "device"}
    assert set(cfg) == set(GROUPS) | set(RUN_KEYS) | by_hand
    assert set(cfg.network) == set(NETWORK_KEYS)


def test_schedule_yamls_state_only_what_differs():
    defaults = dataclasses.asdict(TrainSchedule())
    for name in ("cpu", "paper", "tiny"):
        text = yaml.safe_load((CONF / "schedule" / f"{name}.yaml").read_text())
        stated = {k: v for k, v in text.items() if k != "defaults"}
        assert text["defaults"] == ["schedule_schema", "_self_"]
        assert all(defaults[k] != v for k, v in stated.items()), name  # nothing repeated
        assert _plain(_cfg(f"schedule={name}").schedule) == defaults | stated, name
    assert _plain(_cfg("schedule=paper").schedule)["batch_size"] == 512  # the paper's Table 1


def test_train_yaml_leaves_the_groups_to_their_schema():
    text = yaml.safe_load((CONF / "train.yaml").read_text())
    assert "train_schema" in text["defaults"]
    assert not set(TRAIN_GROUPS) & set(text)  # every value of theirs is a default


def test_algorithm_yamls_leave_lagrange_to_its_defaults():
    for name in ("ddpg", "iddpg", "iddpg_lag", "iddpg_maf"):
        text = yaml.safe_load((CONF / "algorithm" / f"{name}.yaml").read_text())
        assert "lagrange" not in text, name
        lag = _plain(_cfg(f"algorithm={name}").algorithm.lagrange)
        assert lag == dataclasses.asdict(LagrangeConfig()), name
    # the library recipe's block is typed by the same defaults (lagrange_schema@lagrange)
    assert "lagrange" not in yaml.safe_load((CONF / "mappo.yaml").read_text())
    lag = _plain(_cfg(conf=mappo.CONF, name="mappo").lagrange)
    assert lag == dataclasses.asdict(LagrangeConfig())
    assert _plain(_cfg("lagrange.kp=0.2", conf=mappo.CONF, name="mappo").lagrange)["delay"] == 10


def test_a_yaml_override_of_one_field_keeps_the_others(tmp_path):
    conf = tmp_path / "conf"
    shutil.copytree(CONF, conf)
    (conf / "schedule" / "mine.yaml").write_text(
        "defaults:\n  - schedule_schema\n  - _self_\nname: mine\nn_envs: 4\n"
    )
    got = _plain(_cfg("schedule=mine", conf=conf).schedule)
    assert got == dataclasses.asdict(TrainSchedule()) | {"name": "mine", "n_envs": 4}
    # on the command line too: one key of a group, the rest its defaults
    assert _plain(_cfg("eval.runs=5").eval) == dataclasses.asdict(EvalConfig(runs=5))
    assert _plain(_cfg("collector.timeout=30").collector)["timeout"] == 30  # as written
    # a key the schema does not have, in a yaml file: one line naming it
    (conf / "schedule" / "typo.yaml").write_text(
        "defaults:\n  - schedule_schema\n  - _self_\nn_env: 4\n"
    )
    with pytest.raises(ValueError, match="schedule.n_env") as err:
        _compose(str(conf), "train", ["schedule=typo"])
    assert "\n" not in str(err.value) and "TrainSchedule" in str(err.value)


@pytest.mark.parametrize(
    "argv, line",
    [
        (["eval.runs=abc"], "eval.runs='abc' is invalid: expected an integer >= 1"),
        (["schedule.gamma=high"], "schedule.gamma='high' is invalid: expected 0 <= gamma <= 1"),
        (["collector.sync=often"], "collector.sync='often' is invalid: expected true or false"),
        (
            ["checkpoint.save_buffer=1"],
            "checkpoint.save_buffer=1 is invalid: expected true or false",
        ),
        (["eval=foo"], "eval='foo' is invalid: expected a mapping of its keys"),
        (["schedule=schedule_schema"], "schedule='schedule_schema' is a config schema"),
        (["+eval.foo=1"], "unknown config key(s) ['eval.foo'] (added with '+')"),
        (["eval.foo=1"], "unknown config key 'eval.foo'"),
    ],
)
def test_a_wrong_type_is_one_line_naming_the_key(argv, line, capsys, tmp_path):
    assert train.main([*argv, f"run_dir={tmp_path / 'run'}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and line in err, err
    assert not (tmp_path / "run").exists()


#: every rule, a value outside it, and the message (the words check_train_config has always used)
RANGE_ERRORS = [
    ("schedule.n_envs=0", "schedule.n_envs=0 is invalid: expected an integer >= 1"),
    ("schedule.n_envs=2.0", "schedule.n_envs=2.0 is invalid: expected an integer >= 1"),
    ("schedule.iterations=0", "schedule.iterations=0 is invalid: expected an integer >= 1"),
    ("schedule.updates_per_batch=0",
     "schedule.updates_per_batch=0 is invalid: expected an integer >= 1"),
    ("schedule.batch_size=0", "schedule.batch_size=0 is invalid: expected an integer >= 1"),
    ("schedule.buffer_size=0", "schedule.buffer_size=0 is invalid: expected an integer >= 1"),
    ("schedule.lr_actor=0", "schedule.lr_actor=0 is invalid: expected 0 < value <= 1"),
    ("schedule.lr_actor=true", "schedule.lr_actor=True is invalid: expected 0 < value <= 1"),
    ("schedule.lr_critic=-1", "schedule.lr_critic=-1 is invalid: expected 0 < value <= 1"),
    ("schedule.tau=2", "schedule.tau=2 is invalid: expected 0 < value <= 1"),
    ("schedule.gamma=1.5", "schedule.gamma=1.5 is invalid: expected 0 <= gamma <= 1"),
    ("schedule.gamma=nan", "schedule.gamma=nan is invalid: expected 0 <= gamma <= 1"),
    ("schedule.sigma_init=-1", "schedule.sigma_init=-1 is invalid: expected a number >= 0"),
    ("schedule.sigma_end=2",
     "schedule.sigma_end=2 is invalid: expected 0 <= sigma_end <= sigma_init"),
    ("schedule.anneal_frac=0", "schedule.anneal_frac=0 is invalid: expected 0 < value <= 1"),
    ("schedule.grad_clip=0", "schedule.grad_clip=0 is invalid: expected a number > 0"),
    ("schedule.grad_clip=inf", "schedule.grad_clip=inf is invalid: expected a number > 0"),
    ("schedule.batch_size=100000",
     "schedule.batch_size=100000 is invalid: expected at most schedule.buffer_size=40000"),
    ("cost_limit=2", "cost_limit=2 is invalid: expected 0 <= value < 1 (a LOS rate)"),
    ("cost_measure=eval", "cost_measure='eval' is invalid; allowed: ['batch', 'deterministic']"),
    ("network.num_cells=0", "network.num_cells=0 is invalid: expected an integer >= 1"),
    ("network.depth=-1", "network.depth=-1 is invalid: expected an integer >= 0"),
    ("network.exit_prior=2", "network.exit_prior=2 is invalid: expected true or false"),
    ("train_escape=maybe", "train_escape='maybe' is invalid: expected true or false"),
    ("progress_bar=1", "progress_bar=1 is invalid: expected true or false"),
    ("figures=x", "figures='x' is invalid: expected true or false"),
    ("leave_penalty=-1", "leave_penalty=-1 is invalid: expected a number >= 0"),
    ("seed=-1", "seed=-1 is invalid: expected an integer >= 0"),
    ("torch_threads=0", "torch_threads=0 is invalid: expected an integer >= 1"),
    ("collector.workers=0", "collector.workers=0 is invalid: expected an integer >= 1"),
    ("collector.backend=slurm", "collector.backend='slurm' is invalid; allowed: ['local', 'ray']"),
    ("collector.sync=1", "collector.sync=1 is invalid: expected true or false"),
    ("collector.timeout=0", "collector.timeout=0 is invalid: expected a number of seconds > 0"),
    ("collector.ray_init=5",
     "collector.ray_init=5 is invalid: expected a mapping of ray.init keyword arguments"),
    ("eval.every=1.5", "eval.every=1.5 is invalid: expected an integer >= 0"),
    ("eval.runs=0", "eval.runs=0 is invalid: expected an integer >= 1"),
    ("eval.runs=null", "eval.runs=None is invalid: expected an integer >= 1"),
    ("eval.final_runs=-3", "eval.final_runs=-3 is invalid: expected an integer >= 1"),
    ("eval.seed=-1", "eval.seed=-1 is invalid: expected an integer >= 0"),
    ("eval.target_reach=1.5",
     "eval.target_reach=1.5 is invalid: expected null, a goal-reach rate in [0, 1] or a method "
     "name such as 'straight+maf'"),
    ("checkpoint.every=-1", "checkpoint.every=-1 is invalid: expected an integer >= 0"),
    ("checkpoint.save_buffer=maybe",
     "checkpoint.save_buffer='maybe' is invalid: expected true or false"),
    ("checkpoint.keep_best=2", "checkpoint.keep_best=2 is invalid: expected true or false"),
    ("stop_after=0", "stop_after=0 is invalid: expected an integer >= 1"),
    ("resume=5", "resume=5 is invalid: expected a path or null"),
    ("run_dir=''", "run_dir='' is invalid: expected a path or null"),
    ("logger.backend=tensorboard",
     "logger.backend='tensorboard' is invalid; allowed: ['csv', 'wandb', 'none']"),
    ("logger.wandb_mode=on",
     "logger.wandb_mode='on' is invalid; allowed: ['offline', 'online', 'disabled']"),
    ("env.n_aircraft=0", "env.n_aircraft=0 is invalid: expected an integer >= 1"),
]  # fmt: skip


@pytest.mark.parametrize("override, message", RANGE_ERRORS)
def test_each_range_error_message(override, message):
    with pytest.raises(ValueError) as err:
        check_train_config(_cfg(override))
    assert str(err.value) == message


def test_cross_field_rules():
    with pytest.raises(ValueError, match=r"needs periodic evaluations: eval.every=0"):
        check_train_config(_cfg("eval.target_reach=0.5", "eval.every=0"))
    with pytest.raises(ValueError, match=r"schedule.n_envs=4 must be a multiple"):
        check_train_config(_cfg("schedule.n_envs=4", "collector.workers=3"))
    with pytest.raises(ValueError, match=r"collector.sync=false is invalid with"):
        check_train_config(_cfg("collector.sync=false", "collector.backend=ray"))
    with pytest.raises(ValueError, match=r"expected 0 <= sigma_end <= sigma_init"):
        check_train_config(_cfg("schedule.sigma_init=0.1", "schedule.sigma_end=0.2"))
    check_train_config(_cfg("schedule.sigma_init=0.2", "schedule.sigma_end=0.2"))


@pytest.mark.parametrize(
    "overrides, first",
    [
        (["schedule.n_envs=0", "eval.runs=0"], "schedule.n_envs"),
        (["cost_limit=2", "network.depth=-1"], "cost_limit"),
        (["network.depth=-1", "seed=-1"], "network.depth"),
        (["seed=-1", "collector.workers=0"], "seed"),
        (["collector.workers=0", "eval.runs=0"], "collector.workers"),
        (["eval.runs=0", "checkpoint.every=-1"], "eval.runs"),
        (["checkpoint.every=-1", "stop_after=0"], "checkpoint.every"),
        (["stop_after=0", "logger.wandb_mode=on"], "stop_after"),
        (["logger.wandb_mode=on", "env.n_aircraft=0"], "logger.wandb_mode"),
        (["schedule.sigma_end=2", "schedule.anneal_frac=0"], "schedule.sigma_end"),
    ],
)
def test_the_first_error_follows_the_group_order(overrides, first):
    with pytest.raises(ValueError, match=rf"^{first}="):
        check_train_config(_cfg(*overrides))


def test_groups_check_themselves():
    assert EvalConfig(every=0).every == 0
    with pytest.raises(ValueError, match=r"^eval.runs=0 is invalid"):
        EvalConfig(runs=0)
    with pytest.raises(ValueError, match=r"^logger.wandb_mode='x'"):
        LoggerConfig(wandb_mode="x")
    # a stored node: an absent key reads as null, unless the group gained it later
    with pytest.raises(ValueError, match=r"^schedule.iterations=None is invalid"):
        TrainSchedule.from_mapping({"n_envs": 1})
    assert CheckpointConfig.from_mapping({"every": 5, "save_buffer": True}).keep_best is False
    assert CollectorConfig.from_mapping(None) == CollectorConfig()
    assert EvalConfig.from_mapping({**dataclasses.asdict(EvalConfig()), "gone": 1}).runs == 20


def test_a_stored_config_still_checks_and_resumes():
    current = _plain(_cfg("schedule=tiny"))
    # a run stored before collector.* and checkpoint.keep_best existed, its keys in its order
    stored = {k: v for k, v in reversed(list(current.items())) if k != "collector"}
    stored["checkpoint"] = {"every": 20, "save_buffer": False}
    stored["eval"] = {k: v for k, v in stored["eval"].items() if k != "target_reach"}
    check_train_config(stored)
    merged = resume_config(stored, current, changed=[])
    assert merged == current  # the keys it lacked take today's defaults
    check_train_config(OmegaConf.create(merged))
