"""The filter is part of every name: a run trained with another filter than
its algorithm's default is ``ALGORITHM+FILTER`` in its run folder, ``eval.json``, the results
and report rows of ``evaluate``, and the learning curves' labels; default filters keep the
plain (shipped) names."""

from __future__ import annotations

import json

import pytest
from conftest import TINY_TRAIN
from hydra import compose, initialize_config_dir
from torchrl_maf_recipes.train import CONF

from torchrl_maf import cli
from torchrl_maf.evaluation.labels import method_key, method_label
from torchrl_maf.evaluation.report import load_results, render_report
from torchrl_maf.plotting import run_label, training_note
from torchrl_maf.policies import load_policy
from torchrl_maf.training.checks import default_filter, run_name


def _cfg(*overrides):
    with initialize_config_dir(config_dir=CONF, version_base=None):
        return compose("train", overrides=list(overrides))


@pytest.mark.parametrize(
    "overrides, name",
    [
        ([], "iddpg_maf"),  # the default filter keeps the shipped name
        (["filter=maf"], "iddpg_maf"),
        (["filter=projection"], "iddpg_maf+projection"),
        (["filter=maf_h1"], "iddpg_maf+maf_h1"),
        (["algorithm=iddpg"], "iddpg"),
        (["algorithm=iddpg", "filter=identity"], "iddpg"),
        (["algorithm=iddpg", "filter=maf"], "iddpg+maf"),
        (["algorithm=ddpg", "filter=projection"], "ddpg+projection"),
    ],
)
def test_run_names_carry_a_filter_other_than_the_default(overrides, name):
    assert run_name(_cfg(*overrides)) == name


def test_default_filters_and_labels():
    assert default_filter("iddpg_maf") == "maf" and default_filter("iddpg_lag") == "identity"
    assert default_filter("not_an_algorithm") == "identity"
    assert method_label("iddpg_maf+projection") == "IDDPG-MAF + projection"
    # a run of the ablation's filter is the ablation's variant, as the shipped maf_h1 is
    assert method_key("iddpg_maf+maf_h1") == "maf_h1"
    assert method_label("policy:runs/iddpg+maf/20260101-120000") == (
        "IDDPG + MAF-Net, run 20260101-120000"
    )


def test_a_run_trained_with_projection_is_named_so_everywhere(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["train", *TINY_TRAIN, "filter=projection"]) == 0
    out = capsys.readouterr().out
    (run,) = (tmp_path / "runs" / "iddpg_maf+projection").iterdir()  # the run folder
    assert not (tmp_path / "runs" / "iddpg_maf").exists()
    assert json.loads((run / "eval.json").read_text())["method"] == "iddpg_maf+projection"
    policy = load_policy(run / "policy.pt")
    assert policy.filter_name == "projection"
    assert policy.info["method"] == "iddpg_maf+projection"
    assert policy.info["algorithm"] == "iddpg_maf"
    assert "iddpg_maf+projection  0  " in out  # the closing table's method column
    assert run_label(run) == "iddpg_maf+projection"
    assert "projection filter" in training_note(run)

    # the command train printed evaluates it again; its result and the report carry the name
    folder = f"policy:runs/iddpg_maf+projection/{run.name}"
    assert f"--methods {folder}" in out.replace("'", "")
    argv = ["evaluate", "--methods", folder, "--presets", "paper-n4", "--runs", "2"]
    assert cli.main([*argv, "--out", "again"]) == 0
    results = load_results([run / "eval.json", tmp_path / "again"])
    text = render_report(results, figures_dir=tmp_path / "figures", relative_to=tmp_path)
    assert "| IDDPG-MAF + projection |" in text
    assert f"| IDDPG-MAF + projection, run {run.name} |" in text
    assert "| IDDPG-MAF |" not in text

    # overlaid learning curves are labelled by the run's name
    from torchrl_maf.plotting import plot_curves

    (tmp_path / "runs" / "iddpg_maf+projection" / "copy").mkdir()
    other = tmp_path / "runs" / "iddpg_maf+projection" / "copy"
    for f in ("progress.csv", "config.yaml"):
        (other / f).write_text((run / f).read_text())
    assert plot_curves([run, other], out=tmp_path / "both.png").is_file()
