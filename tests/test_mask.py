"""The time-dependent action mask on hand-made scenes, and its conservativeness.

Bins are absolute compass headings: bin k covers [30k, 30k + 30) deg, so east (90 deg) is
the first heading of bin 3 and bin 2 ends just short of it.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import scene_sim, storm
from storm_airspace import AirspaceConfig, AirspaceSim, Scenario

pytestmark = pytest.mark.numerics

UNSAFE, UNDESIRED, DESIRED = 0.0, 0.5, 1.0


def test_head_on_pair_blocks_the_bins_toward_each_other():
    # A flies east from x=75, B flies west from x=125, both on y=100: 50 NM apart
    sim = scene_sim([((75.0, 100.0), (200.0, 100.0)), ((125.0, 100.0), (0.0, 100.0))], n_storms=0)
    m = sim.action_mask()[0]
    assert m[0, 2] == UNSAFE and m[0, 3] == UNSAFE  # A: 60..120 deg, toward B
    assert m[1, 8] == UNSAFE and m[1, 9] == UNSAFE  # B: 240..300 deg, toward A
    # lateral escapes stay open: A north (bin 0) or south (bin 5), B likewise
    for k in (0, 5, 6, 11):
        assert m[0, k] > UNSAFE and m[1, k] > UNSAFE
    # flying away is safe for both
    assert m[0, 8] > UNSAFE and m[1, 3] > UNSAFE


def test_head_on_pair_far_apart_is_all_clear():
    sim = scene_sim(
        [((0.0, 100.0), (200.0, 100.0)), ((200.0, 100.0), (0.0, 100.0))],
        n_storms=0,
        mask_boundary=False,
    )
    m = sim.action_mask()[0]
    assert np.all(m > UNSAFE)  # 200 NM apart: beyond the 30 NM look-ahead of either
    assert m[0, 2] == DESIRED and m[0, 3] == DESIRED and m[0, 0] == UNDESIRED


def test_crossing_pair_blocks_the_current_heading_but_not_the_turn_away():
    # A east from (80, 100), B north from (100, 80): both reach (100, 100) after 15 steps
    sim = scene_sim([((80.0, 100.0), (200.0, 100.0)), ((100.0, 80.0), (100.0, 200.0))], n_storms=0)
    m = sim.action_mask()[0]
    assert sim.candidate_bin(np.zeros((1, 2))).tolist() == [[3, 0]]
    assert m[0, 3] == UNSAFE and m[1, 0] == UNSAFE
    # A turning north flies parallel to B 20 NM west of it; B turning west passes behind A
    assert m[0, 0] > UNSAFE and m[0, 11] > UNSAFE
    assert m[1, 9] > UNSAFE
    # the scene is a real conflict: flown straight, both lose separation
    for _ in range(20):
        sim.step(np.zeros((1, 2)))
    assert sim.outcome.tolist() == [[2, 2]]


def test_storm_across_the_route_blocks_bins_into_it():
    # aircraft east along y=100 from x=20; a static storm of radius 10 NM at (60, 100)
    sim = scene_sim([((20.0, 100.0), (180.0, 100.0))], [storm((60.0, 100.0), 10.0)])
    m = sim.action_mask()[0, 0]
    assert m[2] == UNSAFE and m[3] == UNSAFE  # 60..120 deg: into the storm
    assert m[0] > UNSAFE and m[5] > UNSAFE and m[6] > UNSAFE and m[9] > UNSAFE
    # the storm clear of the route: the two bins around the exit bearing are desired
    sim = scene_sim([((20.0, 100.0), (180.0, 100.0))], [storm((60.0, 170.0), 10.0)])
    m = sim.action_mask()[0, 0]
    assert m[2] == DESIRED and m[3] == DESIRED
    assert set(np.delete(m, [2, 3]).tolist()) == {UNDESIRED}


def test_moving_storm_is_judged_where_it_will_be():
    # aircraft east along y=100 from x=50; a storm of radius 8 NM at (70, 116): grown by the
    # 5 NM buffer and a 1 NM margin (14 NM) it clears the route by 2 NM if static, but moving
    # south at 90 kt it covers the route when the aircraft gets there (15 steps later)
    route = [((50.0, 100.0), (180.0, 100.0))]
    here = dict(center=(70.0, 116.0), a=8.0)

    def mask(**kw):
        return scene_sim(route, [storm(**here, **kw)], mask_margin_nm=1.0).action_mask()[0, 0]

    static, south, north = mask(), mask(velocity_kt=(0.0, -90.0)), mask(velocity_kt=(0.0, 90.0))
    assert static[3] > UNSAFE and north[3] > UNSAFE
    assert south[3] == UNSAFE
    assert static[2] == UNSAFE  # turning north-east flies into it either way


def test_finished_and_waiting_aircraft_do_not_block_others():
    # B waits (enters at step 100) on A's route: not an obstacle yet
    sim = scene_sim(
        [((20.0, 100.0), (180.0, 100.0)), ((40.0, 100.0), (40.0, 0.0), 100)], n_storms=0
    )
    assert np.all(sim.action_mask()[0, 0] > UNSAFE)


def test_candidate_bin_of_actions():
    sim = scene_sim([((20.0, 100.0), (180.0, 100.0))], n_storms=0)  # heading exactly 90
    a = np.array([[-1.0]]), np.array([[0.0]]), np.array([[0.999]]), np.array([[-0.01]])
    assert [int(sim.candidate_bin(x)[0, 0]) for x in a] == [2, 3, 3, 2]


# ---------------------------------------------------------------------------- conservativeness

_STATE = (
    "t",
    "pos",
    "hdg",
    "entry",
    "exit",
    "entry_step",
    "outcome",
    "active",
    "first_violation",
    "flown_nm",
    "heading_changes",
    "s_c0",
    "s_v",
    "s_a",
    "s_b",
    "s_ang",
    "storm_dist",
)


def _random_scene(rng, n=6, s=3, size=120.0) -> Scenario:
    """A crowded box: aircraft anywhere, storms of the configured sizes and speeds."""
    ac = []
    for _ in range(n):
        e = rng.uniform(10, size - 10, 2)
        x = rng.uniform(0, size, 2)
        while np.hypot(*(x - e)) < 30:
            x = rng.uniform(0, size, 2)
        ac.append({"entry": e.tolist(), "exit": x.tolist(), "entry_step": 0})
    st = []
    for _ in range(s):
        a = rng.uniform(10, 25)
        speed, course = rng.uniform(50, 90), rng.uniform(0, 2 * np.pi)
        st.append(
            {
                "center": rng.uniform(0, size, 2).tolist(),
                "velocity_kt": [speed * np.sin(course), speed * np.cos(course)],
                "semi_major_nm": a,
                "semi_minor_nm": a * rng.uniform(0.4, 0.8),
                "angle_deg": rng.uniform(0, 180),
            }
        )
    return Scenario.from_dict({"size_nm": [size, size], "aircraft": ac, "storms": st})


def _check_state(seed: int, fallback: int = 0):
    """Mask of one random state, then every (aircraft, sample heading) flown straight in its
    own copy of the state for the look-ahead. Returns (safe, violated, trapped) per copy:
    trapped marks aircraft whose full look-ahead found no safe bin (``fallback`` > 0 then
    shortens it)."""
    rng = np.random.default_rng(seed)
    sc = _random_scene(rng)
    cfg = AirspaceConfig(
        terminate_on_violation=False,
        max_steps=200,
        entry_spread_steps=0,
        mask_fallback_levels=fallback,
    )
    base = AirspaceSim(cfg, num_envs=1, scenario=sc)
    base.reset()
    for _ in range(seed % 5):  # every phase of the storms' 5-step jumps
        base.step(np.zeros((1, base.N)))
    mask = base.action_mask()[0]
    full = AirspaceSim(replace(cfg, mask_fallback_levels=0), num_envs=1, scenario=sc)
    for name in _STATE:
        setattr(full, name, getattr(base, name).copy())
    trapped_ac = (full.action_mask()[0] == 0).all(-1)
    B, K = base.B, base._mask_h.size
    alive = np.flatnonzero(base.outcome[0] == 0)
    E = alive.size * K
    big = AirspaceSim(base.cfg, num_envs=E, scenario=sc)
    for name in _STATE:
        setattr(big, name, np.repeat(getattr(base, name), E, axis=0).copy())
    row = np.arange(E)
    ii = np.repeat(alive, K)
    kk = np.tile(np.arange(K), alive.size)
    big.hdg[row, ii] = base._mask_h[kk]  # fly this sample heading from the next step on
    steps = int(cfg.probe_range_nm / cfg.step_nm)
    violated = np.zeros((steps, E), bool)
    for t in range(steps):
        was = big.active[row, ii].copy()
        _, cost = big.step(np.zeros((E, base.N)))
        violated[t] = was & (cost[row, ii] > 0)
    violated = np.logical_or.accumulate(violated, axis=0)  # [t]: a LOS in steps 1..t+1
    safe = mask[ii, kk // (K // B)] > 0
    if fallback:
        return safe, violated, trapped_ac[ii]
    return safe, violated[-1]


def test_safe_bins_never_lead_to_loss_of_separation():
    safe_total = unsafe_hits = 0
    for seed in range(40):
        safe, violated = _check_state(seed)
        assert not (safe & violated).any(), f"seed {seed}: a safe bin led to a LOS"
        safe_total += safe.sum()
        unsafe_hits += (~safe & violated).sum()
    # the states are crowded enough for the test to mean something
    assert safe_total > 1000 and unsafe_hits > 1000


def test_fallback_look_ahead_shows_the_headings_that_stay_clear_longest():
    """An aircraft with no safe bin at the full look-ahead gets a mask on a halved (then
    quartered) one: its safe bins then keep it clear for at least that long."""
    T = AirspaceConfig().probe_range_nm / AirspaceConfig().step_nm
    trapped_seen = shown = 0
    for seed in range(40):
        safe, violated, trapped = _check_state(seed, fallback=2)
        quarter = violated[int(T / 4) - 1]
        assert not (safe & trapped & quarter).any(), f"seed {seed}: a fallback bin led to a LOS"
        assert not (safe & ~trapped & violated[-1]).any(), f"seed {seed}: a safe bin led to a LOS"
        trapped_seen += trapped.sum()
        shown += (safe & trapped).sum()
    assert trapped_seen > 0 and shown > 0  # the fallback did open headings somewhere


@pytest.mark.slow
def test_safe_bins_never_lead_to_loss_of_separation_many_states():
    for seed in range(40, 600):
        safe, violated = _check_state(seed)
        assert not (safe & violated).any(), f"seed {seed}: a safe bin led to a LOS"


def test_mask_boundary_marks_headings_that_leave_the_box():
    """With mask_boundary (the default), an aircraft 8 NM inside the west edge may not head
    west (its ray leaves the box within mask_boundary_nm = 10), while without the rule those
    bins are safe; 12 NM inside, beyond the boundary look-ahead, west is safe."""
    from storm_airspace import AirspaceConfig, AirspaceSim, Scenario

    sc = Scenario.from_dict(
        {
            "size_nm": [200, 200],
            "aircraft": [{"entry": [8, 100], "exit": [200, 100], "entry_step": 0}],
            "storms": [],
        }
    )
    west = 270 // 30  # bin covering headings [270, 300)
    east = 90 // 30
    for flag, expect_west in ((False, 0.5), (True, 0.0)):
        sim = AirspaceSim(AirspaceConfig(mask_boundary=flag), scenario=sc, seed=0)
        sim.reset()
        mask = sim.action_mask()[0, 0]
        assert mask[west] == expect_west
        assert mask[east] == 1.0
    sim = AirspaceSim(AirspaceConfig(mask_boundary=True), scenario=sc, seed=0)
    sim.reset()
    sim.pos[0, 0, 0] = 12.0
    assert sim.action_mask()[0, 0, west] == 0.5


def test_look_ahead_ends_at_the_exit():
    """A storm just beyond the exit does not close the approach to it: the aircraft finishes
    in the exit disc before it could reach the storm (``mask_stop_at_exit``, the default).
    Without the rule the bin towards the exit is unsafe."""
    u = np.array([np.sin(np.deg2rad(105.0)), np.cos(np.deg2rad(105.0))])  # bin 3's centre
    a = np.array([80.0, 100.0])
    sc = Scenario.from_dict(
        {
            "size_nm": [200, 200],
            "aircraft": [{"entry": a.tolist(), "exit": (a + 12 * u).tolist(), "entry_step": 0}],
            "storms": [
                {
                    "center": (a + 26 * u).tolist(),
                    "velocity_kt": [0, 0],
                    "semi_major_nm": 4,
                    "semi_minor_nm": 3,
                    "angle_deg": 0,
                }
            ],
        }
    )
    for flag, expect in ((True, 1.0), (False, 0.0)):
        sim = AirspaceSim(AirspaceConfig(mask_stop_at_exit=flag), scenario=sc, seed=0)
        sim.reset()
        assert sim.action_mask()[0, 0, 3] == expect
    # and the storm is really reached only after the exit: flying east ends in REACHED
    sim = AirspaceSim(AirspaceConfig(), scenario=sc, seed=0)
    sim.reset()
    while not sim.done.all():
        sim.step(np.zeros((1, 1)))
    assert sim.outcome[0, 0] == 1
