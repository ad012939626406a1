"""``collector.backend=ray`` on a real two-node Ray cluster on this machine.

Ray's own ``ray.cluster_utils.Cluster`` starts a head node and a worker node (two raylets,
each with one CPU) on loopback. The collector's two Ray actors each need one CPU, so Ray must
place one on each node. Removing the worker node mid-run must end the collection with one
``CollectorError`` line within a bound, never a hang.
"""

from __future__ import annotations

import time

import pytest
import torch
from tensordict.nn import TensorDictSequential

from torchrl_maf import keys
from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.filters import make_filter
from torchrl_maf.modules import make_actor
from torchrl_maf.training import make_collector, sync_policy
from torchrl_maf.training.collectors import CollectorError

ray = pytest.importorskip("ray", reason="collector.backend=ray needs Ray (the ray extra)")
cluster_utils = pytest.importorskip("ray.cluster_utils")

NODE = dict(num_cpus=1, object_store_memory=80 * 2**20)
TIMEOUT = 120  # collector.timeout: the bound on any one wait


@pytest.fixture
def two_nodes():
    cluster = cluster_utils.Cluster(
        initialize_head=True, head_node_args={**NODE, "include_dashboard": False}
    )
    worker = cluster.add_node(**NODE)
    try:
        yield cluster, worker
    finally:
        ray.shutdown()
        cluster.shutdown()


def _per_node_cpus() -> list[float]:
    """The CPUs left on each alive node (the state API's view of the raylets)."""
    from ray._private import state

    return [r.get("CPU", 0.0) for r in state.available_resources_per_node().values()]


def test_workers_on_both_nodes_and_a_lost_node_ends_collection_in_one_line(two_nodes):
    cluster, worker = two_nodes
    env = StormAirspaceEnv(preset="paper-n4", num_envs=4, seed=0)
    actor = make_actor(obs_dim=env.obs_dim, n_agents=4, num_cells=8)
    policy = TensorDictSequential(actor, make_filter("identity"))
    T = env.config.episode_steps
    col = make_collector(
        env=env, policy=policy, frames_per_batch=4 * T, total_frames=50 * 4 * T, workers=2,
        seed=0, backend="ray", ray_init={"address": cluster.address}, timeout=TIMEOUT,
    )  # fmt: skip
    try:
        assert len([n for n in ray.nodes() if n["Alive"]]) == 2
        # each node has 1 CPU and each actor holds 1: one actor on each node
        assert ray.cluster_resources()["CPU"] == 2 and _per_node_cpus() == [0.0, 0.0]
        it = iter(col)
        first = next(it)
        assert first.batch_size == (4, T)
        # the two actors' halves are different scenarios (their own seeds)
        assert not torch.equal(first[keys.STATE][:2, 0], first[keys.STATE][2:, 0])
        sync_policy(col)

        cluster.remove_node(worker, allow_graceful=False)
        t0 = time.monotonic()
        with pytest.raises(CollectorError) as err:
            for _ in range(20):
                next(it)
                sync_policy(col)
        waited = time.monotonic() - t0
        msg = str(err.value)
        assert len(msg.splitlines()) == 1 and "while the trainer waited for" in msg, msg
        assert waited < TIMEOUT + 30, f"{waited:.0f} s: {msg}"
        print(f"the node lost: collection ended after {waited:.1f} s: {msg}")  # (pytest -s)
    finally:
        col.shutdown()
