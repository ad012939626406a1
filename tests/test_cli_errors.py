"""Every CLI failure on bad input is one line on stderr and exit status 2, before any work."""

from __future__ import annotations

import pytest

from torchrl_maf import cli
from torchrl_maf.evaluation import cli as evaluate_cli


def _one_line_exit_2(argv, capsys, *words):
    rc = cli.main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1, err
    for w in words:
        assert w in err, err
    return err


@pytest.mark.parametrize(
    "args, words",
    [
        (["--scenario", "no_such_case.yaml"], ["no_such_case.yaml", "no such file"]),
        (["--runs", "0"], ["--runs=0"]),
        (["--max-batch", "-1"], ["--max-batch"]),
        (["--sigma", "x"], ["--sigma", "'x'"]),
        (["--sigma", "-0.1"], ["--sigma"]),
        (["--methods", "straigth"], ["straigth", "straight"]),
        (["--methods", "policy:nope"], ["policy:nope", "iddpg_maf"]),
        (["--methods", "policy:mine.pt"], ["policy:mine.pt", "no such file"]),
        (["--presets", "paper-n9"], ["paper-n9"]),
    ],
)
def test_evaluate_bad_arguments(args, words, capsys, tmp_path):
    _one_line_exit_2(["evaluate", *args, "--out", str(tmp_path / "out")], capsys, *words)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "text",
    [
        "aircraft: [{entry: [0, 0]\n",  # YAML that does not parse
        '{"size_nm": [200, 200], "storms": [],'  # a typo in a key: no silent default
        ' "aircraft": [{"entry": [0, 100], "exit": [100, 100], "entry_stp": 0}]}',
        "",
    ],
)
def test_evaluate_broken_scenario_file(text, capsys, tmp_path):
    bad = tmp_path / "case.yaml"
    bad.write_text(text)
    err = _one_line_exit_2(["evaluate", "--scenario", str(bad), "--out", str(tmp_path)], capsys)
    assert "case.yaml" in err and ("entry_stp" in err or "entry_stp" not in text), err


def test_evaluate_policy_file_that_is_not_a_policy(capsys, tmp_path):
    bad = tmp_path / "policy.pt"
    bad.write_bytes(b"\x80\x02not a policy")
    _one_line_exit_2(["evaluate", "--methods", f"policy:{bad}"], capsys, str(bad))


def test_unknown_command(capsys):
    assert cli.main(["evalute"]) == 2
    assert "evalute" in capsys.readouterr().err


def test_bench_help_lists_the_benchmarks(capsys):
    assert cli.main(["bench", "--help"]) == 0
    out = capsys.readouterr().out
    for name in ("env", "filter", "train", "eval"):
        assert f"  {name} " in out


@pytest.mark.parametrize(
    "cmd", ["evaluate", "report", "plot-curves", "bench env", "bench train", "bench filter"]
)
def test_help_is_plain_text(cmd, capsys):
    with pytest.raises(SystemExit) as stop:
        cli.main([*cmd.split(), "--help"])
    assert stop.value.code == 0
    out = capsys.readouterr().out
    assert "usage: torchrl-maf" in out
    assert "``" not in out and ":func:" not in out and ":class:" not in out, out


def test_evaluate_help_explains_every_option():
    p = evaluate_cli._parser()
    for action in p._actions:
        if action.dest != "help":
            assert action.help, f"--{action.dest} has no help"


@pytest.mark.parametrize(
    "argv",
    [
        ["demo", "--preset", "nope"],
        ["evaluate", "--runs", "x"],
        ["report", "--no-such-flag"],
        ["plot-curves"],
        ["bench", "env", "--num-envs", "0"],
        ["bench", "train", "--iterations", "0"],
        ["bench", "eval", "--runs", "-1"],
        ["bench", "filter", "--filters", "nope"],
    ],
)
def test_argument_errors_are_one_line(argv, capsys):
    try:
        rc = cli.main(argv)
    except SystemExit as stop:  # argparse exits from inside the subcommand
        rc = stop.code
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1 and err.startswith("torchrl-maf"), err
