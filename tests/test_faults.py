"""Faults of a training run: dead or silent collecting workers, signals, failed writes.

Every case ends within a stated bound (no hang), with one line naming what happened, every
worker process gone, and the last checkpoint whole; a stopped run resumes.
"""

from __future__ import annotations

import errno
import io
import multiprocessing
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import TINY_TRAIN
from hydra import compose, initialize_config_dir
from tensordict.nn import TensorDictSequential
from torchrl.collectors import MultiSyncCollector
from torchrl_maf_recipes.train import CONF, run

from torchrl_maf import _io
from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.filters import make_filter
from torchrl_maf.modules import make_actor
from torchrl_maf.training import (
    CollectorError,
    StopSignals,
    SupervisedCollector,
    make_collector,
    one_line_errors,
    read_progress,
    sync_policy,
)

ROOT = Path(__file__).resolve().parents[1]


def _two_workers(timeout=30.0):
    env = StormAirspaceEnv(preset="paper-n4", num_envs=2, seed=0)
    policy = TensorDictSequential(
        make_actor(obs_dim=env.obs_dim, n_agents=4, num_cells=8), make_filter("identity")
    )
    T = env.config.episode_steps
    return make_collector(env=env, policy=policy, frames_per_batch=2 * T,
                          total_frames=10 * 2 * T, workers=2, seed=0, timeout=timeout)  # fmt: skip


def _gone(procs) -> bool:
    alive = []
    for p in procs:
        try:
            alive.append(p.is_alive())
        except ValueError:  # closed: TorchRL joined it
            alive.append(False)
    return not any(alive)


@pytest.mark.parametrize("phase", ["the weight-sync acknowledgement", "a batch"])
def test_a_worker_killed_ends_the_wait_within_seconds_with_one_line(phase):
    col = _two_workers()
    it = iter(col)
    next(it)
    procs = col.procs
    assert len(procs) == 2
    os.kill(procs[1].pid, signal.SIGKILL)
    procs[1].join(timeout=10)
    t0 = time.monotonic()
    with pytest.raises(CollectorError) as info:
        if phase == "a batch":
            next(it)
        else:
            sync_policy(col)  # TorchRL's own wait here has no timeout: this hung before
    took = time.monotonic() - t0
    msg = str(info.value)
    assert took < 10, took
    assert "\n" not in msg
    assert f"worker 1 (pid {procs[1].pid}) killed by SIGKILL" in msg and phase in msg
    assert info.value.phase == phase
    assert _gone(procs)  # the other worker was shut down too
    col.shutdown()  # a second shutdown is harmless


def _crashing_env():
    os._exit(3)


def _silent_env():
    time.sleep(600)


@pytest.mark.parametrize(
    "make_env, timeout, expected",
    [(_crashing_env, 60, "exit status 3 during start-up"),
     (_silent_env, 3, "did not start within collector.timeout=3 s")],
)  # fmt: skip
def test_a_worker_that_fails_or_hangs_at_start_up_is_one_line_and_no_process_is_left(
    make_env, timeout, expected
):
    before = set(multiprocessing.active_children())
    t0 = time.monotonic()
    with pytest.raises(CollectorError, match=expected) as info:
        SupervisedCollector.start(
            lambda: MultiSyncCollector(
                [make_env, make_env], None, frames_per_batch=10, total_frames=10
            ),  # fmt: skip
            timeout=timeout,
        )
    assert time.monotonic() - t0 < 40  # a crash is seen at once, silence after the timeout
    assert "\n" not in str(info.value)
    assert set(multiprocessing.active_children()) <= before


def test_the_collector_is_shut_down_however_the_block_ends():
    col = _two_workers()
    procs = None
    with pytest.raises(ZeroDivisionError), col:
        next(iter(col))
        procs = col.procs
        raise ZeroDivisionError  # any error of the loop
    assert procs and _gone(procs)


def test_a_first_signal_asks_to_stop_a_second_stops_at_once():
    before = signal.signal(signal.SIGINT, signal.default_int_handler)  # CI may ignore it
    try:
        with StopSignals(command="test") as stop:
            assert not stop.requested
            os.kill(os.getpid(), signal.SIGINT)
            assert stop.requested and stop.status == 130 and stop.name == "SIGINT"
            with pytest.raises(KeyboardInterrupt):
                os.kill(os.getpid(), signal.SIGINT)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a background job's: it stays ignored
        with StopSignals(command="test"):
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, before)


