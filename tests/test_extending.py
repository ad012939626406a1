"""A filter and an algorithm registered from outside the package train, export and evaluate
through the public entry points (``torchrl-maf train``, ``torchrl-maf evaluate``)."""

from __future__ import annotations

import json
from dataclasses import dataclass

import pytest
from conftest import TINY_TRAIN
from torchrl_maf_recipes.train import main as train

from torchrl_maf.algorithms import (
    ALGORITHMS,
    FAMILIES,
    DDPGLagrangian,
    DDPGLagrangianConfig,
    register_algorithm,
)
from torchrl_maf.cli import main as cli
from torchrl_maf.filters import FILTERS, ProjectionFilter, register_filter
from torchrl_maf.policies import load_policy
from torchrl_maf.training import read_progress


def wide_projection(*, config, margin_deg: float = 6.0, escape: bool = True):
    """A user's filter: the projection filter with its own default margin."""
    return ProjectionFilter(config=config, margin_deg=margin_deg, escape=escape)


@pytest.fixture
def user_filter():
    register_filter("wide_projection", wide_projection)
    yield "wide_projection"
    FILTERS.pop("wide_projection")


@dataclass(kw_only=True)
class CountingConfig(DDPGLagrangianConfig):
    """A user's algorithm config: the DDPG family plus one field of its own."""

    family: str = "counting_ddpg"
    log_every_update: bool = True


class CountingDDPG(DDPGLagrangian):
    """A user's algorithm: DDPG that also logs how many updates it made."""

    config_class = CountingConfig

    def __init__(self, config, **kwargs):
        super().__init__(config, **kwargs)
        self.n_updates = 0

    def update(self, batch):
        self.n_updates += 1
        return super().update(batch)

    @property
    def log_values(self):
        return {**super().log_values, "my_updates": float(self.n_updates)}


@pytest.fixture
def user_algorithm():
    register_algorithm("counting_ddpg", CountingDDPG, config=CountingConfig(name="counting_ddpg"))
    yield "counting_ddpg"
    ALGORITHMS.pop("counting_ddpg")
    FAMILIES.pop("counting_ddpg")


def _evaluate(policy_file, out) -> dict:
    rc = cli(["evaluate", "--methods", f"policy:{policy_file}", "--presets", "paper-n4",
              "--runs", "2", "--seed", "1000", "--out", str(out)])  # fmt: skip
    assert rc == 0
    (result,) = out.glob("*.json")
    return json.loads(result.read_text())


def test_a_registered_filter_trains_exports_and_evaluates(user_filter, tmp_path):
    run = tmp_path / "run"
    rc = train([*TINY_TRAIN, "algorithm=iddpg", f"filter={user_filter}",
                "filter.margin_deg=9.0", f"run_dir={run}"])  # fmt: skip
    assert rc == 0
    assert len(read_progress(run)) == 2
    policy = load_policy(run / "policy.pt")
    assert policy.filter_name == user_filter
    core = policy[-1].module  # rebuilt with the option it trained with (9 deg, not 6)
    assert core.margin * core.max_turn_deg == pytest.approx(9.0)
    res = _evaluate(run / "policy.pt", tmp_path / "eval")
    assert sum(res["counts"].values()) == 2 * 4  # every aircraft-run has one outcome
    # a filter option it does not take is one line before any work
    assert train([*TINY_TRAIN, f"filter={user_filter}", "+filter.width=3",
                  f"run_dir={tmp_path / 'bad'}"]) == 2  # fmt: skip
    assert not (tmp_path / "bad").exists()


def test_a_registered_algorithm_trains_exports_and_evaluates(user_algorithm, tmp_path):
    run = tmp_path / "run"
    rc = train([*TINY_TRAIN, f"algorithm={user_algorithm}", "algorithm.cost_critic=true",
                f"run_dir={run}"])  # fmt: skip
    assert rc == 0
    rows = read_progress(run)
    assert [r["iteration"] for r in rows] == [1, 2]
    assert rows[-1]["my_updates"] == rows[-1]["updates"] > 0  # its own update ran
    assert "loss_cost_value" in rows[-1]  # the config's field reached the family's class
    assert load_policy(run / "policy.pt").filter_name == "identity"  # its default filter
    res = _evaluate(run / "policy.pt", tmp_path / "eval")
    assert res["method"].startswith("policy:")
    # the typed config rejects a key the family does not have
    assert train([*TINY_TRAIN, f"algorithm={user_algorithm}", "+algorithm.bogus=1",
                  f"run_dir={tmp_path / 'bad'}"]) == 2  # fmt: skip
