"""The numpy reference observation of :class:`~storm_airspace.sim.AirspaceSim`: the layout of
the local observation vector (:func:`obs_layout`), its own-aircraft, nearest-storm and
nearest-aircraft features, and the global state for centralised critics."""

from __future__ import annotations

import numpy as np

from ._sim_geometry import _norm2
from .config import AirspaceConfig
from .geometry import heading_vec
from .outcomes import Outcome

#: NM scale of relative positions in the observation
_REL_SCALE = 100.0


def obs_layout(cfg: AirspaceConfig) -> dict[str, slice]:
    """Named slices of the local observation vector (see docs/environment.md)."""
    parts = [
        ("position", 2),
        ("heading", 2),
        ("speed", 1),
        ("exit_vector", 2),
        ("exit_distance", 1),
        ("exit_bearing_rel", 2),
        ("probes", cfg.n_probes),
        ("storms", 10 * cfg.n_obs_storms),
        ("aircraft", 6 * cfg.n_obs_aircraft),
        ("time", 1),
        ("active", 1),
    ]
    out, i = {}, 0
    for name, n in parts:
        out[name] = slice(i, i + n)
        i += n
    return out


class _ObserveMixin:
    """The observation and global state of the simulator by the numpy code."""

    @staticmethod
    def _nearest(d: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Indices and values of the ``k`` smallest entries of ``d`` [..., n] along the last
        axis, in increasing order (first index among ties)."""
        n = d.shape[-1]
        flat = d.reshape(-1, n)
        rows = np.arange(flat.shape[0])
        if n <= 16 or k > 4:  # sorting tiny rows is cheap; repeated argmin wins for few of many
            idx = np.argsort(flat, axis=-1)[:, :k]  # insertion sort at these sizes: stable
            val = flat[rows[:, None], idx]
        else:
            flat = flat.copy()
            idx = np.empty((flat.shape[0], k), np.int64)
            val = np.empty((flat.shape[0], k))
            for r in range(k):
                j = flat.argmin(-1)
                idx[:, r] = j
                val[:, r] = flat[rows, j]
                flat[rows, j] = np.inf  # an exhausted row keeps returning inf: absent
        return idx.reshape(d.shape[:-1] + (k,)), val.reshape(d.shape[:-1] + (k,))

    def _observe_numpy(self) -> dict[str, np.ndarray]:
        """:meth:`~storm_airspace.sim.AirspaceSim.observe` of every scenario by the numpy
        code."""
        cfg = self.cfg
        E, N, S = self.E, self.N, self.S
        w, h = cfg.size_nm
        L = max(w, h)
        pr = cfg.probe_range_nm
        # pair offsets and storm frames are shared by the mask, the probes and the features
        pairs = self._pair_offsets()
        sframe = self._storm_frame() if S else None
        geo = (pairs, sframe)
        obs = np.zeros((E, N, self.obs_dim), np.float32)
        ly = self.layout
        pos_n = np.stack([self.pos[..., 0] / w, self.pos[..., 1] / h], -1) * 2 - 1
        obs[..., ly["position"]] = pos_n
        hv = heading_vec(self.hdg)
        obs[..., ly["heading"]] = hv
        obs[..., ly["speed"]] = 1.0
        to_exit = self.exit - self.pos
        d_exit = _norm2(to_exit)
        obs[..., ly["exit_vector"]] = to_exit / L
        obs[..., ly["exit_distance"]] = (d_exit / L)[..., None]
        rel_b = np.arctan2(to_exit[..., 0], to_exit[..., 1]) - self.hdg
        obs[..., ly["exit_bearing_rel"]] = np.stack([np.sin(rel_b), np.cos(rel_b)], -1)
        obs[..., ly["probes"]] = self.probes(geo) / pr
        if min(cfg.n_obs_storms, S):
            obs[..., ly["storms"]] = self._storm_features()
        if min(cfg.n_obs_aircraft, N - 1):
            obs[..., ly["aircraft"]] = self._aircraft_features(pairs, hv)
        mask = self.action_mask(geo)
        obs[..., ly["time"]] = (self.t / cfg.episode_steps)[:, None, None]
        obs[..., ly["active"]] = self.active[..., None]
        return {
            "observation": obs,
            "action_mask": mask,
            "state": self._global_state(pos_n, hv, to_exit / L),
            "active": self.active.copy(),
        }

    def _storm_shape(self) -> list[np.ndarray]:
        """The per-storm features the observation and the state share, each [E, S, k]: the
        velocity (4 x steps), the semi-axes over the probe range, sin and cos of twice the
        major-axis bearing."""
        cfg, pr = self.cfg, self.cfg.probe_range_nm
        return [
            self.s_v / cfg.step_nm * 4.0,
            (self.s_a / pr)[..., None],
            (self.s_b / pr)[..., None],
            np.sin(2 * self.s_ang)[..., None],
            np.cos(2 * self.s_ang)[..., None],
        ]

    def _storm_features(self) -> np.ndarray:
        """[E, N, 10 n_obs_storms] float32: the nearest storms of each aircraft (at least
        one storm observed). One gather of a per-storm feature table; gathers use flat
        indices (ndarray.take): np.take_along_axis costs ten times more at these sizes."""
        cfg = self.cfg
        E, N, S = self.E, self.N, self.S
        pr, sc = cfg.probe_range_nm, _REL_SCALE
        ks = min(cfg.n_obs_storms, S)
        c = self.storm_center
        table = np.concatenate([c, *self._storm_shape()], -1).reshape(E * S, 8)
        order = np.argsort(self.storm_dist, axis=-1)[..., :ks]  # [E, N, ks]
        g = table[order + (np.arange(E) * S)[:, None, None]]  # [E, N, ks, 8]
        feat = np.zeros((E, N, cfg.n_obs_storms, 10), np.float32)
        feat[:, :, :ks, 0:2] = np.clip((g[..., 0:2] - self.pos[:, :, None, :]) / sc, -3, 3)
        feat[:, :, :ks, 2:8] = g[..., 2:8]
        sd = self.storm_dist.take(order + (np.arange(E * N) * S).reshape(E, N, 1))
        feat[:, :, :ks, 8] = np.clip((sd - cfg.storm_buffer_nm) / pr, -1, 3)
        feat[:, :, :ks, 9] = 1.0
        return feat.reshape(E, N, -1)

    def _aircraft_features(self, pairs: tuple, hv: np.ndarray) -> np.ndarray:
        """[E, N, 6 n_obs_aircraft] float32: the nearest other active aircraft of each
        aircraft (at least one other observed), from the pair offsets ``pairs`` and the
        heading vectors ``hv`` [E, N, 2]."""
        cfg = self.cfg
        E, N = self.E, self.N
        pr, sc = cfg.probe_range_nm, _REL_SCALE
        ka = min(cfg.n_obs_aircraft, N - 1)
        dx, dy, d2 = pairs
        d2m = np.where(self.active[:, None, :] & ~self._eye, d2, np.inf)
        order, dsel = self._nearest(d2m, ka)  # [E, N, ka] indices j, squared distances
        flat = order + (np.arange(E * N) * N).reshape(E, N, 1)
        dsel = np.sqrt(dsel)
        present = np.isfinite(dsel)
        jflat = order + (np.arange(E) * N)[:, None, None]
        # built feature-major (contiguous writes), transposed once into obs
        pm = present.astype(np.float64)
        feat = np.zeros((6, E, N, cfg.n_obs_aircraft), np.float32)
        hx, hy = hv[..., 0], hv[..., 1]
        feat[0, ..., :ka] = np.clip(dx.take(flat) / sc, -3, 3) * pm
        feat[1, ..., :ka] = np.clip(dy.take(flat) / sc, -3, 3) * pm
        feat[2, ..., :ka] = (hx.take(jflat) - hx[..., None]) * pm
        feat[3, ..., :ka] = (hy.take(jflat) - hy[..., None]) * pm
        feat[4, ..., :ka] = np.clip(dsel / pr, 0, 3)  # absent: inf -> 3
        feat[5, ..., :ka] = present
        return feat.transpose(1, 2, 3, 0).reshape(E, N, -1)

    def _global_state(self, pos_n: np.ndarray, hv: np.ndarray, exit_n: np.ndarray) -> np.ndarray:
        """[E, state_dim] float32: every aircraft (normalised position ``pos_n``, heading
        vector ``hv``, scaled exit vector ``exit_n``, active and waiting flags) and storm, and
        the time, for centralised critics."""
        cfg = self.cfg
        E, N, S = self.E, self.N, self.S
        w, h = cfg.size_nm
        state = np.zeros((E, self.state_dim), np.float32)
        ac = np.concatenate(
            [
                pos_n,
                hv,
                exit_n,
                self.active[..., None],
                ((self.outcome == Outcome.FLYING) & ~self.active)[..., None],
            ],
            -1,
        )  # [E, N, 8]
        state[:, : 8 * N] = ac.reshape(E, -1)
        if S:
            c = self.storm_center
            centre_n = np.stack([c[..., 0] / w, c[..., 1] / h], -1) * 2 - 1
            st = np.concatenate([centre_n, *self._storm_shape()], -1)
            state[:, 8 * N : 8 * N + 8 * S] = st.reshape(E, -1)
        state[:, -1] = self.t / cfg.episode_steps
        return state
