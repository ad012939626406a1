"""The compiled kernels on several threads give the same bytes as on one.

``threads=n`` cuts the scenarios into n chunks (storm_airspace._threads); each kernel must
compute every row as the single call does, with partial resets, waiting, flying and finished
aircraft, storms and noise.
"""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest
import torch
from storm_airspace import AirspaceConfig, AirspaceSim
from storm_airspace import _threads as threads_module
from storm_airspace._threads import THREADS_ENV, chunks_for, resolve_threads

pytest.importorskip("numba")


@pytest.fixture(autouse=True)
def _chunk_every_size(monkeypatch):
    # small simulators chunk too here (by default only those with enough pairs per thread)
    monkeypatch.setattr(threads_module, "MIN_PAIRS_PER_THREAD", 1)


def _rollout(threads: int, cfg: AirspaceConfig, num_envs: int, steps: int) -> list[bytes]:
    sim = AirspaceSim(cfg, num_envs=num_envs, seed=5, kernels="numba", threads=threads)
    sim.reset()
    rng = np.random.default_rng(0)
    out = []
    for k in range(steps):
        r, c = sim.step(rng.uniform(-1, 1, (num_envs, cfg.n_aircraft)))
        o = sim.observe()
        out += [r.tobytes(), c.tobytes(), sim.pos.tobytes(), sim.hdg.tobytes()]
        out += [sim.outcome.tobytes(), sim.active.tobytes(), sim.t.tobytes()]
        out += [sim.storm_dist.tobytes(), sim.probes().tobytes(), sim.action_mask().tobytes()]
        out += [v.tobytes() for v in o.values()]
        if k == steps // 2:
            sim.reset(np.arange(num_envs) % 3 == 0)  # a partial reset
            out += [v.tobytes() for v in sim.observe(envs=np.arange(num_envs) % 3 == 0).values()]
    return out


@pytest.mark.parametrize(
    "cfg",
    [
        AirspaceConfig(n_aircraft=60),  # many waiting and trapped aircraft, fallback levels
        AirspaceConfig(n_aircraft=8, sigma=0.1),  # position noise drawn outside the kernels
    ],
    ids=["n60", "n8-noise"],
)
def test_threads_give_the_same_bytes_as_one(cfg):
    one = _rollout(1, cfg, num_envs=7, steps=30)
    for threads in (2, 3, 7, 16):  # uneven chunks, one scenario each, more threads than E
        assert _rollout(threads, cfg, num_envs=7, steps=30) == one, threads


def test_the_env_passes_sim_threads_and_its_rollouts_are_equal():
    from torchrl_maf.envs import StormAirspaceEnv

    def roll(threads):
        env = StormAirspaceEnv(num_envs=5, n_aircraft=12, seed=3, sim_threads=threads)
        assert env.sim.threads == threads
        torch.manual_seed(0)
        return env.rollout(40, break_when_any_done=False)

    a, b = roll(1), roll(2)
    assert (a == b).all()


def test_threads_from_the_environment_variable(monkeypatch):
    monkeypatch.delenv(THREADS_ENV, raising=False)
    assert resolve_threads() == 1
    monkeypatch.setenv(THREADS_ENV, "3")
    assert AirspaceSim(AirspaceConfig(n_aircraft=2), num_envs=2).threads == 3
    assert AirspaceSim(AirspaceConfig(n_aircraft=2), num_envs=2, threads=1).threads == 1


@pytest.mark.parametrize("bad", [0, -2, 1.5, True, "two"])
def test_a_bad_thread_count_is_one_line_naming_it(bad):
    with pytest.raises(ValueError, match=r"threads=.* is invalid: expected an integer >= 1"):
        AirspaceSim(AirspaceConfig(n_aircraft=2), threads=bad)


def test_a_bad_environment_variable_is_named(monkeypatch):
    monkeypatch.setenv(THREADS_ENV, "many")
    with pytest.raises(ValueError, match=rf"{THREADS_ENV}='many' is invalid"):
        AirspaceSim(AirspaceConfig(n_aircraft=2))


def test_a_threaded_simulator_pickles_and_copies():
    sim = AirspaceSim(AirspaceConfig(n_aircraft=6), num_envs=4, seed=1, threads=2)
    sim.reset()
    sim.step(np.zeros((4, 6)))
    for other in (pickle.loads(pickle.dumps(sim)), copy.deepcopy(sim)):
        assert other.threads == 2
        a, b = sim.observe(), other.observe()
        assert all(np.array_equal(a[k], b[k]) for k in a)


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="needs fork")
def test_a_forked_child_runs_the_kernels_on_threads_of_its_own():
    # the parent's pool exists before the fork; the child's copy has no threads
    import multiprocessing as mp

    cfg = AirspaceConfig(n_aircraft=10)
    sim = AirspaceSim(cfg, num_envs=4, seed=2, threads=2)
    sim.reset()
    sim.step(np.zeros((4, 10)))
    want = sim.action_mask()
    with mp.get_context("fork").Pool(1) as pool:
        got = pool.apply_async(_mask_of, (sim,)).get(timeout=120)
    assert np.array_equal(got, want)


def _mask_of(sim):
    return sim.action_mask()


def test_the_chunks_really_run_on_threads(monkeypatch):
    seen = set()
    real = threads_module.run_chunked

    def spy(kernel, args, per_env, num_envs, threads, **kw):
        seen.add(threads)
        return real(kernel, args, per_env, num_envs, threads, **kw)

    import storm_airspace.sim as sim_module

    monkeypatch.setattr(sim_module, "run_chunked", spy)
    sim = AirspaceSim(AirspaceConfig(n_aircraft=5), num_envs=3, seed=0, threads=2)
    sim.reset()
    sim.step(np.zeros((3, 5)))
    sim.observe()
    assert seen == {2}


def test_small_calls_stay_on_one_thread_by_default(monkeypatch):
    monkeypatch.setattr(threads_module, "MIN_PAIRS_PER_THREAD", 50_000)
    assert chunks_for(2, 64, 8) == 1  # 4,096 pairs: the hand-over would cost more
    assert chunks_for(2, 64, 200) == 2
    assert chunks_for(16, 64, 200) == 16
    assert chunks_for(4, 2, 300) == 2  # never more chunks than scenarios
