"""Space-time FMT* (Janson et al. 2015) for cooperative rerouting around moving storm cells.

The planner is the Fast Marching Tree of Janson, Schmerling, Clark and Pavone (IJRR 2015),
unchanged in its structure, run in space-time: because every aircraft flies at one constant
speed, a node's cost-to-come fixes its arrival time (``t0 + cost / step_nm`` steps), so each
lazily chosen edge is checked, at every simulator step it spans, against

* the storm ellipses at their forecast positions (the simulator moves a cell by its velocity
  times the elapsed time every ``storm_update_steps``; the forecast does the same from the
  cell's current centre and velocity), grown by ``storm_buffer_nm + storm_margin_nm``;
* the planned positions of the aircraft already planned, closer than ``separation_nm +
  separation_margin_nm`` being a conflict;
* the episode's step cap (a node reached after it is useless).

Aircraft are planned in priority order (entry time, then index): each plans when it enters,
against the plans of those already flying. :class:`FMTPolicy` follows the plans with a
pure-pursuit tracker limited to ``max_turn_deg`` per step and replans an aircraft when it is
off its plan by more than ``replan_tol_nm`` (position noise), when the storm forecast changes
(an observed cell centre differs from the forecast it planned with by more than
``forecast_tol_nm``), when its last plan failed (after ``retry_steps``), and optionally every
``replan_every_steps``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from storm_airspace import AirspaceConfig

from torchrl_maf import keys

from ._common import PlannerPolicy, TrafficPicture
from ._fmt_star_kernels import fmt_search
from ._fmt_star_roadmap import neighbour_table, with_endpoints

__all__ = ["FMTStarPlanner", "FMTPolicy", "StormForecast", "Plan", "fmt_radius"]


def fmt_radius(n: int, area: float, *, eta: float = 0.1, d: int = 2) -> float:
    """FMT*'s connection radius ``r_n = gamma (log n / n)^(1/d)``.

    ``gamma = (1 + eta) 2 (1/d)^(1/d) (mu(X_free) / zeta_d)^(1/d)`` with ``zeta_d`` the volume
    of the unit ball (pi in 2-D) and ``mu(X_free)`` taken as the whole box (the storms move,
    so no part of the plane is obstacle for all time).

    Example:
        >>> round(fmt_radius(2000, 200 * 200), 1)
        10.8
    """
    zeta = math.pi ** (d / 2) / math.gamma(d / 2 + 1)
    gamma = (1 + eta) * 2 * (1 / d) ** (1 / d) * (area / zeta) ** (1 / d)
    return gamma * (math.log(n) / n) ** (1 / d)


@dataclass
class StormForecast:
    """Where the storm cells will be: centres now, velocities, shapes (one scenario).

    Attributes:
        t_now: the step of ``center``.
        center: [S, 2] centres at ``t_now`` (NM).
        velocity: [S, 2] NM per step.
        a, b: [S] semi-axes (NM); ang: [S] compass bearing of the major axis (rad).
        update_steps: the cells jump every this many steps (the simulator's rule).
    """

    t_now: int
    center: np.ndarray
    velocity: np.ndarray
    a: np.ndarray
    b: np.ndarray
    ang: np.ndarray
    update_steps: int = 1

    def at(self, steps: np.ndarray) -> np.ndarray:
        """Centres [..., S, 2] at absolute integer ``steps`` [...]."""
        u = self.update_steps
        dt = (steps - steps % u) - (self.t_now - self.t_now % u)
        return self.center + self.velocity * np.asarray(dt, np.float64)[..., None, None]


@dataclass
class Plan:
    """One aircraft's plan: waypoints and its positions at every step from ``t0``.

    Attributes:
        waypoints: [K, 2] the tree path from the start to the goal (NM).
        positions: [T, 2] the position at steps ``t0, t0 + 1, ...`` flying the path at the
            constant speed (the last one is where the aircraft reaches its exit).
        t0: the step the plan starts at.
        success: whether FMT* reached the goal; a failed plan flies to the tree node closest
            to the goal, then straight on to it.
        plan_time_s: wall time of the call.
        expanded: nodes expanded (FMT*'s ``z``).
    """

    waypoints: np.ndarray
    positions: np.ndarray
    t0: int
    success: bool
    plan_time_s: float
    expanded: int


def _resample(waypoints: np.ndarray, step: float, stop_radius: float) -> np.ndarray:
    """Positions every ``step`` NM along the polyline, up to within ``stop_radius`` of its end
    (where the simulator takes the aircraft out)."""
    seg = np.diff(waypoints, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    total = cum[-1]
    stop = max(total - stop_radius, 0.0)
    s = np.arange(0.0, stop + step, step)
    s = s[s <= stop + step - 1e-9]
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg_len) - 1)
    f = np.where(seg_len[k] > 0, (s - cum[k]) / np.maximum(seg_len[k], 1e-12), 0.0)
    f = np.clip(f, 0.0, 1.0)
    return waypoints[k] + f[:, None] * seg[k]


def _waypoints(
    P: np.ndarray,
    cost: np.ndarray,
    parent: np.ndarray,
    success: bool,
    S: int,
    G: int,
    goal: np.ndarray,
) -> np.ndarray:
    """The tree path from the start ``S`` to the goal ``G`` (points ``P``); without
    ``success``, to the reached node closest to the goal, then the goal."""
    if success:
        end = G
    else:
        reached = np.flatnonzero(np.isfinite(cost))
        end = int(reached[np.argmin(np.hypot(*(P[reached] - goal).T))])
    path = [end]
    while path[-1] != S:
        path.append(int(parent[path[-1]]))
    wps = P[path[::-1]]
    if not success:
        wps = np.concatenate([wps, goal[None]])
    return wps


class FMTStarPlanner:
    """FMT* in space-time for one aircraft at a time, with a fixed sample set.

    The ``n_samples`` uniform samples of the box and their ``r_n``-neighbourhoods are drawn
    once (a multi-query roadmap: every aircraft and every replan reuses them; only the start
    and the goal are added per query). The search loop and its collision checks run compiled
    (:func:`~._fmt_star_kernels.fmt_search`, numba), each edge checked step by step with an early
    exit at its first conflict; plans are those of the batched numpy loop it replaced, bit
    for bit (``tests/test_planners.py`` holds that loop's results on fixed queries).

    Args:
        config: the env's AirspaceConfig (box, speed, separation, buffer, step cap).
        n_samples: FMT*'s n (default 1000: ``r_n`` is 14.6 NM in a 200x200 NM box).
        eta: the radius multiplier's slack, ``gamma = (1 + eta) * gamma*`` (Janson et al.).
        radius_nm: override ``r_n`` directly (None: from ``n_samples`` and ``eta``).
        separation_margin_nm: extra aircraft-aircraft separation for planned trajectories
            (covers tracking error at the turns).
        storm_margin_nm: extra storm buffer (covers the cells' jumps and the tracker).
        max_edge_turn_deg: largest heading change between consecutive edges (and between the
            current heading and the first edge); None: no limit.
        boundary_margin_nm: samples keep this far inside the box, so that the tracker does
            not cut a corner out of the airspace.
        seed: seed of the sample set.

    Example:
        >>> import numpy as np
        >>> from storm_airspace import AirspaceConfig
        >>> planner = FMTStarPlanner(config=AirspaceConfig(n_aircraft=1, n_storms=1), seed=0)
        >>> storms = StormForecast(0, np.array([[100.0, 100.0]]), np.zeros((1, 2)),
        ...                        np.array([20.0]), np.array([15.0]), np.zeros(1))
        >>> plan = planner.plan(np.array([100.0, 10.0]), 0.0, np.array([100.0, 190.0]),
        ...                     t0=0, storms=storms)
        >>> plan.success, bool(np.hypot(*(plan.positions - [100, 100]).T).min() > 22)
        (True, True)
    """

    def __init__(
        self,
        *,
        config: AirspaceConfig | None = None,
        n_samples: int = 1000,
        eta: float = 0.1,
        radius_nm: float | None = None,
        separation_margin_nm: float = 2.0,
        storm_margin_nm: float = 2.0,
        max_edge_turn_deg: float | None = 90.0,
        boundary_margin_nm: float = 2.0,
        seed: int = 0,
    ) -> None:
        if config is not None and not isinstance(config, AirspaceConfig):
            raise ValueError(
                f"config={config!r} is invalid: expected a storm_airspace.AirspaceConfig or None"
            )
        if not isinstance(n_samples, int) or isinstance(n_samples, bool) or n_samples < 10:
            raise ValueError(
                f"FMTStarPlanner n_samples={n_samples!r} is invalid: expected an integer >= 10"
            )
        if not (isinstance(eta, (int, float)) and eta > 0):
            raise ValueError(f"FMTStarPlanner eta={eta!r} is invalid: expected a number > 0")
        if radius_nm is not None and not (isinstance(radius_nm, (int, float)) and radius_nm > 0):
            raise ValueError(
                f"FMTStarPlanner radius_nm={radius_nm!r} is invalid: expected a number > 0 or None"
            )
        for name, v in (
            ("separation_margin_nm", separation_margin_nm),
            ("storm_margin_nm", storm_margin_nm),
            ("boundary_margin_nm", boundary_margin_nm),
        ):
            if not (isinstance(v, (int, float)) and v >= 0):
                raise ValueError(f"FMTStarPlanner {name}={v!r} is invalid: expected a number >= 0")
        if max_edge_turn_deg is not None and not (0 < max_edge_turn_deg <= 180):
            raise ValueError(
                f"FMTStarPlanner max_edge_turn_deg={max_edge_turn_deg!r} is "
                "invalid: expected 0 < value <= 180, or None"
            )
        self.config = config or AirspaceConfig()
        cfg = self.config
        w, h = cfg.size_nm
        m = float(boundary_margin_nm)
        self.n_samples = n_samples
        self.eta = float(eta)
        area = (w - 2 * m) * (h - 2 * m)
        self.radius_nm = (
            float(radius_nm) if radius_nm is not None else fmt_radius(n_samples, area, eta=self.eta)
        )
        self.separation_margin_nm = float(separation_margin_nm)
        self.storm_margin_nm = float(storm_margin_nm)
        self.max_edge_turn_deg = max_edge_turn_deg
        self._cos_turn = (
            -2.0 if max_edge_turn_deg is None else math.cos(math.radians(max_edge_turn_deg))
        )
        rng = np.random.default_rng(seed)
        self.samples = rng.uniform([m, m], [w - m, h - m], size=(n_samples, 2))
        # neighbour lists of the samples, padded to the largest degree
        self._tree, self._nbr, self._ndist = neighbour_table(self.samples, self.radius_nm)

    # ------------------------------------------------------------------ edge checks
    def _storm_args(self, storms: StormForecast | None) -> tuple:
        """The forecast as :func:`~._fmt_star_kernels.edge_free` takes it: centres, velocities,
        semi-axes grown by the buffer and margin, the axes' sines and cosines, the step and
        the jump period."""
        if storms is None or not storms.center.shape[0]:
            z2, z1 = np.zeros((0, 2)), np.zeros(0)
            return z2, z2, z1, z1, z1, z1, 0, 1
        g = self.config.storm_buffer_nm + self.storm_margin_nm
        f64 = np.float64
        return (
            np.ascontiguousarray(storms.center, f64),
            np.ascontiguousarray(storms.velocity, f64),
            np.ascontiguousarray(storms.a + g, f64),
            np.ascontiguousarray(storms.b + g, f64),
            np.ascontiguousarray(np.sin(storms.ang), f64),
            np.ascontiguousarray(np.cos(storms.ang), f64),
            int(storms.t_now),
            int(storms.update_steps),
        )

    # ------------------------------------------------------------------ FMT*
    def plan(
        self,
        start: np.ndarray,
        heading: float,
        goal: np.ndarray,
        *,
        t0: int,
        storms: StormForecast | None = None,
        others: np.ndarray | None = None,
        t_others0: int = 0,
        horizon: float | None = None,
    ) -> Plan:
        """Plan one aircraft from ``start`` (at step ``t0``, flying ``heading``) to ``goal``.

        Args:
            start, goal: [2] positions (NM).
            heading: current compass heading (rad); the first edge respects the turn limit.
            t0: the current step.
            storms: the storm forecast (None: no storms).
            others: [M, T, 2] planned positions of the aircraft to keep clear of, at steps
                ``t_others0 + k`` (NaN where that aircraft is not flying).
            t_others0: the step of ``others[:, 0]``.
            horizon: the last step a node may be reached at (default: the episode's last
                step, ``episode_steps - 1``); ``float("inf")`` plans without the time cap.

        Returns:
            The :class:`Plan`; on failure it leads to the tree node closest to the goal and
            straight on from there.
        """
        tic = time.perf_counter()
        cfg = self.config
        V = cfg.step_nm
        horizon = float(cfg.episode_steps - 1) if horizon is None else float(horizon)
        S, G = self.n_samples, self.n_samples + 1
        # neighbour table with start and goal added (the relation stays symmetric)
        P, nbr, ndist = with_endpoints(
            self.samples, self._tree, self._nbr, self._ndist, self.radius_nm, start, goal
        )
        storm_args = self._storm_args(storms)
        if others is None or not others.shape[0]:
            others = np.zeros((0, 1, 2))
        sep = cfg.separation_nm + self.separation_margin_nm
        cost, parent, success, expanded = fmt_search(
            P,
            nbr,
            ndist,
            S,
            G,
            math.sin(heading),
            math.cos(heading),
            int(t0),
            V,
            np.ascontiguousarray(goal, np.float64),
            cfg.exit_radius_nm - 0.5,
            self._cos_turn,
            horizon,
            *storm_args,
            np.ascontiguousarray(others, np.float64),
            int(t_others0),
            sep * sep,
        )
        wps = _waypoints(P, cost, parent, success, S, G, goal)
        positions = _resample(wps, V, cfg.exit_radius_nm - 0.5)
        return Plan(
            waypoints=wps,
            positions=positions,
            t0=int(t0),
            success=success,
            plan_time_s=time.perf_counter() - tic,
            expanded=expanded,
        )


class FMTPolicy(PlannerPolicy):
    """Cooperative space-time FMT* as a policy: plan on entry, track, replan when needed.

    Stateful over the env batch: it keeps one plan per aircraft of each scenario and starts
    afresh in a scenario whose step count goes back to 0 (a reset). Aircraft plan in order of
    entry (then index), each against the plans of every other flying aircraft. The tracker
    steers, at most ``max_turn_deg`` per step, toward the plan point ``lead_steps`` beyond the
    plan point nearest the aircraft.

    Args:
        config: the env's AirspaceConfig (or pass ``env``).
        env: a StormAirspaceEnv to take the config from.
        n_samples, eta, radius_nm, separation_margin_nm, storm_margin_nm,
            max_edge_turn_deg, boundary_margin_nm, seed: the :class:`FMTStarPlanner`'s.
        replan_tol_nm: replan an aircraft farther than this from where its plan has it now.
        forecast_tol_nm: replan a scenario's aircraft when an observed cell centre is this far
            from the forecast they planned with.
        retry_steps: steps before a failed plan is tried again.
        replan_every_steps: also replan every aircraft this often (None: never).
        lead_steps: look-ahead of the tracker along the plan (steps). When no
            conflict-free path arrives before the step cap, the aircraft flies toward the
            exit from the tree node closest to it (checking nothing on that last leg).
        state_key, action_key: keys read and written.

    Example:
        >>> from torchrl_maf.envs import StormAirspaceEnv
        >>> env = StormAirspaceEnv(num_envs=2, n_aircraft=3, seed=0)
        >>> policy = FMTPolicy(env=env, n_samples=300)
        >>> td = policy(env.reset())
        >>> td["agents", "action"].shape
        torch.Size([2, 3, 1])
    """

    def __init__(
        self,
        *,
        config: AirspaceConfig | None = None,
        env=None,
        n_samples: int = 1000,
        eta: float = 0.1,
        radius_nm: float | None = None,
        separation_margin_nm: float = 2.0,
        storm_margin_nm: float = 2.0,
        max_edge_turn_deg: float | None = 90.0,
        boundary_margin_nm: float = 2.0,
        replan_tol_nm: float = 2.5,
        forecast_tol_nm: float = 0.5,
        retry_steps: int = 10,
        replan_every_steps: int | None = None,
        lead_steps: int = 2,
        seed: int = 0,
        state_key: str | tuple = keys.STATE,
        action_key: tuple = keys.ACTION,
    ) -> None:
        if env is not None:
            config = env.config
        super().__init__(config=config, state_key=state_key, action_key=action_key)
        self.planner = FMTStarPlanner(
            config=self.config,
            n_samples=n_samples,
            eta=eta,
            radius_nm=radius_nm,
            separation_margin_nm=separation_margin_nm,
            storm_margin_nm=storm_margin_nm,
            max_edge_turn_deg=max_edge_turn_deg,
            boundary_margin_nm=boundary_margin_nm,
            seed=seed,
        )
        for name, v in (("replan_tol_nm", replan_tol_nm), ("forecast_tol_nm", forecast_tol_nm)):
            if not (isinstance(v, (int, float)) and v > 0):
                raise ValueError(f"FMTPolicy {name}={v!r} is invalid: expected a number > 0")
        for name, v in (("retry_steps", retry_steps), ("lead_steps", lead_steps)):
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"FMTPolicy {name}={v!r} is invalid: expected an integer >= 1")
        if replan_every_steps is not None and (
            not isinstance(replan_every_steps, int) or replan_every_steps < 1
        ):
            raise ValueError(
                f"FMTPolicy replan_every_steps={replan_every_steps!r} is invalid: "
                "expected an integer >= 1 or None"
            )
        self.replan_tol_nm = float(replan_tol_nm)
        self.forecast_tol_nm = float(forecast_tol_nm)
        self.retry_steps = retry_steps
        self.replan_every_steps = replan_every_steps
        self.lead_steps = lead_steps
        self._E = None
        self.reset_stats()

    # ------------------------------------------------------------------ bookkeeping
    def reset_stats(self) -> None:
        """Forget the planning statistics (not the plans)."""
        self.plan_times_s: list[float] = []
        self.n_failed = 0
        self.replans = {"entry": 0, "deviation": 0, "forecast": 0, "retry": 0, "periodic": 0}

    def evaluation_stats(self) -> dict:
        """Planning statistics since the last :meth:`reset_stats` (ms per aircraft plan)."""
        t = np.asarray(self.plan_times_s) * 1e3
        return {
            "plans": int(t.size),
            "failed_plans": int(self.n_failed),
            "plan_time_ms_mean": float(t.mean()) if t.size else 0.0,
            "plan_time_ms_p95": float(np.percentile(t, 95)) if t.size else 0.0,
            "plan_time_ms_max": float(t.max()) if t.size else 0.0,
            "plans_by_reason": dict(self.replans),
            "n_samples": self.planner.n_samples,
            "radius_nm": self.planner.radius_nm,
        }

    def _alloc(self, E: int, N: int) -> None:
        T = self.config.episode_steps + 1
        self._E, self._N, self._T = E, N, T
        self._pos = np.full((E, N, T, 2), np.nan)
        self._end = np.full((E, N), -1, np.int64)  # last step with a planned position
        self._has = np.zeros((E, N), bool)
        self._ok = np.zeros((E, N), bool)
        self._t_plan = np.zeros((E, N), np.int64)
        self._t_entry = np.full((E, N), np.iinfo(np.int64).max)
        # the storm forecast each scenario's plans were made with (centres, velocities, step)
        self._fc_set = np.zeros(E, bool)
        self._fc_center: np.ndarray | None = None
        self._fc_v: np.ndarray | None = None
        self._fc_t = np.zeros(E, np.int64)
        self._last_t = np.full(E, -1, np.int64)

    def _reset_env(self, e: int) -> None:
        self._pos[e] = np.nan
        self._end[e] = -1
        self._has[e] = False
        self._ok[e] = False
        self._t_entry[e] = np.iinfo(np.int64).max
        self._fc_set[e] = False

    def _forecast_of(self, pic: TrafficPicture, e: int) -> StormForecast:
        return StormForecast(
            t_now=int(pic.t[e]),
            center=pic.storm_center[e],
            velocity=pic.storm_v[e],
            a=pic.storm_a[e],
            b=pic.storm_b[e],
            ang=pic.storm_ang[e],
            update_steps=self.config.storm_update_steps,
        )

    # ------------------------------------------------------------------ planning
    #: replan reasons by priority (a later one overrides an earlier one for the same aircraft)
    _REASONS = ("", "forecast", "periodic", "retry", "deviation", "entry")

    def _reasons(self, pic: TrafficPicture, live: np.ndarray) -> np.ndarray:
        """[E, N] replan reason (index into ``_REASONS``, 0: none) of every aircraft, for the
        scenarios ``live`` (those with an aircraft flying); updates the entry steps and the
        kept forecasts. Vectorised over the scenarios: per-scenario Python here cost more
        than the compiled planning itself."""
        E, N = pic.pos.shape[:2]
        t = pic.t.astype(np.int64)
        act = pic.active & live[:, None]
        self._t_entry = np.where(act & (self._t_entry > t[:, None]), t[:, None], self._t_entry)
        code = np.zeros((E, N), np.int8)
        has = act & self._has
        # the forecast the plans were made with is kept until the cells leave it
        if self._fc_center is None or self._fc_center.shape != pic.storm_center.shape:
            self._fc_center = np.zeros(pic.storm_center.shape)
            self._fc_v = np.zeros(pic.storm_v.shape)
        new_fc = live & ~self._fc_set
        if pic.storm_center.shape[1]:
            u = self.config.storm_update_steps
            dt = (t - t % u) - (self._fc_t - self._fc_t % u)
            at = self._fc_center + self._fc_v * np.asarray(dt, np.float64)[:, None, None]
            err = np.hypot(*(at - pic.storm_center).transpose(2, 0, 1)).max(-1)
            moved = live & self._fc_set & (err > self.forecast_tol_nm)
            code[has & moved[:, None]] = 1
            new_fc |= moved
        self._fc_center[new_fc] = pic.storm_center[new_fc]
        self._fc_v[new_fc] = pic.storm_v[new_fc]
        self._fc_t[new_fc] = t[new_fc]
        self._fc_set |= new_fc
        idx = np.clip(t, 0, self._T - 1)
        here = self._pos[np.arange(E), :, idx]  # [E, N, 2]: where the plans have them now
        dev = np.hypot(*(pic.pos - here).transpose(2, 0, 1))
        dev = np.where(np.isnan(dev), 0.0, dev)
        since = t[:, None] - self._t_plan
        if self.replan_every_steps is not None:
            code[has & (since >= self.replan_every_steps)] = 2
        code[has & ~self._ok & (since >= self.retry_steps)] = 3
        code[has & (dev > self.replan_tol_nm)] = 4
        code[act & ~self._has] = 5
        return code

    def _replan(self, pic: TrafficPicture, e: int, code: np.ndarray) -> None:
        """Plan scenario ``e``'s aircraft with a reason (``code`` [N]) in priority order."""
        t = int(pic.t[e])
        act = pic.active[e]
        fc = self._forecast_of(pic, e)
        todo = np.flatnonzero(code)
        order = todo[np.lexsort((todo, self._t_entry[e, todo]))]
        for i in order:
            others = act.copy()
            others[i] = False
            args = (pic.pos[e, i], float(pic.hdg[e, i]), pic.exit[e, i])
            kw = dict(t0=t, storms=fc, others=self._pos[e, others], t_others0=0)
            plan = self.planner.plan(*args, **kw)
            self.plan_times_s.append(plan.plan_time_s)
            self.replans[self._REASONS[code[i]]] += 1
            self.n_failed += int(not plan.success)
            k = min(plan.positions.shape[0], self._T - t)
            self._pos[e, i] = np.nan
            self._pos[e, i, t : t + k] = plan.positions[:k]
            self._end[e, i] = t + k - 1
            self._has[e, i] = True
            self._ok[e, i] = plan.success
            self._t_plan[e, i] = t

    # ------------------------------------------------------------------ acting
    def act(self, pic: TrafficPicture) -> np.ndarray:
        E, N = pic.pos.shape[:2]
        if self._E != E or self._N != N:
            self._alloc(E, N)
        # the step count went back: that scenario was reset
        for e in np.flatnonzero(pic.t < self._last_t):
            self._reset_env(e)
        self._last_t = pic.t.astype(np.int64)
        live = pic.active.any(-1)
        code = self._reasons(pic, live)
        for e in np.flatnonzero(code.any(-1)):
            self._replan(pic, e, code[e])
        # pure pursuit along the plan
        T = self._T
        offs = np.arange(-2, 7)
        idx = np.clip(pic.t[:, None, None] + offs[None, None, :], 0, T - 1)  # [E, 1, W]
        idx = np.broadcast_to(idx, (E, N, offs.size))
        ee = np.arange(E)[:, None, None]
        nn = np.arange(N)[None, :, None]
        pts = self._pos[ee, nn, idx]  # [E, N, W, 2]
        d = np.hypot(*(pts - pic.pos[:, :, None, :]).transpose(3, 0, 1, 2))
        d = np.where(np.isnan(d), np.inf, d)
        # absolute step of the plan point nearest the aircraft
        near = np.take_along_axis(idx, d.argmin(-1)[..., None], -1)[..., 0]
        tgt_i = np.minimum(near + self.lead_steps, np.maximum(self._end, 0))
        target = self._pos[ee[..., 0], nn[..., 0], tgt_i]
        # past the end of its plan (or without one) an aircraft heads for its exit
        usable = np.isfinite(d).any(-1) & np.isfinite(target).all(-1)
        target = np.where(usable[..., None], target, pic.exit)
        vec = target - pic.pos
        heading = np.arctan2(vec[..., 0], vec[..., 1])
        return self.heading_action(pic, heading)
