"""Crash safety of ``torchrl-maf train``: safe checkpoint loading, resume, run folders.

A checkpoint is read with weights-only unpickling and checked; a resumed run continues in its
own folder with its stored config; a killed run resumes to the same parameters as a run that
was never interrupted; run folders are unique and held by one process at a time.
"""

from __future__ import annotations

import csv
import hashlib
import json
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

import pytest
import torch
from conftest import TINY_TRAIN
from hydra import compose, initialize_config_dir
from torchrl_maf_recipes.train import CONF, main, run

from torchrl_maf.training import load_checkpoint, read_progress
from torchrl_maf.training.checkpoint import (
    CHECKPOINT_FORMAT,
    claim_run_dir,
    new_run_dir,
    remove_stale_tmp,
    resume_config,
    save_checkpoint,
    save_training_checkpoint,
)
from torchrl_maf.training.logging import _DropStorageInit

TINY = [*TINY_TRAIN, "algorithm=iddpg_lag"]
ASSETS = Path(__file__).resolve().parent.parent / "torchrl_maf" / "assets"


def _cfg(*overrides):
    keys = {o.split("=")[0] for o in overrides}
    tiny = [o for o in TINY if o.split("=")[0] not in keys]  # a group may be given once
    with initialize_config_dir(config_dir=CONF, version_base=None):
        return compose("train", overrides=[*tiny, *overrides])


