"""Classical baselines: state decoding, straight line, MVP, space-time FMT*."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from storm_airspace import AirspaceConfig, Scenario
from torchrl.envs.utils import step_mdp

from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.planners import (
    FMTPolicy,
    FMTStarPlanner,
    MVPPolicy,
    StormForecast,
    StraightLinePolicy,
    decode_state,
    fmt_radius,
)

pytestmark = pytest.mark.numerics

HEAD_ON = {
    "size_nm": [100, 100],
    "aircraft": [
        {"entry": [0, 50], "exit": [100, 50], "entry_step": 0},
        {"entry": [100, 50], "exit": [0, 50], "entry_step": 0},
    ],
    "storms": [],
}


def _fly(env, policy):
    """Roll out to the end; returns the [T, E, N, 2] positions and the final outcomes."""
    td = env.reset()
    pos = [env.sim.pos.copy()]
    active = [env.sim.active.copy()]
    with torch.no_grad():
        while not td["done"].all():
            td = step_mdp(env.step(policy(td)))
            pos.append(env.sim.pos.copy())
            active.append(env.sim.active.copy())
    return np.stack(pos), np.stack(active), env.sim.outcome.copy()


def test_decode_state_matches_the_simulator():
    env = StormAirspaceEnv(preset="paper-n4", num_envs=3, seed=1)
    td = env.reset()
    for _ in range(7):
        td = step_mdp(env.step(StraightLinePolicy(config=env.config)(td)))
    pic = decode_state(td["state"].numpy(), env.config)
    sim = env.sim
    np.testing.assert_allclose(pic.pos, sim.pos, atol=1e-3)
    np.testing.assert_allclose(pic.exit, sim.exit, atol=1e-3)
    dh = (pic.hdg - sim.hdg + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(dh).max() < 1e-4
    np.testing.assert_allclose(pic.storm_center, sim.storm_center, atol=1e-3)
    np.testing.assert_allclose(pic.storm_v, sim.s_v, atol=1e-5)
    np.testing.assert_allclose(pic.storm_a, sim.s_a, atol=1e-4)
    da = (pic.storm_ang - sim.s_ang + np.pi / 2) % np.pi - np.pi / 2
    assert np.abs(da).max() < 1e-4
    assert (pic.t == sim.t).all()
    assert (pic.active == sim.active).all()


def test_decode_state_rejects_a_config_of_another_size():
    env = StormAirspaceEnv(preset="paper-n4", num_envs=1, seed=0)
    with pytest.raises(ValueError, match="n_aircraft=8"):
        decode_state(env.reset()["state"].numpy(), AirspaceConfig(n_aircraft=8))


def test_straight_line_turns_toward_the_exit_clipped():
    env = StormAirspaceEnv(preset="paper-n4", num_envs=2, seed=0)
    td = env.reset()
    env.sim.hdg[:] = (env.sim.hdg + np.pi / 2) % (2 * np.pi)  # 90 deg off: the turn saturates
    td = env._output()
    a = StraightLinePolicy(config=env.config)(td)["agents", "action"]
    assert a.shape == (2, 4, 1)
    assert torch.allclose(a.abs(), torch.ones_like(a))
    assert (a < 0).all()  # turned right of the exit bearing: turn left


def test_mvp_turns_both_aircraft_of_a_head_on_pair_away_and_keeps_them_apart():
    cfg = AirspaceConfig(max_steps=150)
    env = StormAirspaceEnv(cfg, scenario=HEAD_ON, num_envs=1)
    pos, active, outcome = _fly(env, MVPPolicy(config=env.config))
    both = active[:, 0, 0] & active[:, 0, 1]
    gap = np.hypot(*(pos[:, 0, 0] - pos[:, 0, 1]).T)[both]
    assert gap.min() > env.config.separation_nm
    assert (outcome == 1).all(), outcome
    # both left the shared line y = 50, to opposite sides (each turned away from the other)
    dev0 = pos[:, 0, 0, 1] - 50
    dev1 = pos[:, 0, 1, 1] - 50
    assert np.abs(dev0).max() > 2.5 and np.abs(dev1).max() > 2.5
    assert np.sign(dev0[np.argmax(np.abs(dev0))]) == -np.sign(dev1[np.argmax(np.abs(dev1))])
    # the control: flying straight, the same pair loses separation
    env = StormAirspaceEnv(cfg, scenario=HEAD_ON, num_envs=1)
    _, _, outcome = _fly(env, StraightLinePolicy(config=env.config))
    assert (outcome == 2).all()


def test_mvp_without_conflicts_flies_to_the_exit():
    cfg = AirspaceConfig(max_steps=150)
    one = {**HEAD_ON, "aircraft": HEAD_ON["aircraft"][:1]}
    env = StormAirspaceEnv(cfg, scenario=one, num_envs=1)
    pos, _, outcome = _fly(env, MVPPolicy(config=env.config))
    assert outcome[0, 0] == 1
    assert np.abs(pos[:, 0, 0, 1] - 50).max() < 1e-6


def test_planner_arguments_are_validated():
    with pytest.raises(ValueError, match="lookahead_s"):
        MVPPolicy(lookahead_s=-1)
    with pytest.raises(ValueError, match="n_samples"):
        FMTStarPlanner(n_samples=3)
    with pytest.raises(ValueError, match="max_edge_turn_deg"):
        FMTStarPlanner(n_samples=50, max_edge_turn_deg=0)
    with pytest.raises(ValueError, match="config"):
        StraightLinePolicy(config={"n_aircraft": 3})


def test_fmt_radius_matches_janson_formula():
    # n = 2000 in a 200 x 200 NM box with eta = 0.1 gives about 11 NM (DOMAIN.md)
    assert fmt_radius(2000, 200 * 200) == pytest.approx(10.8, abs=0.1)
    assert fmt_radius(500, 200 * 200) > fmt_radius(2000, 200 * 200)


def _grown_inside(p, center, a, b, ang, grow):
    from storm_airspace.geometry import to_ellipse_frame

    q = to_ellipse_frame(p - center, ang)
    return (q[..., 0] / (a + grow)) ** 2 + (q[..., 1] / (b + grow)) ** 2 < 1


def test_fmt_finds_a_path_around_a_static_storm():
    cfg = AirspaceConfig(n_aircraft=1, n_storms=1)
    planner = FMTStarPlanner(config=cfg, n_samples=800, seed=0)
    storms = StormForecast(
        0,
        np.array([[100.0, 90.0]]),
        np.zeros((1, 2)),
        np.array([20.0]),
        np.array([15.0]),
        np.array([0.3]),
    )
    # 160 NM (120 steps): a detour still arrives before the 150-step cap
    start, goal = np.array([100.0, 10.0]), np.array([100.0, 170.0])
    plan = planner.plan(start, 0.0, goal, t0=0, storms=storms)
    assert plan.success
    assert not _grown_inside(
        plan.positions, storms.center[0], 20.0, 15.0, 0.3, cfg.storm_buffer_nm
    ).any()
    np.testing.assert_allclose(plan.positions[0], start)
    # constant speed: consecutive planned positions one step's flight apart (or less at turns)
    step = np.hypot(*np.diff(plan.positions, axis=0).T)
    assert step.max() <= cfg.step_nm + 1e-6
    length = np.hypot(*np.diff(plan.waypoints, axis=0).T).sum()
    assert 160.0 < length < 160.0 * 1.3
    assert plan.plan_time_s > 0


def test_fmt_avoids_a_moving_storm_at_its_forecast_positions():
    cfg = AirspaceConfig(n_aircraft=1, n_storms=1)
    planner = FMTStarPlanner(config=cfg, n_samples=800, seed=1)
    # the cell crosses the straight route from the west, arriving when the aircraft would
    v = np.array([[0.3, 0.0]])  # NM per step (90 kt)
    storms = StormForecast(
        0,
        np.array([[100.0 - 0.3 * 60, 90.0]]),
        v,
        np.array([18.0]),
        np.array([12.0]),
        np.array([0.0]),
        update_steps=5,
    )
    plan = planner.plan(np.array([100.0, 10.0]), 0.0, np.array([100.0, 170.0]), t0=0, storms=storms)
    assert plan.success
    steps = np.arange(plan.positions.shape[0])
    centers = storms.at(steps)[:, 0]
    assert not _grown_inside(plan.positions, centers, 18.0, 12.0, 0.0, cfg.storm_buffer_nm).any()
    # the straight route would have hit it
    straight = np.stack([np.full(steps.size, 100.0), 10.0 + cfg.step_nm * steps], -1)
    assert _grown_inside(straight, centers, 18.0, 12.0, 0.0, cfg.storm_buffer_nm).any()


def test_fmt_respects_an_earlier_aircraft_plan():
    cfg = AirspaceConfig(n_aircraft=2, n_storms=0)
    planner = FMTStarPlanner(config=cfg, n_samples=800, seed=0)
    # the earlier aircraft's plan: due east along y = 100 from step 0 (as its Plan.positions)
    k_first = np.arange(121)
    others = np.stack([20.0 + cfg.step_nm * k_first, np.full(k_first.size, 100.0)], -1)[None]
    start, goal = np.array([100.0, 20.0]), np.array([100.0, 180.0])
    second = planner.plan(start, 0.0, goal, t0=0, others=others, t_others0=0)
    assert second.success
    k = min(second.positions.shape[0], others.shape[1])
    # flown straight, the second would meet the first at the crossing (both 80 NM away)
    straight = np.stack([np.full(k, 100.0), 20.0 + cfg.step_nm * np.arange(k)], -1)
    assert np.hypot(*(straight - others[0, :k]).T).min() < cfg.separation_nm

    def closest(plan):
        k = min(plan.positions.shape[0], others.shape[1])
        return np.hypot(*(plan.positions[:k] - others[0, :k]).T).min()

    assert closest(second) >= cfg.separation_nm + planner.separation_margin_nm - 1e-6


def test_fmt_policy_flies_a_crossing_pair_and_a_storm_without_loss():
    scenario = Scenario.from_dict(
        {
            "size_nm": [200, 200],
            "aircraft": [
                {"entry": [0, 100], "exit": [200, 100], "entry_step": 0},
                {"entry": [100, 0], "exit": [100, 200], "entry_step": 0},
            ],
            "storms": [
                {
                    "center": [150, 100],
                    "velocity_kt": [0, 0],
                    "semi_major_nm": 15,
                    "semi_minor_nm": 10,
                    "angle_deg": 0,
                }
            ],
        }
    )
    env = StormAirspaceEnv(AirspaceConfig(max_steps=200), scenario=scenario, num_envs=1)
    policy = FMTPolicy(env=env, n_samples=600)
    pos, active, outcome = _fly(env, policy)
    assert (outcome == 1).all(), outcome
    stats = policy.evaluation_stats()
    assert stats["plans"] >= 2 and stats["plan_time_ms_mean"] > 0
    assert stats["plans_by_reason"]["entry"] == 2


def test_fmt_policy_replans_when_the_storm_forecast_changes():
    env = StormAirspaceEnv(preset="paper-n4", num_envs=1, seed=3)
    policy = FMTPolicy(env=env, n_samples=300)
    td = env.reset()
    while not td["agents", "active"].any():
        td = step_mdp(env.step(policy(td)))
    policy(td)
    before = policy.replans["forecast"]
    # the cells turn out to be elsewhere than forecast: a new forecast, every flyer replans
    state = td["state"].clone()
    n = 8 * env.config.n_aircraft
    state[:, n : n + 2] += 0.05  # shift the first storm by 5 NM
    td.set("state", state)
    policy(td)
    assert policy.replans["forecast"] - before == int(td["agents", "active"].sum())


def test_fmt_respects_the_time_cap_and_reports_failure():
    cfg = AirspaceConfig(n_aircraft=1, n_storms=0)
    planner = FMTStarPlanner(config=cfg, n_samples=500, seed=0)
    start, goal = np.array([20.0, 100.0]), np.array([180.0, 100.0])  # 160 NM = 120 steps
    late = planner.plan(start, np.pi / 2, goal, t0=0, horizon=100.0)
    assert not late.success
    # the fallback still leads toward the goal, from the tree node closest to it
    assert np.hypot(*(late.waypoints[-1] - goal)) < 1e-9
    assert planner.plan(start, np.pi / 2, goal, t0=0, horizon=float("inf")).success
    assert planner.plan(start, np.pi / 2, goal, t0=0).success  # the default cap: 149 steps


def _fmt_queries(forecast_cls, n=12, seed=7):
    """Random planning queries (storms, earlier plans, caps) from a fixed stream."""
    rng = np.random.default_rng(seed)
    out = []
    for q in range(n):
        S, M = int(rng.integers(0, 5)), int(rng.integers(0, 5))
        storms = None
        if S:
            storms = forecast_cls(
                int(rng.integers(0, 40)),
                rng.uniform(20, 180, (S, 2)),
                rng.normal(0, 0.3, (S, 2)),
                rng.uniform(10, 30, S),
                rng.uniform(5, 10, S),
                rng.uniform(0, np.pi, S),
                update_steps=int(rng.integers(1, 4)),
            )
        others = None
        if M:
            others = np.full((M, 300, 2), np.nan)
            for m in range(M):
                a0, a1, t1 = rng.uniform(0, 200, 2), rng.uniform(0, 200, 2), rng.integers(0, 30)
                others[m, t1 : t1 + 150] = a0 + np.linspace(0, 1, 150)[:, None] * (a1 - a0)
        start, goal = rng.uniform(5, 195, 2), rng.uniform(5, 195, 2)
        kw = dict(
            t0=int(rng.integers(0, 50)),
            storms=storms,
            others=others,
            t_others0=int(rng.integers(0, 5)),
            horizon=[None, None, float("inf"), 60.0][q % 4],
        )
        out.append((start, float(rng.uniform(0, 2 * np.pi)), goal, kw))
    return out


def _path_ids(planner, plan, start, goal):
    """The plan's waypoints as node ids: sample index, -1 the start, -2 the goal."""
    ids = []
    for w in plan.waypoints:
        hit = np.flatnonzero((planner.samples == w).all(-1))
        ids.append(int(hit[0]) if hit.size else (-1 if (w == start).all() else -2))
        assert hit.size or (w == start).all() or (w == goal).all()
    return ids


