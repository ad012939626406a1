"""The numpy reference action mask of :class:`~storm_airspace.sim.AirspaceSim`: the
look-ahead tests of each sample heading against the other aircraft, the storms and the box,
the exit horizon, the fallback to shorter look-aheads and the desired/undesired grades (see
:meth:`~storm_airspace.sim.AirspaceSim.action_mask`)."""

from __future__ import annotations

import numpy as np

from ._sim_geometry import _PAIR_BLOCK, _mm
from .geometry import ray_box
from .outcomes import Outcome


def _mark(unsafe: np.ndarray, rows: np.ndarray, bad: np.ndarray, B: int, M: int) -> None:
    """Set ``unsafe[rows[p], k]`` where any of the M samples of bin k of ``bad`` [P, B * M]
    is true."""
    bad = bad.reshape(-1, B, M)
    # OR over the M samples of each bin by slices: .any(-1) over a tiny last axis is an order
    # of magnitude slower
    acc = bad[..., 0].copy()
    for m in range(1, M):
        acc |= bad[..., m]
    p, k = np.nonzero(acc)
    unsafe[rows[p], k] = True


class _MaskMixin:
    """The action mask of the simulator by the numpy code."""

    def _action_mask_numpy(self, _geo: tuple | None = None) -> np.ndarray:
        """:meth:`~storm_airspace.sim.AirspaceSim.action_mask` by the numpy code."""
        cfg = self.cfg
        E, N, B = self.E, self.N, self.B
        T = cfg.probe_range_nm / cfg.step_nm
        geo = _geo if _geo is not None else (self._pair_offsets(), None)
        alive = self.outcome == Outcome.FLYING
        # per (aircraft, sample heading) look-ahead in steps: T, or the step at which that
        # heading lands in the exit disc (the aircraft ends there, so what lies beyond the
        # exit cannot hurt it)
        horizon = self._exit_horizon(T) if cfg.mask_stop_at_exit else np.float32(T)
        unsafe = self._unsafe_bins(alive, horizon, 1.0, geo)
        scale = 1.0
        for _ in range(cfg.mask_fallback_levels):
            trapped = alive & unsafe.reshape(E, N, B).all(-1)
            if not trapped.any():
                break
            scale *= 0.5
            hz = np.minimum(horizon, np.float32(max(1.0, T * scale)))
            redo = self._unsafe_bins(trapped, hz, scale, geo)
            rows = np.flatnonzero(trapped.reshape(-1))
            unsafe[rows] = redo[rows]
        unsafe = unsafe.reshape(E, N, B)
        to_exit = self.exit - self.pos
        bearing = np.rad2deg(np.arctan2(to_exit[..., 0], to_exit[..., 1]))  # (-180, 180]
        bearing[bearing < 0] += 360.0
        # |wrap(centre - bearing)| with both in [0, 360): |difference| lies in [0, 360)
        diff = np.abs(self._probe_deg[None, None, :] - bearing[..., None])
        diff = np.minimum(diff, 360.0 - diff)
        out = np.where(diff <= cfg.desired_buffer_deg, np.float32(1.0), np.float32(0.5))
        out[unsafe] = 0.0
        return out

    def _unsafe_bins(self, alive: np.ndarray, horizon, scale: float, geo: tuple) -> np.ndarray:
        """[E * N, B] bool: the look-ahead tests of :meth:`action_mask` for the ``alive``
        [E, N] aircraft, with look-ahead ``horizon`` (steps: a scalar or [E * N, K]) and the
        boundary look-ahead scaled by ``scale``."""
        cfg = self.cfg
        T = float(np.max(horizon))
        pairs, sframe = geo
        unsafe = np.zeros((self.E * self.N, self.B), bool)
        self._unsafe_aircraft(unsafe, alive, horizon, T, pairs)
        if self.S:
            self._unsafe_storms(unsafe, alive, horizon, T, sframe)
        if cfg.mask_boundary:
            self._mark_boundary(alive, unsafe, scale * cfg.mask_boundary_nm)
        return unsafe

    def _unsafe_aircraft(self, unsafe, alive, horizon, T: float, pairs: tuple) -> None:
        """Mark in ``unsafe`` the bins of :meth:`_unsafe_bins` that bring an ``alive``
        aircraft too close to another active one: closest approach of straight lines in
        [1, T] steps; with D = p_j - p_i and own velocity V u, the relative motion is linear
        in u."""
        cfg = self.cfg
        N, B = self.N, self.B
        M = self._mask_u.shape[0] // B
        V = cfg.step_nm
        dx, dy, d2 = pairs
        R = cfg.separation_nm + cfg.mask_margin_nm
        cand = alive[:, :, None] & self.active[:, None, :] & ~self._eye
        cand &= d2 < (cfg.probe_range_nm + R + V * T) ** 2
        # pairs in blocks: a block's [pairs, headings] temporaries stay in cache
        e_, i_, j_ = np.nonzero(cand)
        for lo in range(0, e_.size, _PAIR_BLOCK):
            e, i, j = (v[lo : lo + _PAIR_BLOCK] for v in (e_, i_, j_))
            Dx, Dy = dx[e, i, j], dy[e, i, j]
            hj = self.hdg[e, j]
            vx, vy = V * np.sin(hj), V * np.cos(hj)
            # (p_j - p_i) . (v_j - V u) and |v_j - V u|^2, one product each; float32 is
            # ample for a yes/no test against a radius that carries a mask_margin_nm
            F = np.empty((e.size, 3), np.float32)
            F[:, 0] = Dx * vx + Dy * vy
            F[:, 1] = Dx
            F[:, 2] = Dy
            dv = _mm(F, self._mask_lin[:3])
            F[:, 0] = vx * vx + vy * vy + V * V
            F[:, 1] = vx
            F[:, 2] = vy
            vr2 = _mm(F, self._mask_lin[3:])
            rows = e * N + i
            hz = horizon if np.isscalar(horizon) else horizon[rows]
            bad = self._closest_below(d2[e, i, j].astype(np.float32), dv, vr2, R * R, hz)
            _mark(unsafe, rows, bad, B, M)

    def _unsafe_storms(self, unsafe, alive, horizon, T: float, sframe) -> None:
        """Mark in ``unsafe`` the bins of :meth:`_unsafe_bins` that bring an ``alive``
        aircraft too close to a moving storm: closest approach to the grown ellipse, in its
        unit-circle frame."""
        cfg = self.cfg
        N, B = self.N, self.B
        M = self._mask_u.shape[0] // B
        V = cfg.step_nm
        grow = cfg.storm_buffer_nm + cfg.mask_margin_nm
        q, r2, sn, cs = sframe if sframe is not None else self._storm_frame()
        vs = self.s_v
        reach = cfg.probe_range_nm + self.s_a + grow + np.sqrt((vs * vs).sum(-1)) * T
        cand = alive[:, :, None] & (r2 < (reach * reach)[:, None, :])
        e_, i_, s_ = np.nonzero(cand)
        for lo in range(0, e_.size, _PAIR_BLOCK):
            e, i, s = (v[lo : lo + _PAIR_BLOCK] for v in (e_, i_, s_))
            sne, cse = sn[e, s], cs[e, s]
            Q, L, G = self._storm_pair_terms(
                np.stack([q[0][e, i, s], q[1][e, i, s]], -1),
                self.s_a[e, s] + grow,
                self.s_b[e, s] + grow,
                sne,
                cse,
            )
            # storm velocity in the storm frame; with W(u) the unit-frame image of u and
            # Vs that of the storm velocity, the relative motion is V W(u) - Vs:
            # Q.(V W - Vs) = V L.u - Q.Vs, |V W - Vs|^2 = V^2 G.uu - 2 V Lv.u + |Vs|^2
            vx, vy = vs[e, s, 0], vs[e, s, 1]
            vf = np.stack([vx * sne + vy * cse, vy * sne - vx * cse], -1)
            Vs, Lv, _ = self._storm_pair_terms(
                vf, self.s_a[e, s] + grow, self.s_b[e, s] + grow, sne, cse
            )
            F = np.empty((e.size, 6), np.float32)
            F[:, 0] = -(Q * Vs).sum(-1)
            F[:, 1:3] = V * L
            qw = _mm(F[:, :3], self._mask_poly[:3])
            F[:, 0] = (Vs * Vs).sum(-1)
            F[:, 1:3] = (-2 * V) * Lv
            F[:, 3:] = (V * V) * G
            ww = _mm(F, self._mask_poly)
            dd = (Q * Q).sum(-1).astype(np.float32)
            rows = e * N + i
            hz = horizon if np.isscalar(horizon) else horizon[rows]
            _mark(unsafe, rows, self._closest_below(dd, qw, ww, 1.0, hz), B, M)

    def _exit_horizon(self, T: float) -> np.ndarray:
        """[E * N, K] float32 look-ahead (steps) per aircraft and mask sample heading.

        ``T`` unless flying straight at that heading passes well inside the exit disc
        (closest approach under 0.8 ``exit_radius_nm``, so that some whole step lands in it
        whatever the step phase); then the first whole step inside the disc, at least 1.
        """
        cfg = self.cfg
        V, r = cfg.step_nm, cfg.exit_radius_nm
        rel = (self.exit - self.pos).reshape(-1, 2)
        along = _mm(rel, self._mask_u.T)  # [E*N, K] NM along each heading
        perp2 = (rel * rel).sum(-1)[:, None] - along * along
        inside = (along > 0) & (perp2 < (0.8 * r) ** 2)
        t_in = (along - np.sqrt(np.maximum(r * r - perp2, 0.0))) / V
        hz = np.where(inside, np.clip(np.ceil(t_in), 1.0, T), T)
        return hz.astype(np.float32)

    def _mark_boundary(self, alive: np.ndarray, unsafe: np.ndarray, look: float) -> None:
        """Mark bins whose straight look-ahead leaves the airspace far from the exit.

        Leaving the box ends an aircraft as surely as a loss of separation, and without this
        the nearest safe heading can slide along a storm's unsafe cone out of the box. A
        sample heading is bad when its ray leaves the box within ``probe_range_nm`` at a
        point more than ``probe_range_nm / 2`` from the aircraft's exit (so the approach to
        an exit on the boundary stays open).
        """
        cfg = self.cfg
        w, h = cfg.size_nm
        pr = cfg.probe_range_nm
        x, y = self.pos[..., 0], self.pos[..., 1]
        edge = np.minimum(np.minimum(x, w - x), np.minimum(y, h - y))
        rows = np.flatnonzero((alive & (edge < look)).reshape(-1))
        if rows.size == 0:
            return
        p = self.pos.reshape(-1, 2)[rows]
        ex = self.exit.reshape(-1, 2)[rows]
        u = self._mask_u  # [K, 2]
        d = ray_box(p[:, None, :], u[None], w, h)  # [P, K]
        hit = p[:, None, :] + d[..., None] * u[None]
        far = ((hit - ex[:, None, :]) ** 2).sum(-1) > (0.5 * pr) ** 2
        bad = ((d < look) & far).reshape(rows.size, self.B, -1).any(-1)
        unsafe[rows] |= bad
