"""Scenario generation stays what it was: stored fingerprints of the reference generator.

Every published result depends on the exact scenarios drawn from a seed. The fingerprints in
``data/scenario_fingerprints.json`` were taken from the arrays
:func:`storm_airspace.generate_scenario` returned, and from the generator's state after it,
with the generator of commit 250925e (the pure numpy loop, before the compiled path existed)
for 50 seeds x 2 scenarios of every preset and of a few edge configs; and from the
simulator's arrays after full and partial resets. Both implementations (``kernels="numba"``
and ``"numpy"``) must reproduce them on any CPU: integers, shapes and the generator's state
exactly (one random number more or less changes the digest), floats within
:data:`fingerprint.RTOL` (a float's last bit is the CPU's, see ``fingerprint.py``). On one
machine the two implementations agree bit for bit (``test_batches_are_successive_scenarios``,
``test_the_paths_agree_bit_for_bit``).

``python tests/test_scenario_generation.py --write`` rewrites the reference file from the
generator at hand; only do that when a change of the scenarios is intended (and say so in
the changelog: published results no longer reproduce from their seeds).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from fingerprint import RTOL, Fingerprint, differences
from storm_airspace import PRESETS, AirspaceConfig, AirspaceSim, preset_config
from storm_airspace import scenario as scenario_module
from storm_airspace.scenario import generate_arrays, generate_scenario, stack_scenarios
from storm_airspace.sim import KERNELS_ENV
from tensordict import TensorDict

from torchrl_maf import keys
from torchrl_maf.envs import StormAirspaceEnv

pytestmark = pytest.mark.numerics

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
REFERENCE = Path(__file__).parent / "data" / "scenario_fingerprints.json"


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


def fingerprint(cfg, seeds=range(50), per_seed=2, bit_generator=np.random.PCG64, **kw) -> dict:
    """``per_seed`` consecutive scenarios per seed and the generator's state after them."""
    fp = Fingerprint()
    for s in seeds:
        rng = np.random.Generator(bit_generator(s))
        if bit_generator is not np.random.PCG64 and s % 3 == 0:
            rng.integers(0, 7, size=3)  # leave a buffered 32-bit draw in some states
        for _ in range(per_seed):
            sc = generate_scenario(cfg, rng, **kw)
            fp.bytes(repr(sc.size_nm).encode())
            for f in FIELDS:
                fp.add(f, getattr(sc, f))
        fp.bytes(_state(rng))
    return fp.to_dict()


def sim_fingerprint(cfg, seeds=range(3), num_envs=16, **kw) -> dict:
    """The simulator's arrays after a full reset and three partial ones."""
    fp = Fingerprint()
    for s in seeds:
        sim = AirspaceSim(cfg, num_envs=num_envs, seed=s, **kw)
        masks = np.random.default_rng(100 + s).random((3, num_envs)) < 0.3
        for mask in (None, *masks):
            sim.reset(mask)
            for f in SIM_FIELDS:
                fp.add(f, getattr(sim, f))
            fp.bytes(_state(sim.rng))
    return fp.to_dict()


#: configs with a simulator fingerprint
SIMS = ("paper-n4", "paper-n8", "stress-n8", "scale-300", "stress-scale-400", "paper-n8-no-storms")
#: (config, bit generator) pairs fingerprinted on 20 seeds
BIT_GENERATORS = tuple(
    f"{name}/{gen}"
    for name in ("paper-n8", "stress-n8", "scale-300")
    for gen in ("MT19937", "Philox", "SFC64", "PCG64DXSM")
)


def compute_reference() -> dict:
    cfgs = configs()
    scen = {name: fingerprint(cfg, kernels="numpy") for name, cfg in cfgs.items()}
    bits = {}
    for key in BIT_GENERATORS:
        name, gen = key.split("/")
        bg = getattr(np.random, gen)
        bits[key] = fingerprint(cfgs[name], seeds=range(20), bit_generator=bg, kernels="numpy")
    sims = {name: sim_fingerprint(cfgs[name], kernels="numpy") for name in SIMS}
    return {"rtol": RTOL, "scenarios": scen, "bit_generators": bits, "sims": sims}


def reference() -> dict:
    return json.loads(REFERENCE.read_text())


