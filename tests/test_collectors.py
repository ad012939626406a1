"""Multi-process collection (collector.workers, collector.backend, collector.sync): TorchRL's
MultiSyncCollector, MultiAsyncCollector and RayCollector behind the same batch shape, weights
that reach the workers, and the recipe option."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import TINY_TRAIN
from hydra import compose, initialize_config_dir
from tensordict.nn import TensorDictSequential
from torchrl.modules import AdditiveGaussianModule
from torchrl_maf_recipes.train import CONF, run

from torchrl_maf import keys
from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.filters import make_filter
from torchrl_maf.modules import make_actor
from torchrl_maf.training import check_train_config as check_config
from torchrl_maf.training import make_collector, read_progress, sync_policy


def _cfg(*overrides):
    with initialize_config_dir(config_dir=CONF, version_base=None):
        return compose("train", overrides=[*TINY_TRAIN, *overrides])


def test_two_workers_give_the_single_collector_batch_shape_and_follow_weight_updates():
    env = StormAirspaceEnv(preset="paper-n4", num_envs=4, seed=0)
    actor = make_actor(obs_dim=env.obs_dim, n_agents=4, num_cells=8)
    policy = TensorDictSequential(actor, make_filter("identity"))
    T = env.config.episode_steps
    col = make_collector(env=env, policy=policy, frames_per_batch=4 * T, total_frames=3 * 4 * T,
                         workers=2, seed=0)  # fmt: skip
    try:
        it = iter(col)
        first = next(it)
        assert first.batch_size == (4, T)
        raw = first[keys.ACTION_RAW][first[keys.ACTIVE].squeeze(-1)]
        assert raw.abs().max() > 0.01  # an untrained actor turns
        # the two workers fly different scenarios (their own seeds)
        s0 = first[keys.STATE]
        assert not torch.equal(s0[:2, 0], s0[2:, 0])
        with torch.no_grad():  # an actor that flies straight: tanh(0) = 0 everywhere
            for p in actor.parameters():
                p.zero_()
        sync_policy(col)
        second = next(it)
        raw = second[keys.ACTION_RAW][second[keys.ACTIVE].squeeze(-1)]
        assert raw.numel() > 0 and torch.all(raw == 0)
    finally:
        col.shutdown()


def test_two_worker_batches_repeat_for_the_same_seed():
    """Scenarios and exploration noise of each worker come from the run's seed."""
    env = StormAirspaceEnv(preset="paper-n4", num_envs=4, seed=0)
    torch.manual_seed(0)
    actor = make_actor(obs_dim=env.obs_dim, n_agents=4, num_cells=8)
    noise = AdditiveGaussianModule(
        spec=env.full_action_spec_unbatched[keys.ACTION], sigma_init=0.5, sigma_end=0.5,
        annealing_num_steps=1, action_key=keys.ACTION,
    )  # fmt: skip
    policy = TensorDictSequential(actor, noise, make_filter("identity"))
    T = env.config.episode_steps
    batches = []
    for _ in range(2):
        col = make_collector(env=env, policy=policy, frames_per_batch=4 * T,
                             total_frames=4 * T, workers=2, seed=3)  # fmt: skip
        batches.append(next(iter(col)))
        col.shutdown()
    a, b = (d[keys.ACTION] for d in batches)
    assert torch.equal(a, b) and torch.equal(batches[0][keys.STATE], batches[1][keys.STATE])
    assert not torch.equal(a[:2], a[2:])  # the workers' noise differs


def test_ray_backend_gives_the_same_batch_and_follows_weight_updates():
    """collector.backend=ray: two Ray actors on a local Ray instance."""
    ray = pytest.importorskip("ray", reason="collector.backend=ray needs Ray (the ray extra)")
    env = StormAirspaceEnv(preset="paper-n4", num_envs=4, seed=0)
    actor = make_actor(obs_dim=env.obs_dim, n_agents=4, num_cells=8)
    policy = TensorDictSequential(actor, make_filter("identity"))
    T = env.config.episode_steps
    col = make_collector(
        env=env, policy=policy, frames_per_batch=4 * T, total_frames=3 * 4 * T, workers=2,
        seed=0, backend="ray", ray_init={"num_cpus": 2, "include_dashboard": False},
    )  # fmt: skip
    try:
        it = iter(col)
        first = next(it)
        assert first.batch_size == (4, T)
        assert not torch.equal(first[keys.STATE][:2, 0], first[keys.STATE][2:, 0])
        with torch.no_grad():
            for p in actor.parameters():
                p.zero_()
        sync_policy(col)
        second = next(it)
        raw = second[keys.ACTION_RAW][second[keys.ACTIVE].squeeze(-1)]
        assert raw.numel() > 0 and torch.all(raw == 0)
    finally:
        col.shutdown()
        ray.shutdown()


