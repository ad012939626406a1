"""The batched airspace simulator: E scenarios x N aircraft, numpy only.

One :meth:`AirspaceSim.step` applies every aircraft's heading change, moves it (paper Eq. 6
and 7 with the multiplicative displacement noise), moves the storms, detects losses of
separation, pays the reward (Eq. 11 to 13) and the cost, and ends aircraft with exactly one
outcome each. :meth:`AirspaceSim.observe` builds the local observations, the time-dependent
action mask and the global state.
"""

from __future__ import annotations

import numpy as np

from .config import AirspaceConfig
from .geometry import (
    ellipse_distance,
    heading_vec,
    ray_box,
    ray_disc,
    ray_ellipse,
    to_ellipse_frame,
    wrap_deg,
)
from .scenario import Scenario, generate_scenario

__all__ = ["AirspaceSim", "FLYING", "REACHED", "AIRCRAFT_LOS", "STORM_LOS", "LEFT", "TIMEOUT"]

FLYING, REACHED, AIRCRAFT_LOS, STORM_LOS, LEFT, TIMEOUT = range(6)


def obs_layout(cfg: AirspaceConfig) -> dict[str, slice]:
    """Named slices of the local observation vector (see docs/environment.md)."""
    parts = [
        ("position", 2), ("heading", 2), ("speed", 1), ("exit_vector", 2), ("exit_distance", 1),
        ("exit_bearing_rel", 2), ("probes", cfg.n_probes),
        ("storms", 10 * cfg.n_obs_storms), ("aircraft", 6 * cfg.n_obs_aircraft),
        ("time", 1), ("active", 1),
    ]
    out, i = {}, 0
    for name, n in parts:
        out[name] = slice(i, i + n)
        i += n
    return out


