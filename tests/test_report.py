"""The report: Markdown tables and figures rendered from stored result JSONs."""

from __future__ import annotations

import json

import pytest

from torchrl_maf.evaluation import EvaluationResult, evaluate
from torchrl_maf.evaluation.report import load_results, main, method_key, render_report
from torchrl_maf.planners import MVPPolicy, StraightLinePolicy


def straight(env):
    return StraightLinePolicy(config=env.config)


def mvp(env):
    return MVPPolicy(config=env.config)


@pytest.fixture(scope="module")
def results_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("results")
    base = evaluate(straight, preset="paper-n4", n_runs=3, seed=0, method="straight")
    base.save(out / "straight.json")
    evaluate(mvp, preset="paper-n4", n_runs=3, seed=0, method="mvp").save(out / "mvp.json")
    for s in (0.0, 0.5):
        evaluate(mvp, preset="paper-n6", n_runs=2, seed=0, sigma=s, method="mvp").save(
            out / f"mvp6_{s}.json"
        )
    # stored results of other methods, as the CLI writes them (names only differ)
    d = base.to_dict()
    for name in ("fmt", "policy:iddpg_maf_full"):
        d["method"] = name
        (out / f"{name.replace(':', '-')}.json").write_text(json.dumps(d))
    return out


def test_report_renders_from_stored_json(results_dir, tmp_path):
    md = tmp_path / "report.md"
    assert main([str(results_dir), "--out", str(md)]) == 0
    text = md.read_text()
    assert "## Table 2" in text and "## Table 4" in text and "## Ablation" in text
    assert "| 4 | Straight line |" in text and "| 4 | MVP |" in text
    # the paper's FMT row of N = 4 beside our FMT* row
    fmt_row = next(line for line in text.splitlines() if line.startswith("| 4 | FMT* |"))
    assert "6 / 1 / 93" in fmt_row
    ablation = text.split("## Ablation")[1].split("##")[0]
    abl = next(line for line in ablation.splitlines() if "IDDPG-MAF_Full" in line)
    assert "1.08 ± 0.13" in abl
    # every rate with its interval: "rate [low, high]"
    res = EvaluationResult.load(results_dir / "straight.json")
    r = res.rates["reached"]
    want = f"{100 * r['rate']:.1f} [{100 * r['ci_low']:.1f}, {100 * r['ci_high']:.1f}]"
    assert want in text
    # the sigma sweep of MVP on paper-n6 with the paper's Table 4 beside it
    assert "### MVP on paper-n6" in text and "1.5 / 3 / 95.5, 1.40 ± 0.33" in text
    figs = tmp_path / "report_figures"  # a folder of their own beside report.md
    pngs = sorted(p.name for p in figs.glob("*.png"))
    assert "bars_by_n.png" in pngs and "trajectories__paper-n4.png" in pngs
    assert any(p.startswith("sigma_sweep__mvp__paper-n6") for p in pngs)
    for p in figs.glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000
        assert f"](report_figures/{p.name})" in text


def test_report_without_figures(results_dir):
    text = render_report(load_results([results_dir]))
    assert "## Figures" not in text and "## Table 2" in text


def test_report_inputs_are_checked(tmp_path, capsys):
    with pytest.raises(ValueError, match="neither a result file nor a directory"):
        load_results([tmp_path / "nowhere"])
    with pytest.raises(ValueError, match="holds no result JSON"):
        load_results([tmp_path])
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "torchrl-maf/evaluation", "format_version": 1}))
    with pytest.raises(ValueError, match="bad.json.*missing field"):
        load_results([tmp_path])
    assert main([str(tmp_path), "--out", str(tmp_path / "r.md")]) == 2
    assert "bad.json" in capsys.readouterr().err
    with pytest.raises(ValueError, match="no results"):
        render_report([])


def test_method_keys_normalise_names():
    assert method_key("policy:IDDPG-MAF") == "iddpg_maf"
    assert method_key("policy:iddpg_maf_h3") == "maf_h3"
    assert method_key("fmt") == "fmt"


def test_a_run_folder_is_labelled_by_its_algorithm_and_stamp():
    from torchrl_maf.evaluation.labels import method_label, method_order

    for m in ("policy:runs/maddpg/20260101-120000", "policy:/x/runs/maddpg/20260101-120000/"):
        assert method_key(m) == method_key(m.rstrip("/") + "/policy.pt") == "maddpg"
        assert method_label(m) == "MADDPG (TorchRL), run 20260101-120000"
        assert method_order(m)[0] == method_order("policy:maddpg")[0]
    assert (
        method_label("policy:runs/iddpg_maf/20260101-120000-2")
        == "IDDPG-MAF, run 20260101-120000-2"
    )
    assert method_label("policy:runs/mine/20260101-120000") == "mine, run 20260101-120000"
    # names, shipped policies and other files keep their labels
    assert method_label("policy:maddpg") == "MADDPG (TorchRL)"
    assert method_label("policy:iddpg_maf") == "IDDPG-MAF"
    assert method_label("policy:iddpg_maf_h3") == "IDDPG-MAF_H3"
    assert method_label("policy:mine.pt") == "policy:mine.pt"
