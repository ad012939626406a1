"""evaluate(workers=N): the chunks flown in processes give the result of one process."""

from __future__ import annotations

import json

import pytest

from torchrl_maf.evaluation import EvaluationResult, evaluate, protocol, resolve_method
from torchrl_maf.evaluation.cli import main as evaluate_main


def _json(res):
    return json.dumps(res.to_dict(timing=False), sort_keys=True)


def _run(method, sigma, **kw):
    kw = {"n_runs": 6, "max_batch": 3, "record_runs": (0, 4), **kw}
    return evaluate(
        resolve_method(method), preset="paper-n4", seed=0, sigma=sigma, method=method, **kw
    )


@pytest.mark.parametrize("method", ["straight", "policy:iddpg_maf"])
@pytest.mark.parametrize("sigma", [0.0, 0.5])
def test_two_workers_give_the_result_of_one(method, sigma):
    one = _run(method, sigma)
    two = _run(method, sigma, workers=2)
    assert _json(two) == _json(one)  # counts, rates, episodes, ratio, reward, trajectories
    assert set(two.extra["trajectories"]) == {"0", "4"}  # one from each chunk
    assert one.timing["workers"] == 1 and two.timing["workers"] == 2
    assert two.timing["torch_threads"] == 1


def test_without_max_batch_each_worker_gets_a_chunk():
    # max_batch None and workers 2: chunks of ceil(5 / 2) = 3, the result of max_batch=3
    two = _run("straight", 0.5, n_runs=5, max_batch=None, workers=2)
    assert two.timing["workers"] == 2
    assert _json(two) == _json(_run("straight", 0.5, n_runs=5, max_batch=3))
    # more workers than chunks: only as many processes as chunks
    assert _run("straight", 0.0, n_runs=4, max_batch=4, workers=3).timing["workers"] == 1


def _but_reward(res):
    d = res.to_dict(timing=False)
    return json.dumps({k: v for k, v in d.items() if k != "reward"}, sort_keys=True)


def test_what_holds_across_chunk_sizes():
    # scenarios never depend on the chunking; at sigma 0 nothing else is random and these
    # policies fly the same whatever the batch (trajectories, counts, ratios), but the
    # return of a run is a float32 mean over aircraft whose rounding depends on the batch
    # shape (policy:iddpg_maf at max_batch 1: the 7th digit); at sigma > 0 the noise
    # stream of a chunk starts at its first run, so another chunk size flies other noise
    for method in ("straight", "policy:iddpg_maf"):
        sizes = [_run(method, 0.0, n_runs=4, max_batch=b, record_runs=(0, 3)) for b in (1, 2, None)]
        assert len({_but_reward(r) for r in sizes}) == 1, method
        assert len({_json(r) for r in sizes[1:]}) == 1, method  # batches 2 and 4: exact
        for r in sizes:
            assert r.reward["mean"] == pytest.approx(sizes[-1].reward["mean"], rel=1e-6)
    noisy = [_run("straight", 0.5, max_batch=b) for b in (2, 3)]
    a, b = (r.extra["trajectories"] for r in noisy)
    for run in ("0", "4"):
        assert a[run]["entry"] == b[run]["entry"] and a[run]["exit"] == b[run]["exit"]
    assert a["4"]["pos"] != b["4"]["pos"]
    assert _json(noisy[0]) != _json(noisy[1])


def test_spawn_sends_a_module_level_factory_and_refuses_a_closure(monkeypatch):
    monkeypatch.setattr(protocol, "_START_METHOD", "spawn")
    with pytest.raises(
        ValueError, match=r"policy <function .*<lambda> at \S+> cannot be sent"
    ) as err:
        evaluate(lambda env: None, preset="paper-n4", n_runs=2, workers=2)
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match=r"policy 'policy:iddpg_maf' cannot be sent"):
        evaluate(resolve_method("policy:iddpg_maf"), preset="paper-n4", n_runs=2, workers=2)
    one = _run("straight", 0.5, n_runs=2, max_batch=1, record_runs=(1,))
    two = _run("straight", 0.5, n_runs=2, max_batch=1, record_runs=(1,), workers=2)
    assert _json(two) == _json(one)


@pytest.mark.parametrize("bad", [0, -1, 1.5, "2", True, None])
def test_bad_workers_raise_one_line(bad):
    with pytest.raises(ValueError, match=rf"workers={bad!r} is invalid: expected an integer >= 1"):
        evaluate(resolve_method("straight"), preset="paper-n4", n_runs=2, workers=bad)


def test_workers_with_env_or_a_gpu_device_are_refused():
    from torchrl_maf.envs import StormAirspaceEnv

    env = StormAirspaceEnv(num_envs=2, n_aircraft=3, seed=0)
    with pytest.raises(ValueError, match="workers=2: env= flies one env"):
        evaluate(resolve_method("straight"), env=env, workers=2)
    with pytest.raises(ValueError, match="CPU only"):
        evaluate(resolve_method("straight"), preset="paper-n4", n_runs=2, workers=2, device="cuda")


def test_old_result_files_without_workers_load_and_a_bad_count_is_refused(tmp_path):
    res = _run("straight", 0.0, n_runs=2, max_batch=None, record_runs=())
    d = res.to_dict()
    d["timing"].pop("workers")
    assert EvaluationResult.from_dict(d).timing.get("workers") is None
    d["timing"]["workers"] = 0
    with pytest.raises(ValueError, match=r"timing\['workers'\]=0 is not an integer >= 1"):
        EvaluationResult.from_dict(d)


def test_cli_workers(tmp_path, capsys):
    args = ["--methods", "straight", "--presets", "paper-n4", "--runs", "4", "--sigma", "0.5"]
    assert evaluate_main([*args, "--out", str(tmp_path / "a"), "--max-batch", "2"]) == 0
    assert evaluate_main([*args, "--out", str(tmp_path / "b"), "--workers", "2"]) == 0
    name = "straight__paper-n4__sigma0.5.json"
    a = EvaluationResult.load(tmp_path / "a" / name)
    b = EvaluationResult.load(tmp_path / "b" / name)
    assert _json(a) == _json(b) and b.timing["workers"] == 2
    capsys.readouterr()
    for bad in ("0", "two"):
        assert evaluate_main([*args, "--out", str(tmp_path / "c"), "--workers", bad]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"--workers={bad!r} is invalid" in err
    assert not (tmp_path / "c").exists()