def _check(got, ref):
    diff = differences(got, ref)
    assert not diff, "; ".join(diff)


@pytest.mark.parametrize("kernels", KERNELS)
@pytest.mark.parametrize("name", sorted(configs()))
def test_scenarios_match_the_reference(name, kernels):
    _check(fingerprint(configs()[name], kernels=kernels), reference()["scenarios"][name])


@pytest.mark.parametrize("kernels", KERNELS)
@pytest.mark.parametrize("key", BIT_GENERATORS)
def test_other_bit_generators_match(key, kernels):
    name, gen = key.split("/")
    bg = getattr(np.random, gen)
    got = fingerprint(configs()[name], seeds=range(20), bit_generator=bg, kernels=kernels)
    _check(got, reference()["bit_generators"][key])


@pytest.mark.parametrize("kernels", KERNELS)
@pytest.mark.parametrize("name", SIMS)
def test_simulator_resets_match(name, kernels):
    _check(sim_fingerprint(configs()[name], kernels=kernels), reference()["sims"][name])


def test_every_reference_is_tested():
    ref = reference()
    assert set(ref["scenarios"]) == set(configs())
    assert set(ref["bit_generators"]) == set(BIT_GENERATORS)
    assert set(ref["sims"]) == set(SIMS)


FALLBACK = ("paper-n8", "stress-n8", "scale-300", "paper-n8-all-conflicts", "stress-n12-dense")


@pytest.mark.parametrize("name", FALLBACK)
def test_the_compiled_fallback_matches(name, monkeypatch):
    """Where libm's sine or cosine of a storm course is not numpy's, the compiled path
    redraws the batch with numpy's, scenario by scenario: forced here, for every batch."""
    monkeypatch.setattr(scenario_module, "_numpy_trig_agrees", lambda *a: False)
    ref = reference()
    _check(fingerprint(configs()[name], kernels="numba"), ref["scenarios"][name])
    if name in SIMS:
        _check(sim_fingerprint(configs()[name], kernels="numba"), ref["sims"][name])


@pytest.mark.parametrize("name", ("paper-n8", "stress-n8", "scale-300"))
def test_the_paths_agree_bit_for_bit(name):
    """On one machine the compiled and the reference path draw the same bits."""
    cfg = configs()[name]
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    x = generate_arrays(cfg, a, 9, kernels="numba")
    y = generate_arrays(cfg, b, 9, kernels="numpy")
    for f in FIELDS:
        assert x[f].dtype == y[f].dtype and x[f].tobytes() == y[f].tobytes(), f
    assert _state(a) == _state(b)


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


def test_fingerprint_tolerates_the_last_bit_and_sees_a_real_change():
    """One value one unit in the last place off (another CPU's arctan2) still matches; a
    value moved by 1e-6 of the field's scale, two values swapped, or one array more do not."""
    cfg = preset_config("paper-n8")
    scs = [generate_scenario(cfg, np.random.default_rng(s)) for s in range(5)]

    def fp(edit=None, extra=False):
        f = Fingerprint()
        for k, sc in enumerate(scs):
            for name in FIELDS:
                a = getattr(sc, name).copy()
                if edit is not None and k == 3 and name == "storm_center":
                    edit(a)
                f.add(name, a)
        if extra:
            f.add("entry", scs[0].entry)
        return f.to_dict()

    base = fp()
    assert not differences(fp(lambda a: a.__setitem__((1, 0), np.nextafter(a[1, 0], 9e9))), base)
    assert differences(fp(lambda a: a.__setitem__((1, 0), a[1, 0] + 1e-4)), base)
    assert differences(fp(lambda a: a.__setitem__(slice(None), a[::-1].copy())), base)
    assert differences(fp(lambda a: a.__setitem__((0, 0), np.nan)), base)
    assert differences(fp(extra=True), base)
    ints = fp()
    ints["exact"] = "0" * 64
    assert differences(ints, base) == [
        "exact part (integers, shapes, NaN positions or generator state) differs"
    ]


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


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python tests/test_scenario_generation.py --write")
    REFERENCE.parent.mkdir(exist_ok=True)
    REFERENCE.write_text(json.dumps(compute_reference(), indent=1, sort_keys=True) + "\n")
    print(f"wrote {REFERENCE}")
