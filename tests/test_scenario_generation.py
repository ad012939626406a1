"""Scenario generation stays bit for bit what it was: stored fingerprints of the reference.

Every published result depends on the exact scenarios drawn from a seed. The fingerprints
below are sha256 digests of the arrays :func:`storm_airspace.generate_scenario` returned,
and of the generator's state after it, computed with the generator of commit 250925e (the
pure numpy loop, before the compiled path existed) for 50 seeds x 2 scenarios of every
preset and of a few edge configs; and of the simulator's arrays after full and partial
resets. Both implementations (``kernels="numba"`` and ``"numpy"``) must reproduce them: a
single drawn value one unit in the last place off, one random number more or less, or a
different order of draws changes a digest.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import torch
from storm_airspace import PRESETS, AirspaceConfig, AirspaceSim, preset_config
from storm_airspace import scenario as scenario_module
from storm_airspace.scenario import generate_arrays, generate_scenario, stack_scenarios
from storm_airspace.sim import KERNELS_ENV
from tensordict import TensorDict

from torchrl_maf import keys
from torchrl_maf.envs import StormAirspaceEnv

FIELDS = (
    "entry",
    "exit",
    "entry_step",
    "storm_center",
    "storm_velocity_kt",
    "storm_semi_major_nm",
    "storm_semi_minor_nm",
    "storm_angle_deg",
)
SIM_FIELDS = (
    "t", "pos", "hdg", "entry", "exit", "entry_step", "outcome", "active", "first_violation",
    "flown_nm", "heading_changes", "s_c0", "s_v", "s_a", "s_b", "s_ang",
)  # fmt: skip
KERNELS = ("numba", "numpy")


def configs() -> dict[str, AirspaceConfig]:
    """Every preset and edge configs: one aircraft, no storms, every aircraft in conflict
    and every storm on a route, crowded entries (the spacing rules at work), a flat box."""
    out = {name: preset_config(name) for name in PRESETS}
    out["default"] = AirspaceConfig()
    out["n1"] = AirspaceConfig(n_aircraft=1)
    out["paper-n1"] = preset_config("paper-n4", n_aircraft=1)
    out["paper-n8-no-storms"] = preset_config("paper-n8", n_storms=0)
    out["paper-n8-all-conflicts"] = preset_config(
        "paper-n8", conflict_fraction=1.0, storm_on_route_fraction=1.0
    )
    out["stress-n8-all-conflicts"] = preset_config("stress-n8", conflict_fraction=1.0)
    out["paper-n12-dense"] = preset_config(
        "paper-n8", n_aircraft=12, separation_nm=20.0, entry_spread_steps=10
    )
    out["stress-n12-dense"] = preset_config(
        "stress-n8", n_aircraft=12, separation_nm=20.0, entry_spread_steps=10
    )
    out["rect"] = preset_config("paper-n8", size_nm=(300.0, 120.0), n_aircraft=10, time_budget=1.5)
    return out


def _state(rng: np.random.Generator) -> bytes:
    return json.dumps(rng.bit_generator.state, sort_keys=True, default=str).encode()


def _update(h, name: str, a: np.ndarray) -> None:
    a = np.asarray(a)
    h.update(f"{name}{a.dtype.str}{a.shape}".encode())
    h.update(np.ascontiguousarray(a).tobytes())


def fingerprint(cfg, seeds=range(50), per_seed=2, bit_generator=np.random.PCG64, **kw) -> str:
    """sha256 of ``per_seed`` consecutive scenarios per seed and the state after them."""
    h = hashlib.sha256()
    for s in seeds:
        rng = np.random.Generator(bit_generator(s))
        if bit_generator is not np.random.PCG64 and s % 3 == 0:
            rng.integers(0, 7, size=3)  # leave a buffered 32-bit draw in some states
        for _ in range(per_seed):
            sc = generate_scenario(cfg, rng, **kw)
            h.update(repr(sc.size_nm).encode())
            for f in FIELDS:
                _update(h, f, getattr(sc, f))
        h.update(_state(rng))
    return h.hexdigest()


def sim_fingerprint(cfg, seeds=range(3), num_envs=16, **kw) -> str:
    """sha256 of the simulator's arrays after a full reset and three partial ones."""
    h = hashlib.sha256()
    for s in seeds:
        sim = AirspaceSim(cfg, num_envs=num_envs, seed=s, **kw)
        masks = np.random.default_rng(100 + s).random((3, num_envs)) < 0.3
        for mask in (None, *masks):
            sim.reset(mask)
            for f in SIM_FIELDS:
                _update(h, f, getattr(sim, f))
            h.update(_state(sim.rng))
    return h.hexdigest()


