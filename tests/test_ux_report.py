"""The report gives each learned row its training budget, marks shipped policies apart from a
user's own runs, and writes its PNGs into a folder of their own."""

from __future__ import annotations

from conftest import TINY_TRAIN

from torchrl_maf import cli


def test_budget_shipped_mark_and_figures_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    run = tmp_path / "runs" / "iddpg" / "mine"
    assert cli.main(["train", *TINY_TRAIN, "algorithm=iddpg", f"run_dir={run}"]) == 0
    argv = ["evaluate", "--presets", "paper-n4", "--runs", "2", "--out", "results"]
    assert cli.main([*argv, "--methods", f"policy:iddpg,policy:{run},straight"]) == 0
    capsys.readouterr()
    out = tmp_path / "report.md"
    assert cli.main(["report", "results", str(run / "eval.json"), "--out", str(out)]) == 0
    text = out.read_text()
    budget = text.split("## Learned policies: training budget")[1].split("\n## ")[0]
    rows = [ln for ln in budget.splitlines() if ln.startswith("| ") and "---" not in ln][1:]
    assert len(rows) == 3, budget  # the shipped policy, the run, the run's own eval.json
    (shipped,) = [r for r in rows if "**shipped**" in r]
    assert shipped.startswith("| IDDPG |")
    cells = [c.strip() for c in shipped.split("|")[1:-1]]
    assert int(cells[3].replace(",", "")) > 1000 and int(cells[4].replace(",", "")) > 1e5
    mine = [r for r in rows if "own run" in r]
    assert len(mine) == 2 and all("| 2 |" in r and "| 0 |" in r for r in mine)  # 2 its, seed 0
    assert "Straight" not in budget  # a planner has no training budget
    # the PNGs: a folder of their own beside the Markdown, none among the input JSONs
    figs = tmp_path / "report_figures"
    assert any(figs.glob("*.png")) and not list((tmp_path / "results").glob("*.png"))
    assert "report_figures/" in text
    # an input folder as --figures is refused in one line
    assert cli.main(["report", "results", "--out", "r2.md", "--figures", "results"]) == 2
    err = capsys.readouterr().err.strip()
    assert "input folder" in err and len(err.splitlines()) == 1