# (success, expanded, path) of each query of _fmt_queries(), computed by the batched numpy
# FMT* loop that the compiled kernel replaced (commit 4c27710's fmt.py): the kernel must
# reproduce that loop's plans exactly, ties and float rounding included
_FMT_EXPECTED = {
    "turn90": [
        (True, 353, [-1, 125, 501, 111, 282, 114, 5, 245, 454, 535, 43, 582, -2]),
        (True, 437, [-1, 515, 358, 168, 200, 389, 241, 559, 28, 103, 477, 298, 100, 147, -2]),
        (True, 326, [-1, 599, 127, 278, 13, 463, 111, 207, 499, 574, 28, -2]),
        (False, 27, [-1, 557, 416, -2]),
        (True, 122, [-1, 184, 586, 1, 569, 286, -2]),
        (True, 170, [-1, 71, 442, 304, 49, 196, -2]),
        (True, 307, [-1, 446, 294, 573, 356, 505, 400, 324, -2]),
        (False, 48, [-1, 315, 171, 430, -2]),
        (
            False,
            337,
            [-1, 420, 254, 236, 367, 37, 76, 331, 584, 531, 454, 208, 6, 207, 221, 471, -2],
        ),
        (True, 13, [-1, 154, -2]),
        (True, 282, [-1, 228, 502, 103, 560, 316, 97, -2]),
        (False, 24, [-1, 222, 525, -2]),
    ],
    "noturn": [
        (True, 362, [-1, 476, 540, 221, 207, 309, 5, 245, 454, 535, 43, 582, -2]),
        (True, 442, [-1, 332, 131, 74, 165, 241, 559, 28, 103, 477, 298, 100, 147, -2]),
        (True, 316, [-1, 257, 511, 587, 288, 111, 207, 499, 574, 28, -2]),
        (False, 40, [-1, 557, 416, -2]),
        (True, 142, [-1, 184, 586, 1, 569, 286, -2]),
        (True, 171, [-1, 71, 442, 304, 49, 196, -2]),
        (True, 243, [-1, 174, 552, 356, 505, 400, 324, -2]),
        (False, 70, [-1, 424, 174, 217, -2]),
        (
            False,
            348,
            [-1, 420, 254, 236, 367, 37, 76, 331, 584, 531, 454, 208, 6, 207, 221, 471, -2],
        ),
        (True, 37, [-1, 154, -2]),
        (True, 196, [-1, 126, 220, 280, 338, 553, -2]),
        (False, 33, [-1, 485, 148, -2]),
    ],
}