#: fingerprint(cfg) of commit 250925e's generator, per config name
SCENARIOS = {
    "paper-n4": "eca12beacf83e4167d503633054a47f3ad1fbff05a3bf702b0fcb8ebec52e832",
    "paper-n6": "a222b10a7fabd9d89b4815b8bd0a1a63a320eeaaaa9528abdba62d7de631f306",
    "paper-n8": "1231bfba9a64d08203dd1aba1c27b510e55478e0ce62e1d2b174356051840c27",
    "scale-200": "3d7c6da3c1d5e1bd0a8afb9be40e1123a66639111468a9bf31d48e1803a294b4",
    "scale-300": "9846ff79f508bfee8f8aeb6e350781e932edd35690b4cbb2011f91309f7ab973",
    "scale-400": "f502c035eb40ab4d3d014e023cb36c458dbb8a8c5bd5211593ac26db21e23f87",
    "scale-500": "3fdc0b0b303f16c135ae08e91c80e8577415dc9ec867b5bb73ad90c2fef6a90a",
    "scale-600": "5c82a23b3256bfcfe7ec5aa2fb0eefeb6ce1647949990afd4d9446393f1d34ce",
    "stress-n4": "3f2ed2987c065130b9aea64c395af82b917919824cdc09cc21a04e0005431402",
    "stress-n6": "dbd7f6a233dd5f95e397682f3f6745e24822ee65d8e829a51a01d1918f720f95",
    "stress-n8": "305123195bd5540cf214534c1e5d0fa7be9d805b2b98972ac642bcf5cf8530fc",
    "stress-scale-200": "3bf2cdcb2a6a42eb68c43d22faaf426fef71f3f7dda9d04532db329031103049",
    "stress-scale-300": "2a90c86122137ff1845b59f8017b0c0354fec8ebf6c2eb43d4242bfabb9dc77b",
    "stress-scale-400": "7dffacb1493e29973f72221dc20ee85a3422c4b846b690f3ebc26426bfdff74b",
    "stress-scale-500": "ac0192d353bbb8cb8d6f97090147047227853fe6c7de54b06bd283f72d15d08c",
    "stress-scale-600": "0b7952bab5ddcfea1c0fbb5fb8b98cae0f7fbb59362f8d6d07d8b58e08c8cd48",
    "default": "305123195bd5540cf214534c1e5d0fa7be9d805b2b98972ac642bcf5cf8530fc",
    "n1": "cb429dd2f72b3e8169a12336ad082f15c0eff21e429b456f6a4d2a32ba11d29e",
    "paper-n1": "337f50fc228cd2bf879b54b524f9976587e8e1e0c5a940831773430a18c8dabc",
    "paper-n8-no-storms": "c0662d422e182c8defc2e1252d84159acb5fbed02b895f1ae5a2dc6e5f9d6ce3",
    "paper-n8-all-conflicts": "1b8d62b71fcb9b9454653ab113ee01e8dd206d675fb3ca012b7a6ffdbd2b8329",
    "stress-n8-all-conflicts": "8389e34bacb1a717d241eaf23b7add867de50c22e607064e7e8dd965d4dc87b1",
    "paper-n12-dense": "c217cad713fe75357073934dd630aea90d97e216b4c3c8d5949d0a6380742c2e",
    "stress-n12-dense": "bd83dc5d71b1a715ec2a0643cef7032fe5732ee12accea5daddf3913a6e36fee",
    "rect": "29baef9741ee9faf5ce0aa50773bc0238e6900f96c4939057785c0a81e740cdb",
}
#: fingerprint(cfg, seeds=range(20), bit_generator=...) of commit 250925e's generator
BIT_GENERATORS = {
    "paper-n8/MT19937": "b4e5cd84ffcb110ce2d55b13d0de0f3e0bb3d90c8f5564e9e9578cde929af2ae",
    "paper-n8/Philox": "fedb80ac081e09e782a049a831a768efe0feb7e74ae2ec249178f58fe4184389",
    "paper-n8/SFC64": "ea7deffb58e6165d35bc434341c2966ab10f6f2bfd957222f94b139b20f9ce8a",
    "paper-n8/PCG64DXSM": "63ccfe638810d03e80fc93e30691880b092c269b937b3c953bde08bcfb8d358e",
    "stress-n8/MT19937": "957b740268db1c1606e7e3ca2914c26b178086dd236f1f76b6129ed74631d276",
    "stress-n8/Philox": "e476ff34044c4e7bb5eeab4b519867caec61231a2bba9cfa4753309e31b6c2c0",
    "stress-n8/SFC64": "17852df43b1c4872ec988634ee902658c5619efb1070253b9547863dac8d773b",
    "stress-n8/PCG64DXSM": "15e66455a6d8d5e13656caa9e466d02b9c06ccc87525fd1adb6725055f97f890",
    "scale-300/MT19937": "9bba7678fa8525dddde0c726e839fe8737d44e6df34e5441591c828cc3278322",
    "scale-300/Philox": "08a8bd6869278390023258e42289144eae67203ff9f37ff487dc5e8975db150d",
    "scale-300/SFC64": "2ec77dab9d3a698b29504d1e969745a2d2bac06545b0dfc20401a823ed5c637d",
    "scale-300/PCG64DXSM": "b2b8a8cdc2f55ffe53b1cc4305c7ffcbfe647b37a40d33101fe54a4dbe71546f",
}
#: sim_fingerprint(cfg) of commit 250925e's simulator
SIMS = {
    "paper-n4": "7aaba572bddd2aabd34bccc375943440beb1c4800cfbfa2374b0ea689dde1c50",
    "paper-n8": "d97de802eeff820f7644630d30ca0d1cb2994664040a518546318a5ef52ff4a8",
    "stress-n8": "b386e2b09b8227ee015e5477f7d3edbe85f689677ca1a0bb0619f2cb76606a68",
    "scale-300": "69fda6f847b89dead0f6f68ce9799114d74793b3974aaf359bf317ee26371772",
    "stress-scale-400": "fb8d5bda9670419b12d46f41b92bf15facf1fdef2515ffd375cc8310db0f53e9",
    "paper-n8-no-storms": "5cb03c955ece495146bdec595e7cf655086a0bc1de4e028db42425a3dafe949d",
}


