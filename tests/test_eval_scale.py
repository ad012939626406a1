"""Evaluation at any size: chunks by default, compact per-run data, a
progress bar on request, one-line refusals of what the machine cannot hold, and result files
read within limits (size before reading, nesting before parsing)."""

from __future__ import annotations

import json
import tracemalloc

import pytest
from storm_airspace import PRESETS, preset_config

from torchrl_maf.evaluation import EvaluationResult, evaluate, protocol, resolve_method
from torchrl_maf.evaluation.cli import _runs
from torchrl_maf.evaluation.cli import main as evaluate_main
from torchrl_maf.evaluation.report import main as report_main

#: a small setting: 2 aircraft of paper-n4's family fly fast and need little memory
SMALL = {"preset": "paper-n4", "config": {"n_aircraft": 2}}


def _json(res) -> str:
    return json.dumps(res.to_dict(timing=False), sort_keys=True)


def _one_line(err: str) -> str:
    err = err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def _chunk_of(monkeypatch, runs: int, n_aircraft: int = 2, n_storms: int = 3) -> None:
    """Make the default chunk ``runs`` runs of this size (the real one is thousands)."""
    monkeypatch.setattr(
        protocol, "DEFAULT_CHUNK_BYTES", runs * protocol.run_bytes(n_aircraft, n_storms)
    )


# ------------------------------------------------------------------------ default chunks
def test_default_chunk_sizes_keep_every_published_evaluation_in_one_batch():
    assert protocol.default_max_batch(preset_config("paper-n8")) == 4596
    assert protocol.default_max_batch(preset_config("scale-600")) == 476
    # the published results fly at most 300 runs: one batch, the numbers of before chunking
    assert min(protocol.default_max_batch(preset_config(p)) for p in PRESETS) >= 300
    plan = protocol.plan_evaluation(preset="paper-n8", n_runs=10_000)
    assert (plan.chunk, plan.chunks, plan.workers) == (4596, 3, 1)
    # with workers, a share each where that is smaller than the default chunk
    plan = protocol.plan_evaluation(preset="paper-n8", n_runs=10, workers=2)
    assert (plan.chunk, plan.chunks, plan.workers) == (5, 2, 2)


def test_default_chunking_is_the_result_of_that_max_batch(monkeypatch):
    straight = resolve_method("straight")
    kw = {**SMALL, "n_runs": 7, "seed": 3, "record_runs": (0, 5)}
    one_batch = {s: evaluate(straight, sigma=s, **kw) for s in (0.0, 0.3)}
    _chunk_of(monkeypatch, 3)
    assert protocol.default_max_batch(protocol.make_config(SMALL["config"], preset="paper-n4")) == 3
    chunked = {s: evaluate(straight, sigma=s, **kw) for s in (0.0, 0.3)}
    # sigma 0: nothing random but the scenarios, which never depend on the chunking
    assert _json(chunked[0.0]) == _json(one_batch[0.0])
    # sigma > 0: the noise of a chunk starts at its first run, so the default chunking is
    # exactly max_batch=3 (the module docstring of protocol.py)
    assert _json(chunked[0.3]) == _json(evaluate(straight, sigma=0.3, max_batch=3, **kw))
    assert len(chunked[0.0].extra["outcomes"]) == 7


def test_memory_does_not_grow_with_the_runs(monkeypatch):
    # 100-run chunks: 2 and 20 of them. Without chunks the 1800 more runs took about 8 MB
    # more (tracemalloc sees numpy's arrays); the result keeps about 30 bytes a run of this
    # size (an outcome string shared between runs, a return, 2 ratios, 2 heading changes)
    _chunk_of(monkeypatch, 100)
    straight = resolve_method("straight")
    evaluate(straight, **SMALL, n_runs=4, record_runs=())  # imports, caches, compiled kernels
    peaks = {}
    for n in (200, 2000):
        tracemalloc.start()
        try:
            res = evaluate(straight, **SMALL, n_runs=n, seed=0, record_runs=())
            peaks[n] = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert sum(res.counts.values()) == 2 * n
    assert peaks[2000] - peaks[200] < 2**20, peaks
    assert protocol.kept_bytes(2) == 160  # what the estimate allows a run of 2 aircraft


def test_pool_hands_out_a_bounded_window_and_merges_in_order():
    # 9 chunks for 2 workers: more than the window of 4 handed out ahead
    kw = {**SMALL, "n_runs": 9, "max_batch": 1, "seed": 1, "sigma": 0.4, "record_runs": (0, 8)}
    one = evaluate(resolve_method("straight"), **kw)
    two = evaluate(resolve_method("straight"), workers=2, **kw)
    assert _json(two) == _json(one) and two.timing["workers"] == 2


# ------------------------------------------------------------------------ refusals
@pytest.fixture
def machine_of_8_gb(monkeypatch):
    """The refusals compare with the memory available: fix it, whatever this machine has."""
    monkeypatch.setattr(protocol, "available_memory", lambda: 8 * 10**9)


