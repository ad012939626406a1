"""The compiled (numba) simulator against the numpy reference: same rollouts, same results.

Both paths fly the same scenarios and actions side by side, with partial resets, and every
step compares what the simulator hands out. Masks, outcomes, flags and integer counters must
be identical; float64 state, rewards and costs within 1e-9. Observations and states are
float32: the kernels compute every entry with the numpy code's float64 operations and round
once, so entries agree exactly except where numpy's and libm's transcendentals (sin, cos,
atan2) differ by one unit in the last place and that crosses a float32 rounding boundary:
they are compared within 1e-6 (a few float32 ulps at the largest entries, 3).
"""

from __future__ import annotations

import numpy as np
import pytest
from storm_airspace import AirspaceConfig, AirspaceSim, preset_config
from storm_airspace.sim import KERNELS_ENV, resolve_kernels

pytest.importorskip("numba")
pytestmark = pytest.mark.numerics

FLOAT_STATE = ("pos", "hdg", "flown_nm", "storm_dist")
EXACT_STATE = ("outcome", "first_violation", "active", "t", "heading_changes", "entry_step")


def _pair(cfg: AirspaceConfig, num_envs: int, seed: int = 0) -> tuple[AirspaceSim, AirspaceSim]:
    ref = AirspaceSim(cfg, num_envs=num_envs, seed=seed, kernels="numpy")
    fast = AirspaceSim(cfg, num_envs=num_envs, seed=seed, kernels="numba")
    assert (ref.kernels, fast.kernels) == ("numpy", "numba")
    return ref, fast


def _same_observation(ref: AirspaceSim, fast: AirspaceSim, envs=None) -> None:
    a, b = ref.observe(envs), fast.observe(envs)
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
    np.testing.assert_array_equal(a["action_mask"], b["action_mask"])
    np.testing.assert_array_equal(a["active"], b["active"])
    for k in ("observation", "state"):
        np.testing.assert_allclose(b[k], a[k], rtol=0, atol=1e-6, err_msg=k)
    np.testing.assert_allclose(fast.probes(), ref.probes(), rtol=0, atol=1e-9)


def _same_state(ref: AirspaceSim, fast: AirspaceSim) -> None:
    for name in EXACT_STATE:
        np.testing.assert_array_equal(getattr(fast, name), getattr(ref, name), err_msg=name)
    for name in FLOAT_STATE:
        np.testing.assert_allclose(getattr(fast, name), getattr(ref, name), rtol=0, atol=1e-9)