@pytest.mark.parametrize("kernels", KERNELS)
@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_scenarios_match_the_reference_bit_for_bit(name, kernels):
    assert fingerprint(configs()[name], kernels=kernels) == SCENARIOS[name]


@pytest.mark.parametrize("kernels", KERNELS)
@pytest.mark.parametrize("key", sorted(BIT_GENERATORS))
def test_other_bit_generators_match(key, kernels):
    name, gen = key.split("/")
    bg = getattr(np.random, gen)
    got = fingerprint(configs()[name], seeds=range(20), bit_generator=bg, kernels=kernels)
    assert got == BIT_GENERATORS[key]


@pytest.mark.parametrize("kernels", KERNELS)
@pytest.mark.parametrize("name", sorted(SIMS))
def test_simulator_resets_match(name, kernels):
    assert sim_fingerprint(configs()[name], kernels=kernels) == SIMS[name]


FALLBACK = ("paper-n8", "stress-n8", "scale-300", "paper-n8-all-conflicts", "stress-n12-dense")


@pytest.mark.parametrize("name", FALLBACK)
def test_the_compiled_fallback_matches(name, monkeypatch):
    """Where libm's sine or cosine of a storm course is not numpy's, the compiled path
    redraws the batch with numpy's, scenario by scenario: forced here, for every batch."""
    monkeypatch.setattr(scenario_module, "_numpy_trig_agrees", lambda *a: False)
    assert fingerprint(configs()[name], kernels="numba") == SCENARIOS[name]
    if name in SIMS:
        assert sim_fingerprint(configs()[name], kernels="numba") == SIMS[name]


def test_batches_are_successive_scenarios():
    """generate_arrays(count) is count calls of generate_scenario, on both paths."""
    cfg = preset_config("paper-n8")
    for kernels in KERNELS:
        a, b = np.random.default_rng(9), np.random.default_rng(9)
        batch = generate_arrays(cfg, a, 7, kernels=kernels)
        singles = stack_scenarios([generate_scenario(cfg, b, kernels=kernels) for _ in range(7)])
        for f in FIELDS:
            assert batch[f].dtype == singles[f].dtype and batch[f].tobytes() == singles[f].tobytes()
        assert _state(a) == _state(b)


def test_fingerprint_sees_one_ulp():
    """The fingerprint changes when one drawn value moves by one unit in the last place."""
    cfg = preset_config("paper-n8")
    sc = generate_scenario(cfg, np.random.default_rng(0))
    base = hashlib.sha256()
    for f in FIELDS:
        _update(base, f, getattr(sc, f))
    sc.storm_center[1, 0] = np.nextafter(sc.storm_center[1, 0], np.inf)
    moved = hashlib.sha256()
    for f in FIELDS:
        _update(moved, f, getattr(sc, f))
    assert base.hexdigest() != moved.hexdigest()