def test_ray_actors_the_cluster_cannot_place_are_one_line_not_a_hang():
    """Two actors of one CPU each on a Ray instance of one CPU: TorchRL's RayCollector would
    wait for the second forever (collector.timeout cannot reach that wait); the check before
    it ends the start-up at once, and the Ray instance it started is shut down again."""
    import time

    from torchrl_maf.training.collectors import CollectorError

    ray = pytest.importorskip("ray", reason="collector.backend=ray needs Ray (the ray extra)")
    env = StormAirspaceEnv(preset="paper-n4", num_envs=4, seed=0)
    policy = TensorDictSequential(make_actor(obs_dim=env.obs_dim, n_agents=4, num_cells=8))
    T = env.config.episode_steps
    tic = time.monotonic()
    with pytest.raises(CollectorError, match=r"has 1 CPU.*collector.workers=2 needs 2 CPU"):
        make_collector(
            env=env, policy=policy, frames_per_batch=4 * T, total_frames=4 * T, workers=2,
            backend="ray", ray_init={"num_cpus": 1, "include_dashboard": False}, timeout=600,
        )  # fmt: skip
    assert time.monotonic() - tic < 120  # not the 600 s deadline, which cannot fire there
    assert not ray.is_initialized()


def test_the_start_up_deadline_reaches_ray_actors_that_never_start(monkeypatch):
    """Should the cluster's resources go between the check and the actors' creation (here: no
    check), TorchRL's RayCollector waits on an actor Ray never schedules; the start-up
    deadline ray.kill()s the actors it has made, so the start-up ends in one line."""
    import time

    from torchrl_maf.training import collectors
    from torchrl_maf.training.collectors import CollectorError

    ray = pytest.importorskip("ray", reason="collector.backend=ray needs Ray (the ray extra)")
    monkeypatch.setattr(collectors._ray, "check_resources", lambda workers: None)
    env = StormAirspaceEnv(preset="paper-n4", num_envs=4, seed=0)
    policy = TensorDictSequential(make_actor(obs_dim=env.obs_dim, n_agents=4, num_cells=8))
    T = env.config.episode_steps
    tic = time.monotonic()
    try:
        with pytest.raises(CollectorError, match=r"did not start within collector.timeout=20 s"):
            make_collector(
                env=env, policy=policy, frames_per_batch=4 * T, total_frames=4 * T, workers=2,
                backend="ray", ray_init={"num_cpus": 1, "include_dashboard": False}, timeout=20,
            )  # fmt: skip
        assert time.monotonic() - tic < 120
    finally:
        ray.shutdown()


def test_async_worker_flies_whole_batches_and_follows_weight_updates():
    """collector.sync=false: one background worker, batches of all n_envs scenarios; the
    batch in flight when the weights change may fly the old ones, the one after does not."""
    env = StormAirspaceEnv(preset="paper-n4", num_envs=3, seed=0)
    actor = make_actor(obs_dim=env.obs_dim, n_agents=4, num_cells=8)
    policy = TensorDictSequential(actor, make_filter("identity"))
    T = env.config.episode_steps
    col = make_collector(env=env, policy=policy, frames_per_batch=3 * T, total_frames=4 * 3 * T,
                         workers=1, seed=0, sync=False)  # fmt: skip
    try:
        it = iter(col)
        first = next(it)
        assert first.batch_size == (3, T)
        assert first[keys.ACTION_RAW][first[keys.ACTIVE].squeeze(-1)].abs().max() > 0.01
        with torch.no_grad():
            for p in actor.parameters():
                p.zero_()
        sync_policy(col)
        next(it)  # in flight while the weights changed
        third = next(it)
        raw = third[keys.ACTION_RAW][third[keys.ACTIVE].squeeze(-1)]
        assert raw.numel() > 0 and torch.all(raw == 0)
        assert not torch.equal(first[keys.STATE], third[keys.STATE])  # fresh scenarios
    finally:
        col.shutdown()


def test_workers_must_divide_the_scenarios():
    with pytest.raises(ValueError, match="collector.workers=3"):
        check_config(_cfg("schedule.n_envs=4", "collector.workers=3"))
    with pytest.raises(ValueError, match="collector.workers=0"):
        check_config(_cfg("collector.workers=0"))
    with pytest.raises(ValueError, match="collector.backend='slurm'"):
        check_config(_cfg("collector.backend=slurm"))
    # asynchronous workers fly whole batches: any count, local only
    check_config(_cfg("schedule.n_envs=4", "collector.workers=3", "collector.sync=false"))
    with pytest.raises(ValueError, match="collector.sync=false is invalid with"):
        check_config(_cfg("collector.sync=false", "collector.backend=ray"))
    with pytest.raises(ValueError, match="collector.sync='often'"):
        check_config(_cfg("collector.sync=often"))


@pytest.mark.parametrize("collector", [["collector.workers=2"], ["collector.sync=false"]])
def test_recipe_trains_with_collecting_workers(tmp_path, collector):
    res = run(_cfg("algorithm=iddpg", *collector), run_dir=tmp_path)
    rows = read_progress(tmp_path)
    assert res["counters"]["iteration"] == 2 and res["counters"]["updates"] > 0
    assert res["counters"]["frames"] == 2 * rows[0]["frames"]  # whole batches each time
    assert all(math.isfinite(r["loss_value"]) for r in rows[1:])