def _rollout(cfg: AirspaceConfig, num_envs: int, steps: int, seed: int = 0, reset=True) -> dict:
    """Fly both paths side by side; returns counts of what the rollout went through."""
    ref, fast = _pair(cfg, num_envs, seed)
    ref.reset()
    fast.reset()
    rng = np.random.default_rng(seed + 100)
    seen = {"resets": 0, "waiting": 0, "unsafe": 0, "outcomes": set()}
    for t in range(steps):
        _same_observation(ref, fast)
        seen["waiting"] += int(((ref.outcome == 0) & ~ref.active).sum())
        seen["unsafe"] += int((ref.action_mask() == 0).sum())
        # gentle random turns, and now and then a hard one
        a = rng.uniform(-0.4, 0.4, (num_envs, cfg.n_aircraft))
        a[rng.random(a.shape) < 0.05] = 1.5  # clipped to 1
        (r0, c0), (r1, c1) = ref.step(a), fast.step(a.copy())
        np.testing.assert_allclose(r1, r0, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(c1, c0)
        np.testing.assert_array_equal(fast.ended_now, ref.ended_now)
        _same_state(ref, fast)
        seen["outcomes"] |= set(np.unique(ref.outcome).tolist())
        done = ref.done
        if reset and t % 40 == 39:  # now and then restart a random scenario mid-flight
            done = done | (np.arange(num_envs) == rng.integers(num_envs))
        if reset and done.any():
            seen["resets"] += 1
            ref.reset(done)
            fast.reset(done)
            _same_state(ref, fast)
            _same_observation(ref, fast, envs=np.flatnonzero(done))
    _same_observation(ref, fast)
    seen["ref"], seen["fast"] = ref, fast
    return seen


@pytest.mark.parametrize(
    "preset, num_envs, steps",
    [
        ("paper-n4", 16, 150),
        ("paper-n8", 32, 200),
        ("stress-n8", 8, 200),
        ("scale-300", 2, 160),
        ("scale-600", 2, 120),
    ],
)
def test_rollouts_with_resets_agree(preset, num_envs, steps):
    seen = _rollout(preset_config(preset), num_envs, steps)
    assert seen["resets"] > 0 and seen["waiting"] > 0 and seen["unsafe"] > 0
    assert len(seen["outcomes"]) >= 3  # flying plus at least two endings


@pytest.mark.parametrize(
    "overrides",
    [
        {"sigma": 0.7},  # displacement noise: both paths draw it alike
        {"n_storms": 0},
        {"storm_test": "circle"},
        {"terminate_on_violation": False},
        {"mask_boundary": False, "mask_stop_at_exit": False, "mask_fallback_levels": 0},
        {"mask_samples_per_bin": 1, "n_probes": 8, "n_obs_storms": 5, "n_obs_aircraft": 1},
    ],
    ids=lambda o: ",".join(o),
)
def test_config_variants_agree(overrides):
    _rollout(preset_config("stress-n8", **overrides), 8, 80, seed=3)


def test_one_aircraft_agrees():
    _rollout(AirspaceConfig(n_aircraft=1), 8, 100, seed=1)


def test_all_finished_and_not_yet_entered_agree():
    cfg = preset_config("paper-n8", entry_spread_steps=60)
    ref, fast = _pair(cfg, 4, seed=5)
    ref.reset()
    fast.reset()
    assert ((ref.outcome == 0) & ~ref.active).any()  # some wait for their entry step
    _same_observation(ref, fast)
    a = np.zeros((4, cfg.n_aircraft))
    while not ref.done.all():  # fly every scenario out, no resets
        ref.step(a)
        fast.step(a)
    _same_state(ref, fast)
    _same_observation(ref, fast)
    assert not fast.active.any()


def test_storm_distance_of_given_points_agrees():
    ref, fast = _pair(preset_config("stress-n8"), 3, seed=2)
    ref.reset()
    fast.reset()
    pts = np.random.default_rng(0).uniform(-20, 220, ref.pos.shape)
    np.testing.assert_allclose(fast._storm_dist(pts), ref._storm_dist(pts), rtol=0, atol=1e-9)
    # inside an ellipse the distance is 0 on both paths
    pts[0, 0] = ref.storm_center[0, 0]
    assert fast._storm_dist(pts)[0, 0, 0] == ref._storm_dist(pts)[0, 0, 0] == 0.0


def test_kernel_selection(monkeypatch):
    monkeypatch.delenv(KERNELS_ENV, raising=False)
    assert resolve_kernels() == "numba"  # numba imports here: the default
    monkeypatch.setenv(KERNELS_ENV, "numpy")
    assert AirspaceSim(num_envs=1).kernels == "numpy"
    assert AirspaceSim(num_envs=1, kernels="numba").kernels == "numba"  # the argument wins
    monkeypatch.setenv(KERNELS_ENV, " Numba ")
    assert AirspaceSim(num_envs=1).kernels == "numba"
    monkeypatch.setenv(KERNELS_ENV, "cuda")
    with pytest.raises(ValueError, match="STORM_AIRSPACE_KERNELS='cuda'"):
        AirspaceSim(num_envs=1)
    with pytest.raises(ValueError, match="kernels='fortran'"):
        resolve_kernels("fortran")


def test_kernels_compile_where_nothing_can_be_cached():
    # a function numba cannot cache (no source file: no cache locator) still compiles
    from storm_airspace._kernels import _njit

    ns: dict = {}
    exec("def twice(x):\n    return 2 * x\n", ns)
    assert _njit(ns["twice"])(21) == 42