def test_paths_agree_with_a_foreign_bit_generator():
    """A bit generator the compiled path does not know takes the reference path."""

    class Mine(np.random.PCG64):
        pass

    cfg = preset_config("stress-n8")
    a, b = np.random.Generator(Mine(3)), np.random.Generator(np.random.PCG64(3))
    for _ in range(3):
        x = generate_scenario(cfg, a, kernels="numba")
        y = generate_scenario(cfg, b, kernels="numpy")
        for f in FIELDS:
            assert getattr(x, f).tobytes() == getattr(y, f).tobytes()
    sa, sb = a.bit_generator.state, b.bit_generator.state
    assert sa.pop("bit_generator") == "Mine"
    sb.pop("bit_generator")
    assert sa == sb


def test_unknown_kernels_name_raises(monkeypatch):
    with pytest.raises(ValueError, match="kernels"):
        generate_scenario(preset_config("paper-n4"), np.random.default_rng(0), kernels="fast")
    # the simulator's variable, read the simulator's way
    assert scenario_module._KERNELS_ENV == KERNELS_ENV
    monkeypatch.setenv(KERNELS_ENV, "Fast")
    with pytest.raises(ValueError, match=KERNELS_ENV):
        generate_scenario(preset_config("paper-n4"), np.random.default_rng(0))
    monkeypatch.setenv(KERNELS_ENV, " NumPy ")
    assert scenario_module._compiled(None) is None


# ---------------------------------------------------------------------------- the TorchRL side
def _public_output(env, reward=None, cost=None, envs=None):
    """StormAirspaceEnv._output as it was at commit 250925e (TensorDict's public constructor,
    every array through np.ascontiguousarray): the lean one must build the same thing."""
    sim = env.sim
    E, N = env.num_envs, sim.N
    if envs is None or envs.all():
        o = sim.observe()
    else:
        rows = np.flatnonzero(envs)
        o = {}
        for k, v in sim.observe(envs=rows).items():
            o[k] = np.zeros((E,) + v.shape[1:], v.dtype)
            o[k][rows] = v
    t = lambda x: torch.from_numpy(np.ascontiguousarray(x))  # noqa: E731
    oc = sim.outcome.copy()
    a_done, a_trunc = oc != 0, oc == 5
    cost = np.zeros((E, N), np.float32) if cost is None else cost
    agents = {
        "observation": t(o["observation"]),
        "action_mask": t(o["action_mask"]),
        "active": t(o["active"][..., None]),
        "cost": t(cost.astype(np.float32)[..., None]),
        "outcome": t(oc[..., None]),
        "done": t(a_done[..., None]),
        "terminated": t((a_done & ~a_trunc)[..., None]),
        "truncated": t(a_trunc[..., None]),
    }
    if reward is not None:
        agents["reward"] = t(reward.astype(np.float32)[..., None])
    done = a_done.all(-1)
    trunc = done & (sim.t >= sim.cfg.episode_steps)
    return TensorDict(
        {
            keys.GROUP: TensorDict(agents, batch_size=(E, N), device=env.device),
            keys.STATE: t(o["state"]),
            keys.DONE: t(done[:, None]),
            keys.TERMINATED: t((done & ~trunc)[:, None]),
            keys.TRUNCATED: t(trunc[:, None]),
        },
        batch_size=(E,),
        device=env.device,
    )


def _assert_same_td(a, b):
    assert a.batch_size == b.batch_size and a.device == b.device
    assert list(a.keys(True, True)) == list(b.keys(True, True))
    for k in a.keys(True, True):
        x, y = a.get(k), b.get(k)
        assert x.dtype == y.dtype and x.shape == y.shape, k
        assert torch.equal(x, y), k
    assert a.get("agents").batch_size == b.get("agents").batch_size


def test_env_outputs_are_the_public_constructions_and_own_their_memory():
    """Steps and partial resets: the lean TensorDicts hold what the public constructor
    built, and no tensor shares memory with an array of the simulator (which it updates
    in place while TorchRL keeps references to past outputs)."""
    env = StormAirspaceEnv(preset="paper-n8", num_envs=12, seed=4)
    td = env.reset()
    gen = torch.Generator().manual_seed(0)
    kept = []
    for step in range(120):
        a = torch.rand(env.action_spec["agents", "action"].shape, generator=gen) * 2 - 1
        reward, cost = env.sim.step(a[..., 0].double().numpy())
        out = env._output(reward, cost)
        _assert_same_td(out, _public_output(env, reward, cost))
        mask = env.sim.done.copy()
        if step % 7 == 0:
            mask[step % 12] = True
        if mask.any():
            env.sim.reset(mask)
            _assert_same_td(env._output(envs=mask), _public_output(env, envs=mask))
        arrays = [v for v in vars(env.sim).values() if isinstance(v, np.ndarray)]
        for k, v in out.items(True, True):
            assert not any(np.shares_memory(v.numpy(), x) for x in arrays), k
        kept.append((out, out.clone()))
    for out, copy in kept:  # later steps and resets left every past output as it was
        _assert_same_td(out, copy)
    del td