def _foreground() -> None:
    """In the child before exec: SIGINT and SIGTERM as in a terminal's foreground job (a CI
    runner may have started the tests with SIGINT ignored, which a child would inherit)."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_DFL)


# ---- failed writes


class _FullDisk(io.RawIOBase):
    """A file on a disk with ``room`` bytes left (ENOSPC after them)."""

    def __init__(self, f, room: int, err: int) -> None:
        self.f, self.room, self.err = f, room, err

    def write(self, b) -> int:
        self.room -= len(b)
        if self.room < 0:
            raise OSError(self.err, os.strerror(self.err))
        return self.f.write(b)

    def flush(self) -> None:
        self.f.flush()

    def fileno(self) -> int:
        return self.f.fileno()

    def close(self) -> None:
        self.f.close()


@pytest.mark.parametrize("err, name", [(errno.ENOSPC, "ENOSPC"), (errno.EROFS, "EROFS"),
                                       (errno.EACCES, "EACCES")])  # fmt: skip
def test_a_write_the_os_refuses_is_one_line_naming_the_file_and_leaves_the_old_one(
    tmp_path, monkeypatch, err, name
):
    target = tmp_path / "checkpoint.pt"
    _io.write_atomic(target, lambda f: torch.save({"old": torch.ones(3)}, f))
    real = os.fdopen
    monkeypatch.setattr(_io.os, "fdopen", lambda fd, mode: _FullDisk(real(fd, mode), 100, err))
    with pytest.raises(_io.WriteError) as info:  # torch.save says "unexpected pos" itself
        _io.write_atomic(target, lambda f: torch.save({"new": torch.zeros(10_000)}, f))
    msg = str(info.value)
    assert "\n" not in msg and str(target) in msg and f"({name})" in msg
    assert os.strerror(err) in msg
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]  # no temporary file
    assert torch.load(target, weights_only=True)["old"].sum() == 3


def test_a_full_disk_during_training_is_one_line_and_the_last_checkpoint_resumes(
    tmp_path, monkeypatch, capsys
):
    with initialize_config_dir(config_dir=CONF, version_base=None):
        cfg = compose("train", overrides=[*TINY_TRAIN, "schedule.iterations=3",
                                          "checkpoint.every=1"])  # fmt: skip
    real, calls = os.fdopen, []

    def fdopen(fd, mode):  # the disk fills up after the first iteration's files
        calls.append(fd)
        room = 10**9 if len(calls) <= 3 else 0
        return _FullDisk(real(fd, mode), room, errno.ENOSPC)

    monkeypatch.setattr(_io.os, "fdopen", fdopen)
    assert one_line_errors("torchrl-maf train", run, cfg, run_dir=tmp_path) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "No space left on device (ENOSPC)" in err[0], err
    assert not list(tmp_path.glob(".*.tmp"))
    monkeypatch.undo()
    with initialize_config_dir(config_dir=CONF, version_base=None):
        again = compose("train", overrides=[*TINY_TRAIN, "schedule.iterations=3",
                                            "checkpoint.every=1", f"resume={tmp_path}"])  # fmt: skip
    res = run(again, set_keys=["resume"])
    assert res["counters"]["iteration"] == 3


# ---- the command, as a scheduler and a person run it


def _train(run_dir, *extra):
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        [sys.executable, "-m", "torchrl_maf.cli", "train", *TINY_TRAIN, "schedule.iterations=200",
         "schedule.updates_per_batch=20", "checkpoint.every=1000", "eval.every=0",
         f"run_dir={run_dir}", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT,
        start_new_session=True, preexec_fn=_foreground,
    )  # fmt: skip


def _wait_for_progress(run_dir: Path, proc, rows: int = 2, bound: float = 120) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < bound:
        if (run_dir / "progress.csv").exists() and len(read_progress(run_dir)) >= rows:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.2)
    raise AssertionError("no progress")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_or_ctrl_c_writes_a_checkpoint_and_the_run_resumes(tmp_path, sig):
    run_dir = tmp_path / "run"
    proc = _train(run_dir)
    try:
        _wait_for_progress(run_dir, proc)
        os.killpg(proc.pid, sig)  # the whole group, as a terminal's Ctrl-C or a scheduler
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 128 + sig, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 2, err  # "received: stopping..." and where to continue
    assert f"stopped by {signal.Signals(sig).name} after iteration" in lines[-1]
    assert f"resume={run_dir}" in lines[-1]
    done = len(read_progress(run_dir))
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert ckpt["counters"]["iteration"] == done  # nothing of the run is lost
    with initialize_config_dir(config_dir=CONF, version_base=None):
        again = compose("train", overrides=[f"resume={run_dir}", f"stop_after={2}"])
    res = run(again, set_keys=["resume", "stop_after"])
    assert res["counters"]["iteration"] == done + 2


def test_a_dead_worker_ends_the_command_with_one_line_and_the_run_resumes(tmp_path):
    run_dir = tmp_path / "run"
    proc = _train(run_dir, "collector.workers=2", "checkpoint.every=1")
    try:
        _wait_for_progress(run_dir, proc, rows=2, bound=180)
        workers = _children(proc.pid)
        assert len(workers) >= 2, workers
        os.kill(workers[-1], signal.SIGKILL)
        out, err = proc.communicate(timeout=60)  # hung forever before
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 1, err
    last = [ln for ln in err.splitlines() if ln.strip()][-1]
    assert f"(pid {workers[-1]}) killed by SIGKILL" in last and f"resume={run_dir}" in last
    assert not _children(proc.pid)
    with initialize_config_dir(config_dir=CONF, version_base=None):
        again = compose("train", overrides=[f"resume={run_dir}", "stop_after=1"])
    before = torch.load(run_dir / "checkpoint.pt", weights_only=True)["counters"]["iteration"]
    res = run(again, set_keys=["resume", "stop_after"])  # the folder's lock was released
    assert res["counters"]["iteration"] == before + 1


def _children(pid: int) -> list[int]:
    """The child processes of ``pid`` but multiprocessing's resource tracker (Linux /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmd = (stat.parent / "cmdline").read_bytes()
        except OSError:
            continue
        if int(fields[1]) == pid and b"resource_tracker" not in cmd:
            out.append(int(stat.parent.name))
    return sorted(out)
