"""The evaluation protocol: partition, Wilson intervals, determinism, registry, result files."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule

from torchrl_maf.evaluation import (
    METHODS,
    OUTCOME_KEYS,
    EvaluationResult,
    evaluate,
    register_method,
    resolve_method,
    wilson_interval,
)
from torchrl_maf.evaluation.cli import main as evaluate_main
from torchrl_maf.planners import MVPPolicy, StraightLinePolicy


def straight(env):
    return StraightLinePolicy(config=env.config)


def mvp(env):
    return MVPPolicy(config=env.config)


@pytest.fixture(scope="module")
def mvp_result():
    return evaluate(mvp, preset="paper-n4", n_runs=6, seed=0, method="mvp")


def test_outcomes_partition_the_aircraft_runs(mvp_result):
    res = mvp_result
    assert set(res.counts) == set(OUTCOME_KEYS)
    assert sum(res.counts.values()) == res.n_runs * res.n_aircraft == 24
    assert sum(res.rates[k]["rate"] for k in OUTCOME_KEYS) == pytest.approx(1.0)
    assert res.rates["total_los"]["rate"] == pytest.approx(
        res.rates["aircraft_los"]["rate"] + res.rates["storm_los"]["rate"]
    )
    for r in res.rates.values():
        assert r["ci_low"] <= r["rate"] <= r["ci_high"]
    assert res.distance_ratio["n"] == res.counts["reached"]
    assert res.timing["decision_ms_mean"] > 0
    assert res.timing["decision_ms_p95"] >= 0


def test_wilson_interval_on_known_counts():
    lo, hi = wilson_interval(5, 100)
    assert (lo, hi) == pytest.approx((0.02154, 0.11175), abs=1e-4)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.27753, abs=1e-4)
    lo, hi = wilson_interval(82, 100)
    # by hand: centre 0.839208 / 1.038416, half 1.96 sqrt(0.001476 + 0.00009604) / 1.038416
    assert (lo, hi) == pytest.approx((0.73332, 0.88300), abs=1e-4)
    assert wilson_interval(10, 10)[1] == 1.0
    with pytest.raises(ValueError, match="k=11"):
        wilson_interval(11, 10)
    with pytest.raises(ValueError, match="n=0"):
        wilson_interval(0, 0)


def _json(res):
    return json.dumps(res.to_dict(timing=False), sort_keys=True)


def test_a_deterministic_policy_gives_identical_json_for_the_same_seed(mvp_result):
    again = evaluate(mvp, preset="paper-n4", n_runs=6, seed=0, method="mvp")
    assert _json(again) == _json(mvp_result)
    other = evaluate(mvp, preset="paper-n4", n_runs=6, seed=1, method="mvp")
    assert _json(other) != _json(mvp_result)


def test_a_small_mlp_policy_runs_deterministically():
    torch.manual_seed(0)
    from storm_airspace import obs_layout, preset_config

    dim = obs_layout(preset_config("paper-n4"))["active"].stop
    net = torch.nn.Sequential(
        torch.nn.Linear(dim, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1), torch.nn.Tanh()
    )
    policy = TensorDictModule(
        net, in_keys=[("agents", "observation")], out_keys=[("agents", "action")]
    )
    a = evaluate(policy, preset="paper-n4", n_runs=4, seed=0, method="mlp")
    b = evaluate(policy, preset="paper-n4", n_runs=4, seed=0, method="mlp")
    assert _json(a) == _json(b)
    assert a.method == "mlp"


def test_scenarios_depend_on_the_seed_only():
    # same seed: the same scenarios for every method and whatever the batching
    a = evaluate(straight, preset="paper-n4", n_runs=5, seed=3, record_runs=(0, 4))
    b = evaluate(mvp, preset="paper-n4", n_runs=5, seed=3, record_runs=(0, 4), max_batch=2)
    c = evaluate(straight, preset="paper-n4", n_runs=5, seed=3, max_batch=2)
    for run in ("0", "4"):
        ta, tb = a.extra["trajectories"][run], b.extra["trajectories"][run]
        assert ta["entry"] == tb["entry"] and ta["exit"] == tb["exit"]
        assert ta["storm_center"][0] == tb["storm_center"][0]
    assert a.counts == c.counts


def test_noise_level_is_recorded_and_changes_the_flights():
    a = evaluate(straight, preset="paper-n4", n_runs=4, seed=0)
    b = evaluate(straight, preset="paper-n4", n_runs=4, seed=0, sigma=0.5)
    assert a.sigma == 0.0 and b.sigma == 0.5 and b.config["sigma"] == 0.5
    assert a.distance_ratio["sd"] != b.distance_ratio["sd"]


def test_scenario_replay(tmp_path):
    scen = {
        "size_nm": [100, 100],
        "aircraft": [{"entry": [0, 50], "exit": [100, 50], "entry_step": 0}],
        "storms": [],
    }
    res = evaluate(straight, scenario=scen, n_runs=3, config={"max_steps": 150})
    assert res.counts["reached"] == 3
    assert res.scenario["aircraft"][0]["exit"] == [100.0, 50.0]
    assert res.distance_ratio["mean"] == pytest.approx(1.0, abs=0.02)


def test_bad_arguments_raise_clear_errors():
    with pytest.raises(ValueError, match="n_runs=0"):
        evaluate(straight, preset="paper-n4", n_runs=0)
    with pytest.raises(ValueError, match="sigma=-1"):
        evaluate(straight, preset="paper-n4", n_runs=1, sigma=-1)
    with pytest.raises(ValueError, match="unknown preset"):
        evaluate(straight, preset="paper-n5", n_runs=1)
    with pytest.raises(ValueError, match="policy=3"):
        evaluate(3, preset="paper-n4", n_runs=1)


def test_method_registry_resolves_and_rejects_names():
    assert {"straight", "mvp", "fmt"} <= set(METHODS)
    with pytest.raises(ValueError, match=r"unknown method 'nope'.*'fmt'.*'mvp'.*'straight'"):
        resolve_method("nope")
    with pytest.raises(ValueError, match="needs a name"):
        resolve_method("policy:")
    register_method("mvp-test", lambda env: MVPPolicy(config=env.config), overwrite=True)
    assert "mvp-test" in METHODS
    with pytest.raises(ValueError, match="already registered"):
        register_method("mvp-test", lambda env: None)
    with pytest.raises(ValueError, match="policy:"):
        register_method("policy:x", lambda env: None)
    METHODS.pop("mvp-test")


def test_evaluate_cli_writes_one_json_per_setting(tmp_path, capsys):
    rc = evaluate_main(
        [
            "--methods",
            "straight,mvp",
            "--presets",
            "paper-n4",
            "--sigma",
            "0,0.2",
            "--runs",
            "2",
            "--out",
            str(tmp_path),
        ]
    )
    assert rc == 0
    names = sorted(p.name for p in tmp_path.glob("*.json"))
    assert names == [
        "mvp__paper-n4__sigma0.2.json",
        "mvp__paper-n4__sigma0.json",
        "straight__paper-n4__sigma0.2.json",
        "straight__paper-n4__sigma0.json",
    ]
    res = EvaluationResult.load(tmp_path / "mvp__paper-n4__sigma0.2.json")
    assert res.method == "mvp" and res.sigma == 0.2 and res.n_runs == 2


def test_evaluate_cli_rejects_bad_method_names(tmp_path, capsys):
    rc = evaluate_main(["--methods", "straight,bogus", "--runs", "1", "--out", str(tmp_path)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "unknown method 'bogus'" in err and "straight" in err
    assert not list(tmp_path.glob("*.json"))


def test_evaluate_cli_reports_an_unknown_pretrained_policy(tmp_path, capsys):
    rc = evaluate_main(
        [
            "--methods",
            "policy:not-a-shipped-policy",
            "--presets",
            "paper-n4",
            "--runs",
            "1",
            "--out",
            str(tmp_path),
        ]
    )
    assert rc == 2
    assert "not-a-shipped-policy" in capsys.readouterr().err


def test_save_load_round_trip(tmp_path, mvp_result):
    path = mvp_result.save(tmp_path / "sub" / "r.json")
    back = EvaluationResult.load(path)
    assert back.to_dict() == json.loads(path.read_text())
    assert back.counts == mvp_result.counts
    assert back.rate("reached") == mvp_result.rate("reached")


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d.pop("counts"), "missing field"),
        (lambda d: d.update(format="something-else"), "not an evaluation result"),
        (lambda d: d["counts"].update(reached=d["counts"]["reached"] + 1), "sum to"),
        (lambda d: d["counts"].update(reached=-1), "integer >= 0"),
        (lambda d: d["rates"]["reached"].update(rate=1.5), "rates"),
        (lambda d: d["config"].update(n_aircraft="x"), "bad 'config'"),
        (lambda d: d.update(format_version=99), "format_version"),
        # numbers that contradict each other: a tampered rate must not reach a table
        (lambda d: d["rates"]["reached"].update(rate=0.99), r"rates\['reached'\]\['rate'\]"),
        (lambda d: d["rates"]["total_los"].update(rate=0.0), "aircraft_los \\+ storm_los"),
        (lambda d: d["rates"]["timeout"].update(ci_high=1.0), r"\['ci_high'\].*Wilson"),
        (lambda d: d["rates"].update(bogus=d["rates"]["reached"]), "unknown key 'bogus'"),
        (lambda d: d.update(n_aircraft=6, n_runs=4), "config.n_aircraft"),
        (lambda d: d.update(sigma=0.5), "config.sigma"),
        (lambda d: d["distance_ratio"].update(n=d["distance_ratio"]["n"] + 1), "reached"),
        (lambda d: d.update(steps=10**6), "steps"),
    ],
)
def test_bad_result_files_raise_clear_errors(tmp_path, mvp_result, mutate, message):
    d = mvp_result.to_dict()
    mutate(d)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    with pytest.raises(ValueError, match=message) as err:
        EvaluationResult.load(path)
    assert "bad.json" in str(err.value) and "\n" not in str(err.value)


def test_a_rate_in_a_tampered_file_is_refused_and_rounded_rates_pass(tmp_path, mvp_result):
    d = mvp_result.to_dict()
    reached = d["counts"]["reached"]
    n = d["n_runs"] * d["n_aircraft"]
    # another writer rounding to 0.1 % is fine
    for r in d["rates"].values():
        r.update({k: round(v, 3) for k, v in r.items()})
    path = tmp_path / "rounded.json"
    path.write_text(json.dumps(d))
    assert EvaluationResult.load(path).counts["reached"] == reached
    # a goal reach its own counts contradict is not
    d["rates"]["reached"]["rate"] = min(1.0, reached / n + 0.01)
    path.write_text(json.dumps(d))
    with pytest.raises(ValueError, match=rf"rounded.json.*rates\['reached'\].*{reached} of {n}"):
        EvaluationResult.load(path)


def test_committed_result_files_pass_the_consistency_checks():
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent / "docs" / "results"
    files = []
    for f in sorted(root.rglob("*.json")):
        d = json.loads(f.read_text())
        if isinstance(d, dict) and d.get("format") == "torchrl-maf/evaluation":
            files.append(f)
    assert len(files) > 10, root
    for f in files:
        EvaluationResult.load(f)


def test_a_lambda_policy_gets_a_readable_method_label():
    res = evaluate(lambda env: straight(env), preset="paper-n4", n_runs=1, record_runs=())
    assert res.method == "policy"
    assert evaluate(straight, preset="paper-n4", n_runs=1, record_runs=()).method == "straight"
    from storm_airspace import preset_config

    planner = StraightLinePolicy(config=preset_config("paper-n4"))
    assert evaluate(planner, preset="paper-n4", n_runs=1).method == "StraightLinePolicy"


def test_unreadable_result_files_raise_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        EvaluationResult.load(tmp_path / "missing.json")
    p = tmp_path / "broken.json"
    p.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        EvaluationResult.load(p)
    p.write_text("[1, 2]")
    with pytest.raises(ValueError, match="expected a JSON object"):
        EvaluationResult.load(p)


def test_planner_statistics_travel_into_the_result():
    from torchrl_maf.planners import FMTPolicy

    res = evaluate(
        lambda env: FMTPolicy(env=env, n_samples=200),
        preset="paper-n4",
        n_runs=2,
        seed=0,
        method="fmt",
    )
    p = res.timing["policy"]
    assert p["plans"] >= 8 and p["plan_time_ms_mean"] > 0
    assert np.isfinite(p["plan_time_ms_p95"])