def _snapshot(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` with a hash of its bytes."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A finished tiny run (2 iterations, buffer saved) to copy and damage."""
    d = tmp_path_factory.mktemp("trained") / "run"
    run(_cfg("checkpoint.save_buffer=true"), run_dir=d)
    return d


@pytest.fixture
def run_copy(trained, tmp_path) -> Path:
    d = tmp_path / "run"
    shutil.copytree(trained, d)
    return d


class _Payload:
    """Unpickling this runs ``open(marker, "w")``: it creates the marker file."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _damage(kind: str, good: dict, path: Path) -> None:
    if kind == "truncated":
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "random bytes":
        path.write_bytes(os.urandom(4096))
    elif kind == "json":
        path.write_text(json.dumps({"format": CHECKPOINT_FORMAT, "loss": {}}))
    elif kind == "mafnet checkpoint":
        shutil.copy(ASSETS / "mafnet_default.pt", path)
    elif kind == "policy file":
        shutil.copy(path.parent / "policy.pt", path)
    elif kind == "missing key":
        save_checkpoint(path, {k: v for k, v in good.items() if k != "opt_actor"})
    elif kind == "other format version":
        save_checkpoint(path, {**good, "format_version": 99})
    elif kind == "older checkpoint":  # before format 1: no marker, numpy's RNG state as is
        import numpy as np

        state = {k: v for k, v in good.items() if k not in ("format", "format_version")}
        state["rng"] = {**good["rng"], "numpy": np.random.get_state()}
        save_checkpoint(path, state)
    elif kind == "damaged state":  # a valid file whose weights do not fit the networks
        save_checkpoint(path, {**good, "loss": {"nonsense": torch.zeros(3)}})
    else:
        raise AssertionError(kind)


BROKEN = {
    "truncated": "truncated",
    "empty": "empty",
    "random bytes": "not a torch.save file|truncated",
    "json": "not a torch.save file",
    "mafnet checkpoint": "MAF-Net filter checkpoint",
    "policy file": "is not a torchrl-maf training checkpoint",
    "missing key": "lacks \\['opt_actor'\\]",
    "other format version": "format_version 99",
    "older checkpoint": "could run code",
    "damaged state": "does not fit",
}


@pytest.mark.parametrize("kind", list(BROKEN))
def test_broken_or_foreign_checkpoint_is_one_line_and_touches_nothing(kind, run_copy, capsys):
    ck = run_copy / "checkpoint.pt"
    good = torch.load(ck, weights_only=True)
    _damage(kind, good, ck)
    before = _snapshot(run_copy)
    assert main([f"resume={run_copy}", "progress_bar=false"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert str(ck) in err and err.startswith("torchrl-maf train: ")
    assert re.search(BROKEN[kind], err), err
    assert _snapshot(run_copy) == before  # nothing lost, overwritten or added


def test_pickle_payload_in_a_checkpoint_is_not_run(run_copy, tmp_path, capsys):
    good = torch.load(run_copy / "checkpoint.pt", weights_only=True)
    # the payload really runs when unpickled without weights_only ...
    probe = tmp_path / "probe.pt"
    torch.save({**good, "loss": _Payload(tmp_path / "probe_marker")}, probe)
    torch.load(probe, weights_only=False)
    assert (tmp_path / "probe_marker").exists()
    # ... and resuming a checkpoint that carries it neither runs it nor writes anything
    marker = tmp_path / "marker"
    torch.save({**good, "loss": _Payload(marker)}, run_copy / "checkpoint.pt")
    before = _snapshot(run_copy)
    assert main([f"resume={run_copy / 'checkpoint.pt'}", "progress_bar=false"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "could run code" in err
    assert str(run_copy / "checkpoint.pt") in err
    assert not marker.exists()
    assert _snapshot(run_copy) == before
    with pytest.raises(ValueError, match="could run code"):
        load_checkpoint(run_copy)


def test_a_checkpoint_holds_only_what_safe_loading_reads(trained, tmp_path):
    ck = torch.load(trained / "checkpoint.pt", weights_only=True)  # would raise otherwise
    assert ck["format"] == CHECKPOINT_FORMAT and ck["buffer"] is not None
    assert isinstance(ck["rng"]["numpy"]["key"], torch.Tensor)
    assert ck["rng"]["sim"]["bit_generator"] == "PCG64"  # 128-bit python ints load as is
    with pytest.raises(TypeError, match=r"\['rng'\]\['numpy'\] is a ndarray"):
        import numpy as np

        save_training_checkpoint(tmp_path / "x.pt", {**ck, "rng": {"numpy": np.zeros(2)}})
    assert not (tmp_path / "x.pt").exists()


@pytest.mark.parametrize(
    "override, key",
    [
        ("seed=5", "seed: 0 -> 5"),
        ("schedule.lr_actor=0.01", "schedule.lr_actor: 0.001 -> 0.01"),
        ("algorithm=iddpg", "algorithm.name: 'iddpg_lag' -> 'iddpg'"),
        ("env.n_aircraft=3", "env.n_aircraft: None -> 3"),
        ("+env.overrides.sigma=0.2", "env.overrides.sigma: (absent) -> 0.2"),
    ],
)
def test_resume_refuses_other_settings_naming_the_key(override, key, run_copy, capsys):
    before = _snapshot(run_copy)
    assert main([f"resume={run_copy}", override]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and key in err, err
    assert _snapshot(run_copy) == before
    with pytest.raises(ValueError, match=key.replace("(", r"\(").replace(")", r"\)")):
        run(_cfg(f"resume={run_copy}", override))  # the API compares the whole config


def test_resume_keeps_the_stored_config_and_takes_only_allowed_overrides():
    stored = {"seed": 3, "eval": {"every": 5, "final_runs": 7}, "stop_after": 1, "resume": None}
    current = {"seed": 0, "eval": {"every": 20, "final_runs": 100}, "stop_after": None}
    current["resume"] = "runs/x"
    # command line `resume=runs/x eval.every=2`: the rest is the stored run's
    now = {**current, "eval": {"every": 2, "final_runs": 100}}
    out = resume_config(stored, now, changed=["resume", "eval.every"])
    assert out == {
        "seed": 3,
        "eval": {"every": 2, "final_runs": 7},
        "stop_after": None,
        "resume": "runs/x",
    }
    with pytest.raises(ValueError, match="seed: 3 -> 0"):
        resume_config(stored, current, changed=["seed"])
    # keys the stored config has no place for (added to the recipe later): today's default
    assert resume_config(stored, {**current, "new_key": 1}, changed=[])["new_key"] == 1


def test_killed_run_resumes_to_the_uninterrupted_result(tmp_path, capsys):
    """SIGKILL a training process after its first checkpoint, resume it, and get the same
    parameters, optimiser states and log rows as a run that was never interrupted."""
    common = [
        *TINY,
        "schedule.iterations=6",
        "schedule.n_envs=4",  # iterations long enough to stop the process between two
        "checkpoint.every=2",
        "checkpoint.save_buffer=true",
        "eval.every=2",  # evaluation columns appear mid-run: the CSV header widens
        "logger.backend=csv",
    ]
    d = tmp_path / "killed"
    code = "import sys; from torchrl_maf_recipes.train import main; sys.exit(main(sys.argv[1:]))"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.Popen(
        [sys.executable, "-c", code, *common, f"run_dir={d}"],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.time() + 120
        while _rows(d) < 3:  # iteration 3 logged, its checkpoint (at 4) not yet written
            assert proc.poll() is None and time.time() < deadline, "the run did not progress"
            time.sleep(0.005)
        proc.send_signal(signal.SIGSTOP)  # frozen mid-run, still holding its folder
        logged = _rows(d)
        assert main([f"resume={d}"]) == 2
        assert "in use by another running" in capsys.readouterr().err
        proc.kill()
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    at_kill = load_checkpoint(d)["counters"]["iteration"]
    # almost always 2 and 3: an iteration logged that the checkpoint does not hold (a slow
    # poll may see 4 and 4; test_resumed_logger_drops_what_came_after_the_checkpoint covers it)
    assert at_kill in (2, 4) and logged >= at_kill
    # a kill during a save leaves a temporary file: the resume removes it, and only it
    stale = d / ".checkpoint.pt.k1ll3d_x.tmp"
    stale.write_bytes(b"half a checkpoint")
    (d / "notes.tmp").write_text("mine")

    assert main([f"resume={d}"]) == 0  # the stored config: nothing else on the command line
    straight = tmp_path / "straight"
    run(_cfg(*common[len(TINY) :]), run_dir=straight)

    a, b = load_checkpoint(d), load_checkpoint(straight)
    assert a["counters"]["iteration"] == b["counters"]["iteration"] == 6
    for part in ("loss", "noise"):
        assert a[part].keys() == b[part].keys()
        for k in b[part]:
            assert torch.equal(a[part][k], b[part][k]), (part, k)
    for part in ("opt_actor", "opt_critic"):
        for i, st in b[part]["state"].items():
            for k, v in st.items():
                assert torch.equal(a[part]["state"][i][k], v), (part, i, k)
    rows_a, rows_b = read_progress(d), read_progress(straight)
    assert [r["iteration"] for r in rows_a] == [1, 2, 3, 4, 5, 6]  # each iteration once
    timing = {"wall_s", "fps", "ups"}
    for ra, rb in zip(rows_a, rows_b, strict=True):
        assert {k: v for k, v in ra.items() if k not in timing} == pytest.approx(
            {k: v for k, v in rb.items() if k not in timing}, nan_ok=True, rel=0, abs=0
        )
    with (d / "logs" / "iddpg_lag" / "scalars" / "iteration.csv").open() as f:
        assert [int(float(r[0])) for r in csv.reader(f)] == [1, 2, 3, 4, 5, 6]
    assert not stale.exists() and (d / "notes.tmp").read_text() == "mine"
    assert not [p for p in d.rglob("*.tmp") if p.name != "notes.tmp"]
    saved = (d / "config.yaml").read_text()
    assert "final_runs: 2" in saved and "iterations: 6" in saved  # stored, not the defaults


def test_resumed_logger_drops_what_came_after_the_checkpoint(tmp_path):
    from torchrl_maf.training import RunLogger

    log = RunLogger(tmp_path, backend="csv", exp_name="alg")
    for it in range(1, 6):
        row = {"iteration": it, "loss": float(it)}
        if it == 4:
            row["eval_reached"] = 0.5  # the header widens after the checkpoint at 3
        log.log(row, step=it)
    with (tmp_path / "progress.csv").open("a") as f:
        f.write("6,6.0")  # a row a kill cut short
    log = RunLogger(tmp_path, backend="csv", exp_name="alg", resume_step=3)
    assert [r["iteration"] for r in read_progress(tmp_path)] == [1, 2, 3]
    scalars = tmp_path / "logs" / "alg" / "scalars"
    assert (scalars / "loss.csv").read_text() == "1,1.0\n2,2.0\n3,3.0\n"
    assert (scalars / "eval_reached.csv").read_text() == ""
    log.log({"iteration": 4, "loss": 40.0}, step=4)  # the resumed run logs 4 again, once
    assert [r["loss"] for r in read_progress(tmp_path)] == [1.0, 2.0, 3.0, 40.0]
    assert (scalars / "loss.csv").read_text().splitlines()[-2:] == ["3,3.0", "4,40.0"]
    assert not list(tmp_path.rglob("*.tmp"))


def _rows(run_dir: Path) -> int:
    try:
        return max(0, len((run_dir / "progress.csv").read_text().splitlines()) - 1)
    except FileNotFoundError:
        return 0


def test_stale_tmp_files_of_saves_are_removed_and_nothing_else(tmp_path):
    scalars = tmp_path / "logs" / "iddpg" / "scalars"
    scalars.mkdir(parents=True)
    fd, made = tempfile.mkstemp(prefix=".checkpoint.pt.", suffix=".tmp", dir=tmp_path)
    os.close(fd)
    stale = [
        Path(made),
        tmp_path / ".policy.pt.ab_9zzzz.tmp",
        tmp_path / ".progress.csv.abcdefgh.tmp",
        scalars / ".loss_actor.csv.abcdefgh.tmp",
    ]
    kept = [
        tmp_path / ".checkpoint.pt.tmp",  # not mkstemp's pattern
        tmp_path / ".checkpoint.pt.ABCDEFGH.tmp",  # mkstemp uses lower case
        tmp_path / ".checkpoint.pt.abcdefghi.tmp",  # nine characters
        tmp_path / ".model.bin.abcdefgh.tmp",  # not a file a run writes
        tmp_path / "checkpoint.pt.abcdefgh.tmp",  # no leading dot
        tmp_path / ".checkpoint.pt.abcdefgh.tmp.keep",
        tmp_path / "notes.tmp",
        scalars / ".loss_actor.txt.abcdefgh.tmp",
    ]
    for p in stale + kept:
        p.write_text("x")
    assert sorted(remove_stale_tmp(tmp_path)) == sorted(stale)
    assert not any(p.exists() for p in stale) and all(p.exists() for p in kept)


def test_run_folders_are_unique_even_within_one_second(tmp_path):
    now = datetime(2026, 1, 2, 3, 4, 5)
    a, b, c = (new_run_dir(tmp_path / "runs" / "iddpg", now=now) for _ in range(3))
    assert len({a, b, c}) == 3 and all(p.is_dir() for p in (a, b, c))
    stamp = "20260102-030405"
    assert [p.name for p in (a, b, c)] == [stamp, f"{stamp}-2", f"{stamp}-3"]


def test_a_run_folder_is_held_by_one_run(run_copy, tmp_path):
    with pytest.raises(ValueError, match="already holds a run .*resume="):
        with claim_run_dir(run_copy):
            pass
    with claim_run_dir(run_copy, resuming=True) as held:  # resuming it is allowed ...
        with pytest.raises(ValueError, match="in use by another running"):
            with claim_run_dir(held, resuming=True):  # ... by one process at a time
                pass
    with claim_run_dir(run_copy, resuming=True):  # released at the end
        pass
    # a fresh folder whose run fails before writing anything is removed again
    with pytest.raises(RuntimeError):
        with claim_run_dir(base=tmp_path / "runs" / "x"):
            raise RuntimeError("setup failed")
    assert list((tmp_path / "runs" / "x").iterdir()) == []


class _Records(logging.Handler):
    def __init__(self):
        super().__init__()
        self.messages = []

    def emit(self, record):
        self.messages.append(record.getMessage())


def test_the_cli_writes_only_its_run_folder(tmp_path, monkeypatch, capfd):
    monkeypatch.chdir(tmp_path)
    seen = _Records()  # what torchrl's logger would print (its own handler is like this one)
    logging.getLogger("torchrl").addHandler(seen)
    try:
        assert main([*TINY, f"run_dir={tmp_path / 'mine'}"]) == 0
    finally:
        logging.getLogger("torchrl").removeHandler(seen)
    assert not [m for m in seen.messages if "Initialized LazyTensorStorage" in m]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]  # nothing under runs/
    files = {p.name for p in (tmp_path / "mine").iterdir()}
    assert {"config.yaml", "progress.csv", "checkpoint.pt", "policy.pt"} <= files
    assert not files & {".hydra", "train.log"}
    assert main(TINY) == 0  # no run_dir: a fresh runs/<algorithm>/<stamp>
    (made,) = (tmp_path / "runs" / "iddpg_lag").iterdir()
    assert (made / "progress.csv").is_file() and not (made / ".hydra").exists()
    capfd.readouterr()
    assert main([*TINY, f"run_dir={made}"]) == 2  # a folder holding a run is refused
    assert "already holds a run" in capfd.readouterr().err


def test_only_the_storage_message_is_silenced():
    def record(level, msg):
        return logging.LogRecord("torchrl", level, __file__, 1, msg, None, None)

    drop = _DropStorageInit()
    assert not drop.filter(record(logging.INFO, "Initialized LazyTensorStorage with [10]"))
    assert drop.filter(record(logging.WARNING, "Initialized LazyTensorStorage with [10]"))
    assert drop.filter(record(logging.INFO, "something else"))
