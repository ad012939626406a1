"""AirspaceSim: shapes, seeding, resets, loss-of-separation detection, outcomes, actions."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from conftest import scene, scene_sim, storm, zeros
from storm_airspace import (
    AIRCRAFT_LOS,
    FLYING,
    REACHED,
    STORM_LOS,
    TIMEOUT,
    AirspaceConfig,
    AirspaceSim,
    obs_layout,
    preset_config,
)

pytestmark = pytest.mark.numerics

STEP = 400 * 12 / 3600  # NM per step at the default speed and time step


def _rollout(sim, rng, steps):
    """Random actions for ``steps`` steps; returns stacked observations, rewards, costs."""
    obs, rew, cost = [], [], []
    for _ in range(steps):
        o = sim.observe()
        obs.append(
            np.concatenate(
                [
                    o["observation"].reshape(sim.E, -1),
                    o["action_mask"].reshape(sim.E, -1),
                    o["state"],
                ],
                -1,
            )
        )
        r, c = sim.step(rng.uniform(-1, 1, (sim.E, sim.N)))
        rew.append(r)
        cost.append(c)
    return np.stack(obs), np.stack(rew), np.stack(cost)


def test_observe_shapes_dtypes_and_layout():
    cfg = preset_config("paper-n6")
    sim = AirspaceSim(cfg, num_envs=3, seed=0)
    sim.reset()
    o = sim.observe()
    ly = obs_layout(cfg)
    assert o["observation"].shape == (3, 6, ly["active"].stop) == (3, 6, sim.obs_dim)
    assert o["action_mask"].shape == (3, 6, cfg.n_probes)
    assert o["state"].shape == (3, sim.state_dim)
    assert o["active"].shape == (3, 6) and o["active"].dtype == bool
    for k in ("observation", "action_mask", "state"):
        assert o[k].dtype == np.float32 and np.all(np.isfinite(o[k]))
    assert set(np.unique(o["action_mask"])) <= {0.0, 0.5, 1.0}
    # probes are normalised distances in [0, 1]; heading is a unit vector
    pr = o["observation"][..., ly["probes"]]
    assert pr.min() >= 0 and pr.max() <= 1
    np.testing.assert_allclose(
        np.linalg.norm(o["observation"][..., ly["heading"]], axis=-1), 1, rtol=1e-6
    )
    np.testing.assert_array_equal(o["observation"][..., ly["active"]][..., 0], o["active"])


def test_the_observation_is_the_papers_without_the_mask():
    # the mask travels beside the observation (only the filter reads it); obs_action_mask,
    # which put it inside, was removed
    cfg = preset_config("paper-n6")
    ly = obs_layout(cfg)
    assert "action_mask" not in ly and ly["time"].start == ly["aircraft"].stop
    sim = AirspaceSim(cfg, num_envs=2, seed=0)
    sim.reset()
    o = sim.observe()
    assert o["observation"].shape[-1] == ly["active"].stop
    assert o["action_mask"].shape[-1] == cfg.n_probes


def test_same_seed_same_actions_identical_rollout():
    cfg = preset_config("paper-n8", sigma=0.2)
    runs = []
    for _ in range(2):
        sim = AirspaceSim(cfg, num_envs=4, seed=7)
        sim.reset()
        runs.append(_rollout(sim, np.random.default_rng(1), 40))
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a, b)


def test_different_seeds_give_different_scenarios():
    a = AirspaceSim(preset_config("paper-n8"), num_envs=2, seed=1)
    b = AirspaceSim(preset_config("paper-n8"), num_envs=2, seed=2)
    a.reset()
    b.reset()
    assert not np.allclose(a.entry, b.entry)
    # and reseeding restores the first draw
    a.seed(2)
    a.reset()
    np.testing.assert_array_equal(a.entry, b.entry)


def test_partial_reset_restarts_only_the_masked_envs():
    sim = AirspaceSim(preset_config("paper-n4"), num_envs=4, seed=0)
    sim.reset()
    for _ in range(30):
        sim.step(zeros(sim))
    before = copy.deepcopy(sim.__dict__)
    mask = np.array([True, False, True, False])
    sim.reset(mask)
    assert sim.t.tolist() == [0, 30, 0, 30]
    for name in ("pos", "hdg", "outcome", "active", "flown_nm", "s_c0", "entry", "storm_dist"):
        np.testing.assert_array_equal(getattr(sim, name)[~mask], before[name][~mask])
    np.testing.assert_array_equal(
        sim.pos[mask][sim.active[mask]], sim.entry[mask][sim.active[mask]]
    )
    assert np.all(sim.flown_nm[mask] == 0) and np.all(sim.outcome[mask] == FLYING)
    # the kept envs go on exactly as an untouched copy would
    ref = AirspaceSim(preset_config("paper-n4"), num_envs=4, seed=0)
    ref.reset()
    for _ in range(31):
        ref.step(zeros(ref))
    sim.step(zeros(sim))
    np.testing.assert_array_equal(sim.pos[~mask], ref.pos[~mask])


def _parallel_pair(gap, **cfg):
    """Two aircraft side by side flying north, ``gap`` NM apart (constant)."""
    return scene_sim(
        [((100.0, 10.0), (100.0, 190.0)), ((100.0 + gap, 10.0), (100.0 + gap, 190.0))], **cfg
    )


@pytest.mark.parametrize("gap,los", [(4.99, True), (5.01, False)])
def test_aircraft_los_exactly_at_the_separation_minimum(gap, los):
    sim = _parallel_pair(gap)
    _, cost = sim.step(zeros(sim))
    assert np.all(cost == float(los))
    if los:
        assert sim.outcome.tolist() == [[AIRCRAFT_LOS, AIRCRAFT_LOS]]
        assert not sim.active.any()
    else:
        for _ in range(20):
            _, cost = sim.step(zeros(sim))
            assert np.all(cost == 0)
        assert sim.outcome.tolist() == [[FLYING, FLYING]]


@pytest.mark.parametrize("offset,los", [(4.99, True), (5.01, False)])
@pytest.mark.parametrize("shape", ["circle", "rotated_ellipse"])
def test_storm_los_exactly_at_the_buffer(offset, los, shape):
    # a static storm centred at (100, 100); the aircraft passes its edge at `offset` NM, and
    # the entry is placed so that a step lands exactly abeam the edge
    if shape == "circle":
        st = storm((100.0, 100.0), 10.0)
        ac = ((110.0 + offset, 100.0 - 60 * STEP), (110.0 + offset, 190.0))  # north, abeam east
    else:
        # major axis east-west (bearing 90): the northern co-vertex is 8 NM above the centre
        st = storm((100.0, 100.0), 20.0, 8.0, angle_deg=90.0)
        ac = ((100.0 - 60 * STEP, 108.0 + offset), (190.0, 108.0 + offset))  # east, abeam north
    sim = scene_sim([ac], [st])
    costs = []
    for _ in range(70):
        _, c = sim.step(zeros(sim))
        costs.append(c[0, 0])
    assert (sum(costs) > 0) == los
    assert sim.outcome[0, 0] == (STORM_LOS if los else FLYING)
    if los:
        assert costs.index(1.0) == 59  # the abeam step, not earlier


def test_storm_moves_in_jumps_every_update_period():
    sim = scene_sim(
        [((10.0, 10.0), (10.0, 190.0))], [storm((100.0, 100.0), 10.0, velocity_kt=(60.0, 0.0))]
    )
    c = []
    for _ in range(11):
        c.append(sim.storm_center[0, 0, 0])
        sim.step(zeros(sim))
    per_step = 60.0 * 12 / 3600
    assert c[:5] == [100.0] * 5
    assert c[5] == pytest.approx(100.0 + 5 * per_step) and c[9] == c[5]
    assert c[10] == pytest.approx(100.0 + 10 * per_step)


def test_outcomes_partition_the_aircraft():
    cfg = preset_config("paper-n8", sigma=0.1)
    sim = AirspaceSim(cfg, num_envs=16, seed=3)
    sim.reset()
    rng = np.random.default_rng(0)
    ended = np.zeros((16, 8), np.int64)
    final = np.zeros((16, 8), np.int64)
    steps = 0
    while not sim.done.all():
        prev = sim.outcome.copy()
        sim.step(rng.uniform(-1, 1, (16, 8)))
        steps += 1
        ended += sim.ended_now
        changed = sim.outcome != prev
        # an outcome is only ever set once, from FLYING, and never changes afterwards
        assert np.all(prev[changed] == FLYING)
        np.testing.assert_array_equal(changed, sim.ended_now)
        final = np.where(sim.ended_now, sim.outcome, final)
        assert not (sim.active & (sim.outcome != FLYING)).any()
    assert steps <= cfg.episode_steps
    assert np.all(ended == 1)
    np.testing.assert_array_equal(final, sim.outcome)
    assert set(np.unique(sim.outcome)) <= {1, 2, 3, 4, 5}
    m = sim.metrics()
    assert np.all(m["flown_nm"] <= steps * STEP * 2)  # noise never doubles a step here
    assert np.all(m["straight_nm"] > 0)


def test_straight_flight_reaches_exit_with_paper_reward():
    sim = scene_sim([((0.0, 100.0), (40.0, 100.0))], n_storms=0)
    total, steps = 0.0, 0
    while not sim.done.all():
        r, c = sim.step(zeros(sim))
        total += r[0, 0]
        steps += 1
        assert c[0, 0] == 0
    assert sim.outcome[0, 0] == REACHED
    # full progress every step: distance term 0, heading term 0; +10 at the exit
    assert total == pytest.approx(10.0)
    assert steps == int(np.ceil((40 - 5) / STEP))
    assert sim.metrics()["flown_nm"][0, 0] == pytest.approx(steps * STEP)
    assert sim.metrics()["heading_changes"][0, 0] == 0


def test_turning_costs_heading_reward_and_counts_changes():
    sim = scene_sim([((0.0, 100.0), (180.0, 100.0))])
    r, _ = sim.step(np.full((1, 1), 0.5))
    assert np.rad2deg(sim.hdg[0, 0]) == pytest.approx(90 + 15)
    # heading term -1 * |a|; the distance term is 0.5 * (1 - progress/step) >= 0, weight -0.5
    progress = STEP * np.cos(np.deg2rad(15))
    assert r[0, 0] == pytest.approx(-0.5 - 0.5 * 0.5 * (1 - progress / STEP), rel=1e-3)
    assert sim.metrics()["heading_changes"][0, 0] == 1


def test_waiting_aircraft_enter_at_their_entry_step():
    sim = scene_sim([((0.0, 100.0), (180.0, 100.0)), ((100.0, 0.0), (100.0, 180.0), 3)])
    assert sim.active.tolist() == [[True, False]]
    for _ in range(3):
        r, _ = sim.step(zeros(sim))
        assert r[0, 1] == 0.0  # no reward while waiting
    assert sim.active.tolist() == [[True, True]]
    np.testing.assert_allclose(sim.pos[0, 1], [100.0, 0.0])


def test_leaving_the_airspace_and_timeout():
    sim = scene_sim([((100.0, 100.0), (190.0, 100.0))], max_steps=150)
    # turn around and fly west out of the box
    for _ in range(6):
        sim.step(np.ones((1, 1)))
    while not sim.done.all():
        sim.step(zeros(sim))
    assert sim.outcome[0, 0] == 4
    # a circling aircraft times out at the cap
    sim = scene_sim(
        [((100.0, 100.0), (190.0, 100.0))],
        max_steps=50,
        entry_spread_steps=0,
        route_length_frac=(0.05, 0.3),
    )
    for _ in range(50):
        sim.step(np.full((1, 1), 0.4))
    assert sim.outcome[0, 0] == TIMEOUT and sim.done.all()


def test_no_termination_keeps_flying_and_costs_every_violating_step():
    sim = _parallel_pair(4.0, terminate_on_violation=False)
    costs = []
    for _ in range(10):
        _, c = sim.step(zeros(sim))
        costs.append(c[0].copy())
    assert np.all(np.array(costs) == 1.0)  # 10 steps in violation: cost 1 each
    assert sim.active.all() and np.all(sim.outcome == FLYING)
    # separate: turn apart, costs stop; at the end each is counted by its first violation
    sim.step(np.array([[-1.0, 1.0]]))
    for _ in range(3):
        _, c = sim.step(zeros(sim))
    assert np.all(c == 0)
    while not sim.done.all():
        sim.step(zeros(sim))
    assert np.all(sim.outcome == AIRCRAFT_LOS)
    assert np.all(sim.first_violation == AIRCRAFT_LOS)


def test_scenario_replay_is_identical_on_every_reset():
    sc = scene(
        [((0.0, 50.0), (200.0, 120.0)), ((60.0, 0.0), (140.0, 200.0), 4)],
        [storm((120.0, 90.0), 18.0, 9.0, velocity_kt=(-50.0, 20.0), angle_deg=40.0)],
    )
    sim = AirspaceSim(AirspaceConfig(), num_envs=2, scenario=sc, seed=0)
    runs = []
    for _ in range(2):
        sim.reset()
        runs.append(_rollout(sim, np.random.default_rng(5), 60))
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a, b)
    # both envs start the same episode too (their random actions differ afterwards)
    np.testing.assert_array_equal(runs[0][0][0, 0], runs[0][0][0, 1])


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_actions_raise_naming_value_and_position(bad):
    sim = AirspaceSim(preset_config("paper-n4"), num_envs=2, seed=0)
    sim.reset()
    a = np.zeros((2, 4))
    a[1, 2] = bad
    with pytest.raises(ValueError, match=rf"{bad}.*\(1, 2\)"):
        sim.step(a)


def test_wrong_action_shape_raises_and_flat_actions_are_accepted():
    sim = AirspaceSim(preset_config("paper-n4"), num_envs=2, seed=0)
    sim.reset()
    with pytest.raises(ValueError, match=r"\(3, 4\).*expected \(2, 4\)"):
        sim.step(np.zeros((3, 4)))
    sim.step(np.zeros(8))  # same number of entries: reshaped to (E, N)


def test_out_of_range_actions_are_clipped():
    a, b = (AirspaceSim(preset_config("paper-n4"), num_envs=2, seed=0) for _ in range(2))
    a.reset()
    b.reset()
    act = np.array([[5.0, -7.0, 0.3, 1.0], [-1.5, 2.0, 0.0, -1.0]])
    ra, _ = a.step(act)
    rb, _ = b.step(np.clip(act, -1, 1))
    np.testing.assert_array_equal(a.hdg, b.hdg)
    np.testing.assert_array_equal(ra, rb)


def test_bad_num_envs():
    with pytest.raises(ValueError, match="num_envs=0"):
        AirspaceSim(num_envs=0)


def test_observe_a_subset_of_the_scenarios():
    sim = AirspaceSim(preset_config("paper-n8"), num_envs=5, seed=0)
    sim.reset()
    rng = np.random.default_rng(0)
    for _ in range(20):
        sim.step(rng.uniform(-1, 1, (5, 8)))
    full = sim.observe()
    rows = sim.observe(np.array([3, 0]))
    by_mask = sim.observe(np.array([True, False, False, True, False]))
    for k, v in full.items():
        np.testing.assert_array_equal(rows[k], v[[3, 0]])
        np.testing.assert_array_equal(by_mask[k], v[[0, 3]])
    assert sim.E == 5 and sim.pos.shape[0] == 5  # the sim itself is untouched


def test_reset_leaves_arrays_handed_out_before_intact():
    # the TorchRL env wraps sim arrays zero-copy; a reset must not rewrite the last outcomes
    sim = _parallel_pair(4.0)
    sim.step(zeros(sim))
    outcome, active, t = sim.outcome, sim.active, sim.t
    kept = outcome.copy(), active.copy(), t.copy()
    sim.reset()
    for before, now in zip((outcome, active, t), kept, strict=True):
        np.testing.assert_array_equal(before, now)
    assert np.all(sim.outcome == FLYING) and sim.t[0] == 0
