"""Time to quality: the first periodic evaluation at ``eval.target_reach``.

The hit is the first evaluation at or above the target (from a progress.csv or in a run), a
bad target is one line before any frame, a resumed run keeps its first hit, and with the key
null a run logs exactly the columns it logged before.
"""

from __future__ import annotations

import csv
import math

import pytest
from conftest import TINY_TRAIN
from hydra import compose, initialize_config_dir
from torchrl_maf_recipes.train import CONF, main, run

from torchrl_maf.bench.ttq import main as bench_ttq
from torchrl_maf.policies import load_policy
from torchrl_maf.training import check_train_config, load_checkpoint, read_progress
from torchrl_maf.training.ttq import (
    TTQ_COLUMNS,
    check_target_reach,
    first_hit,
    read_time_to_quality,
    resolve_target,
)

TINY = [*TINY_TRAIN, "algorithm=iddpg_lag", "eval.every=1"]


def _cfg(*overrides):
    keys = {o.split("=")[0] for o in overrides}
    tiny = [o for o in TINY if o.split("=")[0] not in keys]
    with initialize_config_dir(config_dir=CONF, version_base=None):
        return compose("train", overrides=[*tiny, *overrides])


def _write_progress(folder, reaches):
    """A synthetic progress.csv: evaluations every other iteration (None: none that row)."""
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "progress.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["iteration", "frames", "wall_s", "reached", "eval_reached"])
        for i, r in enumerate(reaches, 1):
            w.writerow([i, 2400 * i, 3.0 * i, 0.5, "" if r is None else r])
    return folder


def test_the_hit_is_the_first_evaluation_at_or_above_the_target(tmp_path):
    run_dir = _write_progress(tmp_path / "run", [None, 0.5, None, 0.75, None, 0.9, None, 0.75])
    hit = read_time_to_quality(run_dir, 0.75)  # equal counts: "at or above"
    assert hit["iteration"] == 4 and hit["frames"] == 4 * 2400
    assert hit["minutes"] == pytest.approx(12.0 / 60, abs=1e-3)
    assert hit["eval_reached"] == 0.75 and hit["evaluations"] == 4 and hit["iterations"] == 8
    assert read_time_to_quality(run_dir, 0.8)["iteration"] == 6
    missed = read_time_to_quality(run_dir, 0.95)
    assert missed["iteration"] is None and missed["target"] == 0.95
    # the training column ``reached`` (the exploring batch) never counts, NaN cells are skipped
    assert first_hit(read_progress(run_dir), 0.0)["iteration"] == 2
    assert (
        first_hit([{"iteration": 1, "frames": 1, "wall_s": 1.0, "eval_reached": math.nan}], 0)
        is None
    )


def test_bench_ttq_reads_a_finished_run(tmp_path, capsys):
    run_dir = _write_progress(tmp_path / "run", [None, 0.5, None, 0.9])
    (run_dir / "config.yaml").write_text(
        "env: {preset: paper-n4, n_aircraft: null, overrides: {}}\neval: {runs: 2, seed: 5}\n"
    )
    assert bench_ttq([str(run_dir), "--target", "0.6"]) == 0
    out = capsys.readouterr().out
    assert "iteration 4, 9600 env frames, 0.20 min" in out
    assert bench_ttq([str(run_dir), "--target", "straight+maf"]) == 0  # flown on 2 of seed 5
    assert "straight+maf on each run's evaluation scenarios" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        bench_ttq([str(run_dir), "--target", "2"])
    assert "--target=2.0 is invalid" in capsys.readouterr().err
    copy = tmp_path / "iddpg_progress.csv"  # a renamed copy: a rate only
    copy.write_text((run_dir / "progress.csv").read_text())
    assert bench_ttq([str(copy), "--target", "0.9"]) == 0
    assert "iteration 4, 9600 env frames" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        bench_ttq([str(copy), "--target", "straight+maf"])
    assert "needs its config.yaml" in capsys.readouterr().err


