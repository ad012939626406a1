"""The numpy reference geometry of :class:`~storm_airspace.sim.AirspaceSim`: the per-heading
tables built once per simulator, pair offsets, storm frames, the box probe and the probes, and
the small matrix helpers the mask (:mod:`._sim_mask`) shares.

Every per-step computation here is vectorised over all (env, aircraft, other) triples at once.
Pairwise tests run only on the pairs a cheap distance bound keeps, and the per-heading
quantities (closest approach, ray hits) are written as small matrix products of per-pair
features with per-heading features, so no [pairs, headings, 2] temporaries are built.
Several-times-slower ufuncs (np.hypot, np.mod on big arrays) are avoided in the hot paths.
"""

from __future__ import annotations

import numpy as np

from .config import AirspaceConfig
from .geometry import heading_vec


def _norm2(v: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis of size 2 (faster than ``np.hypot``)."""
    return np.sqrt(v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1])


#: pairs processed together in the mask and the probes (cache-sized [pairs, headings] blocks)
_PAIR_BLOCK = 1024


def _mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b`` for tall-skinny ``a`` [P, F] and small ``b`` [F, K], in row blocks.

    Each block stays below OpenBLAS's multithreading threshold: on a loaded machine (or
    beside torch's own threads) a threaded GEMM of these shapes runs tens of times slower
    than the single-threaded one, and the single-threaded one is already memory-bound.
    """
    rows = max(1, 150_000 // max(1, a.shape[1] * b.shape[1]))
    if a.shape[0] <= rows:
        return a @ b
    out = np.empty((a.shape[0], b.shape[1]), np.result_type(a, b))
    for k in range(0, a.shape[0], rows):
        np.matmul(a[k : k + rows], b, out=out[k : k + rows])
    return out


def heading_tables(config: AirspaceConfig, n_aircraft: int) -> dict[str, object]:
    """The simulator's constant per-heading tables (attribute name -> value, in the order
    :class:`~storm_airspace.sim.AirspaceSim` sets them): the mask's sample headings and their
    features, the probe directions and their features, the box probe's coefficients."""
    out: dict[str, object] = {}
    B = config.n_probes
    # mask sample headings: bin k tested at its edges (just inside) and interior
    m = config.mask_samples_per_bin
    width = np.deg2rad(config.bin_width_deg)
    frac = np.array([0.5]) if m == 1 else np.linspace(0.02, 0.98, m)
    out["_bin_lo"] = bin_lo = np.arange(B) * width
    out["_mask_h"] = mask_h = (bin_lo[:, None] + frac[None] * width).reshape(-1)
    out["_mask_u"] = mask_u = heading_vec(mask_h)  # [B*M, 2]
    out["_probe_h"] = probe_h = bin_lo + width / 2
    out["_probe_u"] = probe_u = heading_vec(probe_h)  # [B, 2]
    out["_eye"] = np.eye(n_aircraft, dtype=bool)
    # per-heading features for the mask's products: rows (1, -V ux, -V uy) and
    # (1, -2V ux, -2V uy) for aircraft pairs, (1, ux, uy, ux^2, ux uy, uy^2) for storms
    mu, V = mask_u, config.step_nm
    one = np.ones(mu.shape[0])
    out["_mask_lin"] = np.stack(
        [one, -V * mu[:, 0], -V * mu[:, 1], one, -2 * V * mu[:, 0], -2 * V * mu[:, 1]]
    ).astype(np.float32)
    out["_mask_poly"] = np.stack(
        [one, mu[:, 0], mu[:, 1], mu[:, 0] ** 2, mu[:, 0] * mu[:, 1], mu[:, 1] ** 2]
    ).astype(np.float32)
    # per-heading quadratic features (ux^2, ux uy, uy^2) for the ellipse terms
    quad = lambda u: np.stack([u[:, 0] ** 2, u[:, 0] * u[:, 1], u[:, 1] ** 2])  # noqa: E731
    out["_mask_quad"] = quad(mask_u)  # [3, B*M]
    out["_probe_quad"] = quad(probe_u)  # [3, B]
    out["_probe_deg"] = np.rad2deg(probe_h)
    out["_box_coef"] = _box_coefficients(probe_u)
    return out


def _box_coefficients(probe_u: np.ndarray) -> list[np.ndarray]:
    """ray_box per probe and axis: t = (w - x) / ux for ux > 0, x / -ux for ux < 0, and
    "never" (1e12, capped at the probe range later) for ux = 0; rows (wall, x, 1)."""
    coef = []
    for comp in (probe_u[:, 0], probe_u[:, 1]):
        with np.errstate(divide="ignore"):
            inv = 1.0 / comp
        pos_, neg_ = comp > 1e-12, comp < -1e-12
        coef.append(
            np.stack(
                [
                    np.where(pos_, inv, 0.0),
                    np.where(neg_, -inv, 0.0),
                    np.where(pos_ | neg_, 0.0, 1e12),
                ]
            )
        )
    return coef


class _GeometryMixin:
    """Pair offsets, storm frames, the box probe and the numpy probes of the simulator."""

    def _pair_offsets(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(dx, dy, d2)``, each [E, i, j]: offsets ``p_j - p_i`` and their squared norms
        (separate components: strided [..., 2] arithmetic is several times slower)."""
        x, y = self.pos[..., 0].copy(), self.pos[..., 1].copy()
        dx = x[:, None, :] - x[:, :, None]
        dy = y[:, None, :] - y[:, :, None]
        d2 = dx * dx
        d2 += dy * dy
        return dx, dy, d2

    def _storm_frame(
        self, pos: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(q, r2, sin, cos)``: aircraft positions (or ``pos`` [E, N, 2]) relative to each
        storm centre in the storm's frame [E, N, S, 2] (component 0 along the major axis),
        their squared distance to the centre [E, N, S], and sin/cos of the major-axis
        bearing [E, S]."""
        c = self.storm_center
        pos = self.pos if pos is None else pos
        rx = pos[:, :, None, 0] - c[:, None, :, 0]
        ry = pos[:, :, None, 1] - c[:, None, :, 1]
        sn, cs = np.sin(self.s_ang), np.cos(self.s_ang)
        sn_, cs_ = sn[:, None, :], cs[:, None, :]
        qx = rx * sn_
        qx += ry * cs_
        qy = ry * sn_
        qy -= rx * cs_
        r2 = rx * rx
        r2 += ry * ry
        return (qx, qy), r2, sn, cs

    def _box_probe(self) -> np.ndarray:
        """[E, N, B] distance along each probe to the box boundary (as ``ray_box``): each
        probe direction is a constant, so per axis the distance is one product of the wall
        distances with per-probe reciprocals."""
        w, h = self.cfg.size_nm
        E, N = self.E, self.N
        walls = np.empty((2, E * N, 3))
        x, y = self.pos[..., 0].reshape(-1), self.pos[..., 1].reshape(-1)
        np.subtract(w, x, out=walls[0, :, 0])
        walls[0, :, 1] = x
        np.subtract(h, y, out=walls[1, :, 0])
        walls[1, :, 1] = y
        walls[:, :, 2] = 1.0
        t = _mm(walls[0], self._box_coef[0])
        np.minimum(t, _mm(walls[1], self._box_coef[1]), out=t)
        return np.maximum(t, 0.0, out=t).reshape(E, N, -1)

    @staticmethod
    def _row_starts(rows: np.ndarray) -> np.ndarray:
        """Start of each run of equal values in the sorted ``rows`` (np.nonzero's order)."""
        brk = np.empty(rows.shape, bool)
        brk[0] = True
        np.not_equal(rows[1:], rows[:-1], out=brk[1:])
        return np.flatnonzero(brk)

    @staticmethod
    def _storm_pair_terms(q, sa, sb, sn, cs):
        """Per-pair features of an aircraft-storm pair for heading-linear/quadratic terms.

        With the storm grown to semi-axes ``(sa, sb)`` and ``Q = q / (sa, sb)`` the aircraft in
        the unit-circle frame, a world direction ``u`` maps to ``W(u) = R u / (sa, sb)``.
        Returns ``(Q, L, G)``: ``Q`` [P, 2]; ``L`` [P, 2] with ``Q . W(u) = L . u``; ``G``
        [P, 3] with ``|W(u)|^2 = G . (ux^2, ux uy, uy^2)``.
        """
        isa, isb = 1.0 / sa, 1.0 / sb
        Q = np.stack([q[:, 0] * isa, q[:, 1] * isb], -1)
        qa, qb = Q[:, 0] * isa, Q[:, 1] * isb
        L = np.stack([qa * sn - qb * cs, qa * cs + qb * sn], -1)
        g0, g1 = isa * isa, isb * isb
        G = np.stack(
            [g0 * sn * sn + g1 * cs * cs, 2.0 * (g0 - g1) * sn * cs, g0 * cs * cs + g1 * sn * sn],
            -1,
        )
        return Q, L, G

    @staticmethod
    def _closest_below(dd, dv, vr2, thr2, t_max):
        """[P, K] whether ``|d + t v|^2 = dd + 2 t dv + t^2 vr2`` drops below ``thr2`` for
        some ``t`` in ``[1, t_max]`` (closest approach clipped to that window)."""
        ts = np.maximum(vr2, 1e-12)
        np.divide(dv, ts, out=ts)
        np.negative(ts, out=ts)
        np.clip(ts, 1.0, t_max, out=ts)
        f = ts * vr2
        f += dv
        f += dv
        f *= ts
        f += dd[:, None]
        return f < thr2

    # ------------------------------------------------------------------ probes
    def _probes_numpy(self, _geo: tuple | None = None) -> np.ndarray:
        """:meth:`~storm_airspace.sim.AirspaceSim.probes` by the numpy code."""
        cfg = self.cfg
        E, N, B = self.E, self.N, self.B
        rng_ = cfg.probe_range_nm
        (dx, dy, d2), sframe = _geo if _geo is not None else (self._pair_offsets(), None)
        out = self._box_probe()
        out = np.minimum(out, rng_).reshape(E * N, B)

        def lower(rows, dist):
            st = self._row_starts(rows)
            r = rows[st]
            out[r] = np.minimum(out[r], np.minimum.reduceat(dist, st, axis=0))

        r2 = cfg.separation_nm**2
        cand = self.active[:, None, :] & ~self._eye
        cand &= d2 < (rng_ + cfg.separation_nm) ** 2
        e_, i_, j_ = np.nonzero(cand)
        for lo in range(0, e_.size, _PAIR_BLOCK):
            e, i, j = (v[lo : lo + _PAIR_BLOCK] for v in (e_, i_, j_))
            # ray from the origin along u against the disc of radius r at D (ray_disc)
            dd = d2[e, i, j][:, None]
            proj = _mm(np.stack([dx[e, i, j], dy[e, i, j]], -1), self._probe_u.T)
            half = proj * proj
            np.subtract(dd, half, out=half)  # squared miss distance
            hit = half <= r2
            np.subtract(r2, half, out=half)
            np.maximum(half, 0.0, out=half)
            np.sqrt(half, out=half)
            hit &= (proj + half) >= 0.0
            dist = np.subtract(proj, half, out=half)
            np.maximum(dist, 0.0, out=dist)
            dist[~hit] = np.inf
            lower(e * N + i, dist)
        if self.S:
            self._probe_storms(sframe, lower)
        return np.minimum(out, rng_).reshape(E, N, B)

    def _probe_storms(self, sframe: tuple | None, lower) -> None:
        """The storm part of :meth:`_probes_numpy`: ``lower(rows, dist)`` with each probe's
        distance to the grown storm ellipses within reach."""
        cfg = self.cfg
        N = self.N
        rng_ = cfg.probe_range_nm
        g = cfg.storm_buffer_nm
        q, rs2, sn, cs = sframe if sframe is not None else self._storm_frame()
        reach = rng_ + self.s_a + g
        cand = rs2 < (reach * reach)[:, None, :]
        e_, i_, s_ = np.nonzero(cand)
        for lo in range(0, e_.size, _PAIR_BLOCK):
            e, i, s = (v[lo : lo + _PAIR_BLOCK] for v in (e_, i_, s_))
            Q, L, G = self._storm_pair_terms(
                np.stack([q[0][e, i, s], q[1][e, i, s]], -1),
                self.s_a[e, s] + g,
                self.s_b[e, s] + g,
                sn[e, s],
                cs[e, s],
            )
            # first s >= 0 with |Q + s W(u)| = 1 (ray_ellipse)
            aa = np.maximum(_mm(G, self._probe_quad), 1e-12)
            bb = _mm(L, self._probe_u.T)
            c = (Q * Q).sum(-1) - 1.0
            disc = bb * bb
            disc -= aa * c[:, None]
            ok = disc >= 0.0
            np.maximum(disc, 0.0, out=disc)
            np.sqrt(disc, out=disc)
            disc += bb
            np.negative(disc, out=disc)
            disc /= aa
            ok &= disc >= 0.0
            disc[~ok] = np.inf
            disc[c <= 0.0] = 0.0
            lower(e * N + i, disc)