class AirspaceSim:
    """E independent storm-airspace scenarios of N aircraft, stepped together.

    Args:
        config: the scenario family; ignored fields are replaced by ``scenario``'s if given.
        num_envs: number of scenarios E run side by side.
        scenario: if given, every reset replays this scenario (with ``sigma = 0`` the same
            episode each time).
        seed: seed of the generator that draws scenarios and position noise.

    Example:
        >>> sim = AirspaceSim(AirspaceConfig(n_aircraft=4), num_envs=2, seed=0)
        >>> sim.reset()
        >>> r, c = sim.step(np.zeros((2, 4)))
        >>> sim.observe()["observation"].shape[:2]
        (2, 4)
    """

    def __init__(
        self,
        config: AirspaceConfig | None = None,
        *,
        num_envs: int = 1,
        scenario: Scenario | None = None,
        seed: int | None = None,
    ) -> None:
        config = config or AirspaceConfig()
        if scenario is not None:
            config = scenario.config(config)
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs={num_envs!r} is invalid: expected an integer >= 1")
        self.cfg = config
        self.scenario = scenario
        self.E, self.N, self.S = num_envs, config.n_aircraft, config.n_storms
        self.B = config.n_probes
        self.layout = obs_layout(config)
        self.obs_dim = self.layout["active"].stop
        self.state_dim = 8 * self.N + 8 * self.S + 1
        self.rng = np.random.default_rng(seed)
        E, N, S = self.E, self.N, self.S
        self.t = np.zeros(E, np.int64)
        self.pos = np.zeros((E, N, 2))
        self.hdg = np.zeros((E, N))  # compass heading, rad
        self.entry = np.zeros((E, N, 2))
        self.exit = np.ones((E, N, 2))
        self.entry_step = np.zeros((E, N), np.int64)
        self.outcome = np.zeros((E, N), np.int64)
        self.active = np.zeros((E, N), bool)
        self.first_violation = np.zeros((E, N), np.int64)
        self.flown_nm = np.zeros((E, N))
        self.heading_changes = np.zeros((E, N), np.int64)
        self.s_c0 = np.zeros((E, S, 2))
        self.s_v = np.zeros((E, S, 2))  # NM per step
        self.s_a = np.ones((E, S))
        self.s_b = np.ones((E, S))
        self.s_ang = np.zeros((E, S))
        self.storm_dist = np.full((E, N, S), np.inf)  # distance to the ellipse (NM)
        # mask sample headings: bin k tested at its edges (just inside) and interior
        m = config.mask_samples_per_bin
        width = np.deg2rad(config.bin_width_deg)
        frac = np.array([0.5]) if m == 1 else np.linspace(0.02, 0.98, m)
        self._bin_lo = np.arange(self.B) * width
        self._mask_h = (self._bin_lo[:, None] + frac[None] * width).reshape(-1)
        self._mask_u = heading_vec(self._mask_h)  # [B*M, 2]
        self._probe_h = self._bin_lo + width / 2
        self._probe_u = heading_vec(self._probe_h)  # [B, 2]
        self._eye = np.eye(N, dtype=bool)

    # ------------------------------------------------------------------ properties
    @property
    def storm_center(self) -> np.ndarray:
        """[E, S, 2] storm centres now: they jump every ``storm_update_steps``."""
        u = self.cfg.storm_update_steps
        t_upd = (self.t - self.t % u).astype(np.float64)
        return self.s_c0 + self.s_v * t_upd[:, None, None]

    @property
    def done(self) -> np.ndarray:
        """[E] every aircraft of the scenario has an outcome."""
        return (self.outcome != FLYING).all(-1)

    @property
    def straight_nm(self) -> np.ndarray:
        return np.hypot(*(self.exit - self.entry).transpose(2, 0, 1))

    # ------------------------------------------------------------------ reset
    def seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Start new scenarios in the envs where ``mask`` [E] is True (all if None)."""
        idx = np.arange(self.E) if mask is None else np.flatnonzero(mask)
        for e in idx:
            sc = self.scenario if self.scenario is not None else generate_scenario(self.cfg, self.rng)
            self._load(e, sc)
        self.t[idx] = 0
        self._enter(idx)
        self._update_storm_dist()

    def _load(self, e: int, sc: Scenario) -> None:
        self.entry[e] = sc.entry
        self.exit[e] = sc.exit
        self.entry_step[e] = sc.entry_step
        self.pos[e] = sc.entry
        d = sc.exit - sc.entry
        self.hdg[e] = np.arctan2(d[:, 0], d[:, 1])
        self.outcome[e] = FLYING
        self.active[e] = False
        self.first_violation[e] = FLYING
        self.flown_nm[e] = 0.0
        self.heading_changes[e] = 0
        self.s_c0[e] = sc.storm_center
        self.s_v[e] = sc.storm_velocity_kt * self.cfg.dt_s / 3600.0
        self.s_a[e] = sc.storm_semi_major_nm
        self.s_b[e] = sc.storm_semi_minor_nm
        self.s_ang[e] = np.deg2rad(sc.storm_angle_deg)

    def _enter(self, idx: np.ndarray | None = None) -> np.ndarray:
        """Activate aircraft whose entry step is now; returns the [E, N] newly entered."""
        new = (self.entry_step == self.t[:, None]) & (self.outcome == FLYING) & ~self.active
        if idx is not None:
            keep = np.zeros(self.E, bool)
            keep[idx] = True
            new &= keep[:, None]
        self.active |= new
        return new

    # ------------------------------------------------------------------ step
    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance every scenario by one step.

        Args:
            action: [E, N] heading changes in [-1, 1] (times ``max_turn_deg``; positive turns
                right). Values outside are clipped; NaN or Inf raise. Waiting and finished
                aircraft ignore theirs.

        Returns:
            ``(reward, cost)``, both [E, N]: the Eq. 12 reward of each aircraft that flew this
            step (0 for the others) and 1 where an aircraft is in loss of separation.
        """
        cfg = self.cfg
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.E, self.N):
            a = a.reshape(self.E, self.N) if a.size == self.E * self.N else a
            if a.shape != (self.E, self.N):
                raise ValueError(
                    f"action has shape {np.shape(action)}; expected ({self.E}, {self.N})"
                )
        if not np.all(np.isfinite(a)):
            bad = np.argwhere(~np.isfinite(a))[0]
            raise ValueError(
                f"action contains {a[tuple(bad)]} at (env, aircraft) {tuple(int(x) for x in bad)};"
                " actions must be finite numbers in [-1, 1]"
            )
        a = np.clip(a, -1.0, 1.0)
        flew = self.active.copy()
        d_prev = np.hypot(*(self.exit - self.pos).transpose(2, 0, 1))
        dh = np.where(flew, a * np.deg2rad(cfg.max_turn_deg), 0.0)
        self.hdg = (self.hdg + dh) % (2 * np.pi)
        step = np.full((self.E, self.N), cfg.step_nm)
        if cfg.sigma > 0:
            step = step * (1.0 + cfg.sigma * self.rng.standard_normal((self.E, self.N)))
        step = np.where(flew, step, 0.0)
        self.pos += step[..., None] * heading_vec(self.hdg)
        self.flown_nm += np.abs(step)
        self.heading_changes += (flew & (np.abs(a) * cfg.max_turn_deg >= 1.0)).astype(np.int64)
        self.t += 1
        self._enter()

        # losses of separation among active aircraft
        act = self.active
        diff = self.pos[:, None, :, :] - self.pos[:, :, None, :]
        dist = np.hypot(diff[..., 0], diff[..., 1])
        pair = act[:, :, None] & act[:, None, :] & ~self._eye
        los_ac = (pair & (dist < cfg.separation_nm)).any(-1)
        self._update_storm_dist()
        los_st = act & (self.storm_dist < cfg.storm_buffer_nm).any(-1) & ~los_ac
        los_ac &= act
        d_now = np.hypot(*(self.exit - self.pos).transpose(2, 0, 1))
        reached = act & (d_now < cfg.exit_radius_nm) & ~los_ac & ~los_st
        w, h = cfg.size_nm
        outside = (self.pos[..., 0] < 0) | (self.pos[..., 0] > w) | (self.pos[..., 1] < 0) | (
            self.pos[..., 1] > h)
        left = act & outside & ~reached & ~los_ac & ~los_st

        # reward (paper Eq. 11-13) for the aircraft that flew this step
        progress = d_prev - d_now
        r_dist = np.clip(0.5 * (1.0 - progress / cfg.step_nm), 0.0, 1.0)
        r_head = np.abs(a)
        wd, wh, ws, wc, wx = cfg.reward_weights
        reward = wd * r_dist + wh * r_head + ws * los_ac + wc * los_st + wx * reached
        reward = np.where(flew, reward, 0.0)
        cost = (los_ac | los_st).astype(np.float64)

        # outcomes: violations first, then exit, then leaving the box, then the time cap
        viol = np.where(los_ac, AIRCRAFT_LOS, np.where(los_st, STORM_LOS, FLYING))
        self.first_violation = np.where(
            (self.first_violation == FLYING) & (viol != FLYING), viol, self.first_violation)
        end = np.full_like(self.outcome, FLYING)
        end = np.where(left, LEFT, end)
        end = np.where(reached, REACHED, end)
        if cfg.terminate_on_violation:
            end = np.where(viol != FLYING, viol, end)
        timeout = (self.t >= cfg.episode_steps)[:, None] & (self.outcome == FLYING) & (end == FLYING)
        end = np.where(timeout, TIMEOUT, end)
        if not cfg.terminate_on_violation:
            # an aircraft that lost separation is counted by its first violation
            end = np.where((end != FLYING) & (self.first_violation != FLYING),
                           self.first_violation, end)
        ended = end != FLYING
        self.outcome = np.where(ended, end, self.outcome)
        self.active &= ~ended
        self.ended_now = ended
        return reward, cost

    # ------------------------------------------------------------------ geometry helpers
    def _update_storm_dist(self) -> None:
        if self.S == 0:
            return
        rel = self.pos[:, :, None, :] - self.storm_center[:, None, :, :]
        q = to_ellipse_frame(rel, self.s_ang[:, None, :])
        self.storm_dist = ellipse_distance(q, self.s_a[:, None, :], self.s_b[:, None, :])

    def candidate_bin(self, action: np.ndarray) -> np.ndarray:
        """[E, N] mask bin of the heading each action leads to from the current heading."""
        h = np.rad2deg(self.hdg) + np.clip(action, -1, 1) * self.cfg.max_turn_deg
        return (np.floor((h % 360.0) / self.cfg.bin_width_deg).astype(np.int64)) % self.B

    # ------------------------------------------------------------------ mask
    def action_mask(self) -> np.ndarray:
        """[E, N, B] time-dependent mask over absolute heading bins.

        A bin is unsafe (0) when flying straight at any of its sample headings, from the next
        step on and for the time it takes to fly ``probe_range_nm``, brings the aircraft within
        ``separation_nm + mask_margin_nm`` of another active aircraft flying straight, or
        within ``storm_buffer_nm + mask_margin_nm`` of a storm moving at its velocity (the
        ellipse with both semi-axes grown by that amount). A safe bin is desired (1) when its
        centre is within ``desired_buffer_deg`` of the bearing to the exit, otherwise
        undesired (0.5).
        """
        cfg = self.cfg
        E, N, B = self.E, self.N, self.B
        K = self._mask_u.shape[0]
        M = K // B
        V = cfg.step_nm
        T = cfg.probe_range_nm / V
        alive = self.outcome == FLYING
        unsafe = np.zeros(E * N * B, bool)
        base = np.arange(B)
        # aircraft-aircraft: closest approach of straight lines in [1, T] steps
        R = cfg.separation_nm + cfg.mask_margin_nm
        act = self.active
        d0 = self.pos[:, None, :, :] - self.pos[:, :, None, :]  # [E, i, j, 2] = p_j - p_i
        vj = V * heading_vec(self.hdg)
        cand = alive[:, :, None] & act[:, None, :] & ~self._eye
        cand &= (d0[..., 0] ** 2 + d0[..., 1] ** 2) < (cfg.probe_range_nm + R + V * T) ** 2
        e, i, j = np.nonzero(cand)
        if e.size:
            D = d0[e, i, j]
            VJ = vj[e, j]
            dv = (D * VJ).sum(-1)[:, None] - V * (D @ self._mask_u.T)
            vr2 = (VJ * VJ).sum(-1)[:, None] - 2 * V * (VJ @ self._mask_u.T) + V * V
            ts = np.clip(-dv / np.maximum(vr2, 1e-12), 1.0, T)
            dmin2 = (D * D).sum(-1)[:, None] + 2 * ts * dv + ts * ts * vr2
            bad = (dmin2 < R * R).reshape(-1, B, M).any(-1)
            flat = ((e * N + i) * B)[:, None] + base[None]
            unsafe[flat[bad]] = True
        # aircraft-storm: closest approach to the grown ellipse, in its frame, in [1, T]
        if self.S:
            grow = cfg.storm_buffer_nm + cfg.mask_margin_nm
            rel = self.pos[:, :, None, :] - self.storm_center[:, None, :, :]
            vs = self.s_v
            reach = cfg.probe_range_nm + self.s_a + grow + np.hypot(vs[..., 0], vs[..., 1]) * T
            cand = alive[:, :, None] & ((rel[..., 0] ** 2 + rel[..., 1] ** 2) < reach[:, None, :] ** 2)
            e, i, s = np.nonzero(cand)
            if e.size:
                ang = self.s_ang[e, s]
                scale = np.stack([self.s_a[e, s] + grow, self.s_b[e, s] + grow], -1)
                Q = to_ellipse_frame(rel[e, i, s], ang) / scale
                Uf = to_ellipse_frame(self._mask_u[None], ang[:, None])  # [P, K, 2]
                Vf = to_ellipse_frame(vs[e, s], ang)
                W = (V * Uf - Vf[:, None, :]) / scale[:, None, :]
                qw = (Q[:, None, :] * W).sum(-1)
                ww = (W * W).sum(-1)
                ts = np.clip(-qw / np.maximum(ww, 1e-12), 1.0, T)
                dmin2 = (Q * Q).sum(-1)[:, None] + 2 * ts * qw + ts * ts * ww
                bad = (dmin2 < 1.0).reshape(-1, B, M).any(-1)
                flat = ((e * N + i) * B)[:, None] + base[None]
                unsafe[flat[bad]] = True
        unsafe = unsafe.reshape(E, N, B)
        to_exit = self.exit - self.pos
        bearing = np.rad2deg(np.arctan2(to_exit[..., 0], to_exit[..., 1]))
        centre = np.rad2deg(self._probe_h)
        desired = np.abs(wrap_deg(centre[None, None, :] - bearing[..., None])) <= cfg.desired_buffer_deg
        return np.where(unsafe, 0.0, np.where(desired, 1.0, 0.5)).astype(np.float32)

    # ------------------------------------------------------------------ probes
    def probes(self) -> np.ndarray:
        """[E, N, B] distance (NM) along each probe to the nearest aircraft protected disc
        (radius ``separation_nm``), grown storm ellipse (``storm_buffer_nm``) or boundary,
        capped at ``probe_range_nm``."""
        cfg = self.cfg
        E, N, B = self.E, self.N, self.B
        rng_ = cfg.probe_range_nm
        out = ray_box(self.pos[:, :, None, :], self._probe_u[None, None], *cfg.size_nm)
        out = np.minimum(out, rng_).reshape(-1)
        d0 = self.pos[:, None, :, :] - self.pos[:, :, None, :]
        cand = self.active[:, None, :] & ~self._eye
        cand &= (d0[..., 0] ** 2 + d0[..., 1] ** 2) < (rng_ + cfg.separation_nm) ** 2
        e, i, j = np.nonzero(cand)
        if e.size:
            dist = ray_disc(d0[e, i, j][:, None, :], self._probe_u[None], cfg.separation_nm)
            flat = ((e * N + i) * B)[:, None] + np.arange(B)[None]
            np.minimum.at(out, flat.reshape(-1), dist.reshape(-1))
        if self.S:
            g = cfg.storm_buffer_nm
            rel = self.pos[:, :, None, :] - self.storm_center[:, None, :, :]
            reach = rng_ + self.s_a + g
            cand = (rel[..., 0] ** 2 + rel[..., 1] ** 2) < reach[:, None, :] ** 2
            e, i, s = np.nonzero(cand)
            if e.size:
                ang = self.s_ang[e, s]
                scale = np.stack([self.s_a[e, s] + g, self.s_b[e, s] + g], -1)
                Q = to_ellipse_frame(rel[e, i, s], ang) / scale
                Wf = to_ellipse_frame(self._probe_u[None], ang[:, None]) / scale[:, None, :]
                dist = ray_ellipse(Q[:, None, :], Wf)
                flat = ((e * N + i) * B)[:, None] + np.arange(B)[None]
                np.minimum.at(out, flat.reshape(-1), dist.reshape(-1))
        return np.minimum(out, rng_).reshape(E, N, B)

    # ------------------------------------------------------------------ observation
    def observe(self) -> dict[str, np.ndarray]:
        """Local observations [E, N, obs_dim], the action mask [E, N, B], the global state
        [E, state_dim] and the per-aircraft active flag [E, N] (all float32 but ``active``)."""
        cfg = self.cfg
        E, N, S = self.E, self.N, self.S
        w, h = cfg.size_nm
        L = max(w, h)
        pr = cfg.probe_range_nm
        sc = 100.0  # NM scale of relative positions
        obs = np.zeros((E, N, self.obs_dim), np.float32)
        ly = self.layout
        pos_n = np.stack([self.pos[..., 0] / w, self.pos[..., 1] / h], -1) * 2 - 1
        obs[..., ly["position"]] = pos_n
        hv = heading_vec(self.hdg)
        obs[..., ly["heading"]] = hv
        obs[..., ly["speed"]] = 1.0
        to_exit = self.exit - self.pos
        d_exit = np.hypot(to_exit[..., 0], to_exit[..., 1])
        obs[..., ly["exit_vector"]] = to_exit / L
        obs[..., ly["exit_distance"]] = (d_exit / L)[..., None]
        rel_b = np.arctan2(to_exit[..., 0], to_exit[..., 1]) - self.hdg
        obs[..., ly["exit_bearing_rel"]] = np.stack([np.sin(rel_b), np.cos(rel_b)], -1)
        obs[..., ly["probes"]] = self.probes() / pr
        # nearest storms
        ks = min(cfg.n_obs_storms, S)
        if ks:
            c = self.storm_center
            order = np.argsort(self.storm_dist, axis=-1)[..., :ks]  # [E, N, ks]
            ee = np.arange(E)[:, None, None]
            rel = c[ee, order] - self.pos[:, :, None, :]
            feat = np.zeros((E, N, cfg.n_obs_storms, 10), np.float32)
            feat[:, :, :ks, 0:2] = np.clip(rel / sc, -3, 3)
            feat[:, :, :ks, 2:4] = self.s_v[ee, order] / cfg.step_nm * 4.0
            feat[:, :, :ks, 4] = self.s_a[ee, order] / pr
            feat[:, :, :ks, 5] = self.s_b[ee, order] / pr
            ang2 = 2 * self.s_ang[ee, order]
            feat[:, :, :ks, 6] = np.sin(ang2)
            feat[:, :, :ks, 7] = np.cos(ang2)
            sd = np.take_along_axis(self.storm_dist, order, -1)
            feat[:, :, :ks, 8] = np.clip((sd - cfg.storm_buffer_nm) / pr, -1, 3)
            feat[:, :, :ks, 9] = 1.0
            obs[..., ly["storms"]] = feat.reshape(E, N, -1)
        # nearest other active aircraft
        ka = min(cfg.n_obs_aircraft, N - 1)
        if ka:
            d0 = self.pos[:, None, :, :] - self.pos[:, :, None, :]
            dist = np.hypot(d0[..., 0], d0[..., 1])
            dist = np.where(self.active[:, None, :] & ~self._eye, dist, np.inf)
            order = np.argsort(dist, axis=-1)[..., :ka]
            dsel = np.take_along_axis(dist, order, -1)
            present = np.isfinite(dsel)
            ee = np.arange(E)[:, None, None]
            ii = np.arange(N)[None, :, None]
            rel = d0[ee, ii, order]
            vrel = hv[ee, order] - hv[:, :, None, :]
            feat = np.zeros((E, N, cfg.n_obs_aircraft, 6), np.float32)
            feat[:, :, :ka, 0:2] = np.where(present[..., None], np.clip(rel / sc, -3, 3), 0)
            feat[:, :, :ka, 2:4] = np.where(present[..., None], vrel, 0)
            feat[:, :, :ka, 4] = np.where(present, np.clip(dsel / pr, 0, 3), 3.0)
            feat[:, :, :ka, 5] = present
            obs[..., ly["aircraft"]] = feat.reshape(E, N, -1)
        obs[..., ly["time"]] = (self.t / cfg.episode_steps)[:, None, None]
        obs[..., ly["active"]] = self.active[..., None]
        # global state: every aircraft and storm, for centralised critics
        state = np.zeros((E, self.state_dim), np.float32)
        ac = np.concatenate([
            pos_n, hv, to_exit / L, self.active[..., None],
            ((self.outcome == FLYING) & ~self.active)[..., None],
        ], -1)  # [E, N, 8]
        state[:, : 8 * N] = ac.reshape(E, -1)
        if S:
            c = self.storm_center
            st = np.concatenate([
                np.stack([c[..., 0] / w, c[..., 1] / h], -1) * 2 - 1,
                self.s_v / cfg.step_nm * 4.0,
                (self.s_a / pr)[..., None], (self.s_b / pr)[..., None],
                np.sin(2 * self.s_ang)[..., None], np.cos(2 * self.s_ang)[..., None],
            ], -1)
            state[:, 8 * N: 8 * N + 8 * S] = st.reshape(E, -1)
        state[:, -1] = self.t / cfg.episode_steps
        return {
            "observation": obs,
            "action_mask": self.action_mask(),
            "state": state,
            "active": self.active.copy(),
        }

    # ------------------------------------------------------------------ metrics
    def metrics(self) -> dict[str, np.ndarray]:
        """Per-aircraft metrics [E, N]: outcome, flown and straight distance, heading changes."""
        return {
            "outcome": self.outcome.copy(),
            "flown_nm": self.flown_nm.copy(),
            "straight_nm": self.straight_nm,
            "heading_changes": self.heading_changes.copy(),
            "first_violation": self.first_violation.copy(),
        }