@pytest.mark.parametrize(
    "value, words",
    [
        ("1.5", "expected null, a goal-reach rate in [0, 1]"),
        ("-0.1", "expected null, a goal-reach rate in [0, 1]"),
        ("true", "expected null, a goal-reach rate in [0, 1]"),
        ("straight+nofilter", "unknown filter 'nofilter'"),
        ("nomethod", "unknown method 'nomethod'"),
    ],
)
def test_a_bad_target_is_one_line(value, words, capsys):
    with pytest.raises(ValueError, match="eval.target_reach=") as err:
        check_train_config(_cfg(f"eval.target_reach={value}"))
    assert words in str(err.value) and "\n" not in str(err.value)
    assert main([*TINY, f"eval.target_reach={value}"]) == 2  # before any frame
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "eval.target_reach=" in lines[0]


def test_a_target_needs_periodic_evaluations():
    with pytest.raises(ValueError, match=r"needs periodic evaluations: eval.every=0"):
        check_train_config(_cfg("eval.target_reach=0.5", "eval.every=0"))
    check_target_reach(None)
    check_target_reach(0)
    check_target_reach("straight+maf")


def test_a_method_target_is_its_reach_on_the_periodic_scenarios():
    cfg = _cfg()
    from torchrl_maf.training import env_config

    rate = resolve_target("straight+maf", config=env_config(cfg), runs=2, seed=1000)
    assert 0.0 <= rate <= 1.0 and (rate * 2 * 4) == int(rate * 2 * 4)  # a count over 8 aircraft
    assert resolve_target(0.25, config=None, runs=2, seed=0) == 0.25
    assert resolve_target(None, config=None, runs=2, seed=0) is None


def test_a_tiny_run_records_the_first_periodic_evaluation(tmp_path, capsys):
    d = tmp_path / "run"
    run(_cfg("eval.target_reach=0.0"), run_dir=d)
    out = capsys.readouterr().out
    assert "time to quality: target goal reach 0.000" in out
    assert out.count("first reached at iteration 1,") == 2  # when it happens, and at the end
    rows = read_progress(d)
    assert rows[0]["ttq_iteration"] == 1 and rows[0]["ttq_frames"] == rows[0]["frames"]
    assert rows[0]["ttq_minutes"] == pytest.approx(rows[0]["wall_s"] / 60, abs=1e-3)
    assert all(math.isnan(r["ttq_iteration"]) for r in rows[1:])  # the first hit only
    info = load_policy(d / "policy.pt").info["time_to_quality"]
    assert info["iteration"] == 1 and info["target"] == 0.0 and info["label"] == ""
    assert load_checkpoint(d)["time_to_quality"]["iteration"] == 1


def test_an_unreached_target_is_said_so(tmp_path, capsys):
    d = tmp_path / "run"
    run(_cfg("eval.target_reach=1.0"), run_dir=d)
    if read_progress(d)[0]["eval_reached"] >= 1.0:  # pragma: no cover - a perfect policy
        pytest.skip("the tiny policy reached every exit")
    assert "not reached by any periodic evaluation" in capsys.readouterr().out
    assert not set(TTQ_COLUMNS) & set(read_progress(d)[0])
    info = load_policy(d / "policy.pt").info["time_to_quality"]
    assert info["iteration"] is None and info["target"] == 1.0
    assert "time_to_quality" not in load_checkpoint(d)


def test_with_the_key_null_nothing_changes(tmp_path):
    d = tmp_path / "run"
    run(_cfg(), run_dir=d)
    assert not any(k.startswith("ttq_") for k in read_progress(d)[0])
    assert "time_to_quality" not in load_policy(d / "policy.pt").info
    assert "time_to_quality" not in load_checkpoint(d)


def test_a_resumed_run_keeps_the_first_hit(tmp_path, capsys):
    d = tmp_path / "run"
    run(_cfg("eval.target_reach=0.0", "schedule.iterations=3", "stop_after=1"), run_dir=d)
    assert load_checkpoint(d)["time_to_quality"]["iteration"] == 1
    capsys.readouterr()
    assert main([f"resume={d}"]) == 0
    out = capsys.readouterr().out
    assert "first reached at iteration 1," in out  # said at the resume, not hit again
    rows = read_progress(d)
    assert [r["iteration"] for r in rows] == [1, 2, 3]
    assert rows[0]["ttq_iteration"] == 1
    assert all(math.isnan(r["ttq_iteration"]) for r in rows[1:])  # iteration 2 evaluated too
    assert not math.isnan(rows[1]["eval_reached"])
    assert load_policy(d / "policy.pt").info["time_to_quality"]["iteration"] == 1
    assert load_checkpoint(d)["time_to_quality"]["iteration"] == 1