@pytest.mark.parametrize(
    "args, words",
    [
        (["--set", "n_aircraft=20000"], ["20000 aircraft", "100 GB", "8 GB", "fewer aircraft"]),
        (["--runs", "1e12"], ["1000000000000 runs", "TB", "8 GB", "fewer runs"]),
        (["--runs", "1e300"], ["1e300 runs", "about 1e302 bytes", "fewer runs"]),
        (["--runs", "9" * 4000], ["1e4000 runs", "fewer runs"]),  # past float and repr
        (["--runs", "200000", "--max-batch", "200000"], ["smaller max_batch", "8 GB"]),
        (["--runs", "1e7", "--presets", "paper-n8"], ["result file", "64 MiB", "at most"]),
        (["--runs", "1.5"], ["--runs='1.5'"]),
    ],
)
def test_requests_the_machine_cannot_hold_are_one_line(
    args, words, machine_of_8_gb, capsys, tmp_path
):
    out = tmp_path / "out"
    rc = evaluate_main(["--methods", "straight", *args, "--out", str(out)])
    err = _one_line(capsys.readouterr().err)
    assert rc == 2, err
    for w in words:
        assert w in err, err
    assert not out.exists()  # refused before any run


def test_the_library_refuses_before_building_anything(machine_of_8_gb):
    with pytest.raises(ValueError, match=r"20000 aircraft.*more than the 8 GB") as err:
        evaluate(resolve_method("straight"), preset="paper-n4", config={"n_aircraft": 20000})
    assert len(str(err.value).splitlines()) == 1
    # check_memory=False flies anyway (here a request that fits, to stay fast)
    assert evaluate(resolve_method("straight"), **SMALL, n_runs=1, check_memory=False).n_runs == 1


def test_runs_may_be_written_in_scientific_notation():
    assert _runs("1e6") == 1_000_000 and _runs("1_000") == 1000 and _runs("12") == 12
    for bad in ("1.5", "inf", "nan", "x"):
        with pytest.raises(ValueError, match="--runs"):
            _runs(bad)


# ------------------------------------------------------------------------ progress
def test_the_progress_bar_shows_when_asked(capsys, tmp_path):
    argv = ["--methods", "straight", "--presets", "paper-n4", "--runs", "3", "--record-runs", ""]
    assert evaluate_main([*argv, "--out", str(tmp_path / "a"), "--progress"]) == 0
    err = capsys.readouterr().err
    assert "straight" in err and "3/3" in err and "run" in err, err
    # stderr is no terminal here: no bar by default, none with --no-progress
    assert evaluate_main([*argv, "--out", str(tmp_path / "b")]) == 0
    assert capsys.readouterr().err == ""
    assert evaluate_main([*argv, "--out", str(tmp_path / "c"), "--no-progress"]) == 0
    assert capsys.readouterr().err == ""
    a = EvaluationResult.load(tmp_path / "a" / "straight__paper-n4__sigma0.json")
    b = EvaluationResult.load(tmp_path / "b" / "straight__paper-n4__sigma0.json")
    assert _json(a) == _json(b)


# ------------------------------------------------------------------------ result files
def test_saving_writes_what_json_dumps_writes(tmp_path):
    res = evaluate(resolve_method("mvp"), **SMALL, n_runs=5, record_runs=(1,))
    d = res.to_dict()
    assert protocol._dumps(d) == json.dumps(d, indent=1)
    path = res.save(tmp_path / "r.json")
    assert path.read_text() == json.dumps(d, indent=1) + "\n"
    assert EvaluationResult.load(path).extra["outcomes"] == res.extra["outcomes"]


def _report(tmp_path, capsys, *inputs) -> tuple[int, str]:
    rc = report_main([*map(str, inputs), "--out", str(tmp_path / "r.md"), "--no-figures"])
    return rc, _one_line(capsys.readouterr().err)


def test_a_deeply_nested_result_file_is_one_line(tmp_path, capsys):
    f = tmp_path / "deep.json"
    f.write_text("[" * 100_000 + "]" * 100_000)  # json.loads: RecursionError
    with pytest.raises(ValueError, match="deep.json.*not valid JSON.*levels of nested") as err:
        EvaluationResult.load(f)
    assert len(str(err.value).splitlines()) == 1
    rc, err = _report(tmp_path, capsys, f)
    assert rc == 2 and "deep.json" in err and "nested" in err, err


def test_a_huge_result_file_is_refused_before_reading(tmp_path, capsys):
    f = tmp_path / "huge.json"
    with f.open("wb") as fh:  # sparse: 190 MB on paper, nothing on disk
        fh.truncate(190 * 2**20)
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match=r"huge.json' is 190 MiB; the limit is 64 MiB"):
            EvaluationResult.load(f)
        assert tracemalloc.get_traced_memory()[1] < 2**20  # nothing of it was read
    finally:
        tracemalloc.stop()
    rc, err = _report(tmp_path, capsys, f)
    assert rc == 2 and "huge.json" in err and "64 MiB" in err, err


def test_the_intro_file_of_a_report_is_read_within_the_limit(tmp_path, capsys):
    res = evaluate(resolve_method("straight"), **SMALL, n_runs=2, record_runs=())
    res.save(tmp_path / "in" / "straight.json")
    intro = tmp_path / "intro.md"
    with intro.open("wb") as fh:
        fh.truncate(17 * 2**20)
    rc, err = _report(tmp_path, capsys, tmp_path / "in", "--intro-file", intro)
    assert rc == 2 and "--intro-file" in err and "16 MiB" in err, err
    rc, err = _report(tmp_path, capsys, tmp_path / "in", "--intro-file", tmp_path / "none.md")
    assert rc == 2 and "none.md' does not exist" in err, err