@pytest.mark.parametrize("variant", ["turn90", "noturn"])
def test_fmt_kernel_reproduces_the_numpy_loop_on_fixed_queries(variant):
    cfg = AirspaceConfig(n_aircraft=8, n_storms=4)
    turn = 90.0 if variant == "turn90" else None
    planner = FMTStarPlanner(config=cfg, n_samples=600, seed=3, max_edge_turn_deg=turn)
    got = []
    for start, heading, goal, kw in _fmt_queries(StormForecast):
        plan = planner.plan(start, heading, goal, **kw)
        got.append((plan.success, plan.expanded, _path_ids(planner, plan, start, goal)))
    assert got == _FMT_EXPECTED[variant]


def _fmt_policy_trace(policy_cls, steps=160):
    """Drive an FMT policy through resets, position noise and perturbed storm forecasts;
    returns its plan counts and the sums of its actions and of their magnitudes."""
    env = StormAirspaceEnv(preset="stress-n8", num_envs=3, seed=5, sigma=0.3)
    policy = policy_cls(config=env.config, n_samples=400, replan_every_steps=25)
    rng = np.random.default_rng(5)
    n, s = 8 * env.config.n_aircraft, env.config.n_storms
    td, total, total_abs = env.reset(), 0.0, 0.0
    for _ in range(steps):
        if rng.random() < 0.15:  # storms off the forecast in some scenarios
            state = td["state"].clone()
            rows = torch.as_tensor(rng.random(3) < 0.5)
            jump = rng.normal(0, 0.007, (int(rows.sum()), s))  # about 0.7 NM
            state[rows, n : n + 8 * s : 8] += torch.as_tensor(jump, dtype=state.dtype)
            td.set("state", state)
        td = policy(td)
        a = td["agents", "action"].double()
        total, total_abs = total + float(a.sum()), total_abs + float(a.abs().sum())
        _, td = env.step_and_maybe_reset(td)
    stats = policy.evaluation_stats()
    return stats["plans_by_reason"], stats["failed_plans"], total, total_abs


# _fmt_policy_trace(FMTPolicy) computed with FMTPolicy before its replan triggers were
# vectorised and its search compiled (commit 4c27710's fmt.py)
_FMT_POLICY_EXPECTED = (
    {"entry": 37, "deviation": 19, "forecast": 274, "retry": 10, "periodic": 18},
    39,
    1.5170327313749454,
    140.52202312370085,
)


def test_fmt_policy_replans_as_before_through_resets_noise_and_forecast_changes():
    reasons, failed, total, total_abs = _fmt_policy_trace(FMTPolicy)
    assert (reasons, failed) == _FMT_POLICY_EXPECTED[:2]
    assert min(reasons.values()) > 0  # every trigger was exercised
    assert total == pytest.approx(_FMT_POLICY_EXPECTED[2], abs=1e-9)
    assert total_abs == pytest.approx(_FMT_POLICY_EXPECTED[3], abs=1e-9)
