"""The batched airspace simulator: E scenarios x N aircraft.

One :meth:`AirspaceSim.step` applies every aircraft's heading change, moves it (paper Eq. 6
and 7 with the multiplicative displacement noise), moves the storms, detects losses of
separation, pays the reward (Eq. 11 to 13) and the cost, and ends aircraft with exactly one
outcome each. :meth:`AirspaceSim.observe` builds the local observations, the time-dependent
action mask and the global state.

Two implementations compute the same thing: the vectorised numpy code in this module (the
reference) and compiled numba kernels (:mod:`._kernels`), several times faster. The kernels
are used when numba imports; ``STORM_AIRSPACE_KERNELS=numpy`` (or ``AirspaceSim(...,
kernels="numpy")``) selects the numpy code, e.g. for debugging.
"""

from __future__ import annotations

import os

import numpy as np

from ._threads import resolve_threads, run_chunked
from .config import AirspaceConfig
from .geometry import (
    ellipse_distance,
    heading_vec,
    ray_box,
)
from .outcomes import Outcome
from .scenario import (  # generate_scenario: kept importable from here
    Scenario,
    generate_arrays,
    generate_scenario,  # noqa: F401
    stack_scenarios,
)

__all__ = [
    "AirspaceSim",
    "KERNELS",
    "KERNELS_ENV",
    "resolve_kernels",
    "FLYING",
    "REACHED",
    "AIRCRAFT_LOS",
    "STORM_LOS",
    "LEFT",
    "TIMEOUT",
]

# the pre-enum module-level names, kept as aliases of the members (ints, so numpy takes them)
FLYING = Outcome.FLYING
REACHED = Outcome.REACHED
AIRCRAFT_LOS = Outcome.AIRCRAFT_LOS
STORM_LOS = Outcome.STORM_LOS
LEFT = Outcome.LEFT_AIRSPACE
TIMEOUT = Outcome.TIMEOUT


#: the simulator's implementations (``AirspaceSim(kernels=...)``)
KERNELS = ("numpy", "numba")
#: environment variable choosing the implementation where ``kernels`` is not given
KERNELS_ENV = "STORM_AIRSPACE_KERNELS"
#: the arguments of the step and observe kernels with one row per scenario (the others:
#: the step's parameters; the probe directions, box coefficients and parameters)
_STEP_PER_ENV = tuple(i for i in range(25) if i != 2)
_OBSERVE_PER_ENV = (*range(12), 17, 18)
#: the compiled kernels module once imported (module-level, not per simulator: a simulator
#: stays picklable and deep-copyable)
_nb = None


def resolve_kernels(kernels: str | None = None) -> str:
    """The implementation to use: ``"numba"`` or ``"numpy"``.

    Args:
        kernels: ``"numba"``, ``"numpy"`` or ``"auto"`` (numba if it imports, else numpy);
            None reads :data:`KERNELS_ENV` (unset or empty: ``"auto"``).

    Raises:
        ValueError: an unknown name.
        ImportError: ``"numba"`` asked for and numba does not import.
    """
    src = "kernels" if kernels is not None else KERNELS_ENV
    name = (kernels if kernels is not None else os.environ.get(KERNELS_ENV, "")).strip().lower()
    name = name or "auto"
    if name not in KERNELS + ("auto",):
        raise ValueError(f"{src}={name!r} is invalid: expected one of numba, numpy, auto")
    if name == "numpy":
        return name
    global _nb
    try:
        from . import _kernels
    except ImportError as err:
        if name == "numba":
            raise ImportError(f"{src}=numba but numba does not import: {err}") from err
        return "numpy"
    _nb = _kernels
    return "numba"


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


class AirspaceSim:
    """E independent storm-airspace scenarios of N aircraft, stepped together.

    Args:
        config: the scenario family; ignored fields are replaced by ``scenario``'s if given.
        num_envs: number of scenarios E run side by side.
        scenario: if given, every reset replays this scenario (with ``sigma = 0`` the same
            episode each time).
        seed: seed of the generator that draws scenarios and position noise.
        kernels: ``"numba"`` (compiled kernels), ``"numpy"`` (the reference code) or
            ``"auto"``; None: the ``STORM_AIRSPACE_KERNELS`` environment variable, else auto
            (see :func:`resolve_kernels`). Both give the same results.
        threads: threads the compiled kernels run on, each on a contiguous chunk of the
            scenarios (the same results as one); None: the ``STORM_AIRSPACE_THREADS``
            environment variable, else 1. The numpy path ignores it.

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
        kernels: str | None = None,
        threads: int | None = None,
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
        # per-heading features for the mask's products: rows (1, -V ux, -V uy) and
        # (1, -2V ux, -2V uy) for aircraft pairs, (1, ux, uy, ux^2, ux uy, uy^2) for storms
        mu, V = self._mask_u, config.step_nm
        one = np.ones(mu.shape[0])
        self._mask_lin = np.stack(
            [one, -V * mu[:, 0], -V * mu[:, 1], one, -2 * V * mu[:, 0], -2 * V * mu[:, 1]]
        ).astype(np.float32)
        self._mask_poly = np.stack(
            [one, mu[:, 0], mu[:, 1], mu[:, 0] ** 2, mu[:, 0] * mu[:, 1], mu[:, 1] ** 2]
        ).astype(np.float32)
        # per-heading quadratic features (ux^2, ux uy, uy^2) for the ellipse terms
        quad = lambda u: np.stack([u[:, 0] ** 2, u[:, 0] * u[:, 1], u[:, 1] ** 2])  # noqa: E731
        self._mask_quad = quad(self._mask_u)  # [3, B*M]
        self._probe_quad = quad(self._probe_u)  # [3, B]
        self._probe_deg = np.rad2deg(self._probe_h)
        # ray_box per probe and axis: t = (w - x) / ux for ux > 0, x / -ux for ux < 0, and
        # "never" (1e12, capped at the probe range later) for ux = 0; rows (wall, x, 1)
        coef = []
        for comp in (self._probe_u[:, 0], self._probe_u[:, 1]):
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
        self._box_coef = coef
        self.kernels = resolve_kernels(kernels)
        self._fast = self.kernels == "numba"
        self.threads = resolve_threads(threads)
        if self._fast:
            self._init_kernels()

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.__dict__.setdefault("threads", 1)  # pickled before the option existed
        if self.__dict__.get("_fast"):
            resolve_kernels("numba")  # unpickled in a fresh process: import the kernels there

    def _init_kernels(self) -> None:
        """The compiled kernels and their constant arguments."""
        cfg = self.cfg
        w, h = cfg.size_nm
        self._nb_box = np.ascontiguousarray(np.stack(self._box_coef))  # [2, 3, B]
        self._nb_noise = np.empty((0, 0))
        wd, wh, ws, wc, wx = cfg.reward_weights
        self._nb_step = np.array(
            [
                cfg.sigma,
                float(np.deg2rad(cfg.max_turn_deg)),
                cfg.step_nm,
                cfg.max_turn_deg,
                cfg.storm_update_steps,
                cfg.separation_nm**2,
                cfg.storm_buffer_nm,
                cfg.exit_radius_nm,
                w,
                h,
                cfg.episode_steps,
                wd,
                wh,
                ws,
                wc,
                wx,
                float(cfg.terminate_on_violation),
                4,  # ellipse iterations, as ellipse_distance's default
            ]
        )
        self._nb_mask_f = np.array(
            [
                cfg.step_nm,
                cfg.probe_range_nm,
                cfg.separation_nm + cfg.mask_margin_nm,
                cfg.storm_buffer_nm + cfg.mask_margin_nm,
                w,
                h,
                float(cfg.mask_boundary),
                cfg.mask_boundary_nm,
                cfg.probe_range_nm / cfg.step_nm,
                cfg.exit_radius_nm,
                cfg.desired_buffer_deg,
            ]
        )
        self._nb_mask_i = np.array(
            [self.B, int(cfg.mask_stop_at_exit), cfg.mask_fallback_levels], np.int64
        )
        ly = self.layout
        self._nb_obs_f = np.array(
            [w, h, cfg.probe_range_nm, cfg.separation_nm, cfg.storm_buffer_nm, cfg.step_nm,
             cfg.episode_steps],
            np.float64,
        )  # fmt: skip
        self._nb_obs_i = np.array(
            [ly["probes"].start, ly["storms"].start, ly["aircraft"].start, ly["time"].start,
             ly["active"].start, cfg.n_obs_storms, cfg.n_obs_aircraft],
            np.int64,
        )  # fmt: skip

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
        return (self.outcome != Outcome.FLYING).all(-1)

    @property
    def straight_nm(self) -> np.ndarray:
        return np.hypot(*(self.exit - self.entry).transpose(2, 0, 1))

    # ------------------------------------------------------------------ reset
    def seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Start new scenarios in the envs where ``mask`` [E] is True (all if None)."""
        idx = np.arange(self.E) if mask is None else np.flatnonzero(mask)
        # fresh arrays, not in-place writes: the last step's outcomes and flags may have been
        # handed out as zero-copy views (torch.from_numpy) and must keep their values
        for name in ("outcome", "active", "first_violation", "t"):
            setattr(self, name, getattr(self, name).copy())
        if idx.size and self.scenario is not None:
            self._load_arrays(idx, stack_scenarios([self.scenario] * idx.size))
        elif idx.size:  # drawn in env order, by the implementation of the simulator's kernels
            self._load_arrays(
                idx, generate_arrays(self.cfg, self.rng, idx.size, kernels=self.kernels)
            )
        self.t[idx] = 0
        self._enter(idx)
        if self.S and idx.size:
            # only the restarted scenarios: the others keep their (unchanged) distances
            if idx.size == self.E:
                self._update_storm_dist()
            else:
                self.storm_dist = self.storm_dist.copy()
                self.storm_dist[idx] = self._subset(idx)._storm_dist()

    def _load(self, e: int, sc: Scenario) -> None:
        """Load scenario ``sc`` into env ``e``."""
        self._load_arrays(np.array([e]), stack_scenarios([sc]))

    def _load_arrays(self, idx: np.ndarray, sc: dict[str, np.ndarray]) -> None:
        """:meth:`_load` of scenario ``k`` of ``sc`` (:func:`.scenario.generate_arrays`'
        arrays [count, ...]) into env ``idx[k]`` for every k, one assignment per array
        (elementwise the same operations, so the same values)."""
        self.entry[idx] = sc["entry"]
        self.exit[idx] = sc["exit"]
        self.entry_step[idx] = sc["entry_step"]
        self.pos[idx] = sc["entry"]
        d = sc["exit"] - sc["entry"]
        self.hdg[idx] = np.arctan2(d[..., 0], d[..., 1])
        self.outcome[idx] = Outcome.FLYING
        self.active[idx] = False
        self.first_violation[idx] = Outcome.FLYING
        self.flown_nm[idx] = 0.0
        self.heading_changes[idx] = 0
        if not self.S:
            return
        self.s_c0[idx] = sc["storm_center"]
        self.s_v[idx] = sc["storm_velocity_kt"] * self.cfg.dt_s / 3600.0
        self.s_a[idx] = sc["storm_semi_major_nm"]
        # paper Eq. 4 tests the disc of the major-axis radius: a circle cell everywhere
        circle = self.cfg.storm_test == "circle"
        self.s_b[idx] = sc["storm_semi_major_nm" if circle else "storm_semi_minor_nm"]
        self.s_ang[idx] = np.deg2rad(sc["storm_angle_deg"])

    def _enter(self, idx: np.ndarray | None = None) -> np.ndarray:
        """Activate aircraft whose entry step is now; returns the [E, N] newly entered."""
        new = (self.entry_step == self.t[:, None]) & (self.outcome == Outcome.FLYING) & ~self.active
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
        if self._fast:
            return self._step_kernel(a)
        flew = self.active.copy()
        d_prev = _norm2(self.exit - self.pos)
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
        d2 = self._pair_offsets()[2]
        pair = act[:, :, None] & act[:, None, :] & ~self._eye
        los_ac = (pair & (d2 < cfg.separation_nm**2)).any(-1)
        self._update_storm_dist()
        los_st = act & (self.storm_dist < cfg.storm_buffer_nm).any(-1) & ~los_ac
        los_ac &= act
        d_now = _norm2(self.exit - self.pos)
        reached = act & (d_now < cfg.exit_radius_nm) & ~los_ac & ~los_st
        w, h = cfg.size_nm
        outside = (
            (self.pos[..., 0] < 0)
            | (self.pos[..., 0] > w)
            | (self.pos[..., 1] < 0)
            | (self.pos[..., 1] > h)
        )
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
        viol = np.where(
            los_ac, Outcome.AIRCRAFT_LOS, np.where(los_st, Outcome.STORM_LOS, Outcome.FLYING)
        )
        self.first_violation = np.where(
            (self.first_violation == Outcome.FLYING) & (viol != Outcome.FLYING),
            viol,
            self.first_violation,
        )
        end = np.full_like(self.outcome, Outcome.FLYING)
        end = np.where(left, Outcome.LEFT_AIRSPACE, end)
        end = np.where(reached, Outcome.REACHED, end)
        if cfg.terminate_on_violation:
            end = np.where(viol != Outcome.FLYING, viol, end)
        timeout = (
            (self.t >= cfg.episode_steps)[:, None]
            & (self.outcome == Outcome.FLYING)
            & (end == Outcome.FLYING)
        )
        end = np.where(timeout, Outcome.TIMEOUT, end)
        if not cfg.terminate_on_violation:
            # an aircraft that lost separation is counted by its first violation
            end = np.where(
                (end != Outcome.FLYING) & (self.first_violation != Outcome.FLYING),
                self.first_violation,
                end,
            )
        ended = end != Outcome.FLYING
        self.outcome = np.where(ended, end, self.outcome)
        self.active &= ~ended
        self.ended_now = ended
        return reward, cost

    def _step_kernel(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`step` by the compiled kernel (``a``: the checked, clipped action)."""
        E, N = self.E, self.N
        # the same draw as the numpy step, so both paths fly the same noise
        noise = self.rng.standard_normal((E, N)) if self.cfg.sigma > 0 else self._nb_noise
        # fresh arrays where the numpy step makes them (outcomes and flags may be out as views)
        hdg, outcome = np.empty_like(self.hdg), np.empty_like(self.outcome)
        first, ended = np.empty_like(self.first_violation), np.empty((E, N), bool)
        storm_dist = np.empty((E, N, self.S))
        reward, cost = np.empty((E, N)), np.empty((E, N))
        args = (
            a, noise, self._nb_step, self.hdg, hdg, self.pos, self.flown_nm,
            self.heading_changes, self.t, self.entry_step, self.active, self.outcome, outcome,
            self.first_violation, first, ended, self.exit, self.s_c0, self.s_v, self.s_a,
            self.s_b, self.s_ang, storm_dist, reward, cost,
        )  # fmt: skip
        run_chunked(_nb.step, args, _STEP_PER_ENV, E, self.threads)
        self.hdg, self.outcome, self.first_violation = hdg, outcome, first
        self.ended_now = ended
        if self.S:
            self.storm_dist = storm_dist
        return reward, cost

    # ------------------------------------------------------------------ geometry helpers
    # Every per-step computation below is vectorised over all (env, aircraft, other) triples
    # at once. Pairwise tests run only on the pairs a cheap distance bound keeps, and the
    # per-heading quantities (closest approach, ray hits) are written as small matrix
    # products of per-pair features with per-heading features, so no [pairs, headings, 2]
    # temporaries are built. Several-times-slower ufuncs (np.hypot, np.mod on big arrays)
    # are avoided in the hot paths.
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

    def _storm_dist(self, pos: np.ndarray | None = None) -> np.ndarray:
        """[E, N, S] distance (NM) of every aircraft (or of ``pos`` [E, N, 2]) to every
        storm ellipse (0 inside)."""
        if self._fast:
            p = self.pos if pos is None else np.ascontiguousarray(pos, dtype=np.float64)
            return _nb.storm_distance(p, self.storm_center, self.s_ang, self.s_a, self.s_b, 4)
        q = self._storm_frame(pos)[0]
        return ellipse_distance(q, self.s_a[:, None, :], self.s_b[:, None, :])

    def _update_storm_dist(self) -> None:
        if self.S:
            self.storm_dist = self._storm_dist()

    #: per-scenario arrays (first axis E): what a subset of the scenarios consists of
    _PER_ENV = (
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

    def _subset(self, idx: np.ndarray) -> AirspaceSim:
        """A detached copy of the scenarios ``idx``: same config, their state only."""
        sub = object.__new__(type(self))
        sub.__dict__.update(self.__dict__)
        for name in self._PER_ENV:
            setattr(sub, name, getattr(self, name)[idx])
        sub.E = int(len(idx))
        return sub

    def candidate_bin(self, action: np.ndarray) -> np.ndarray:
        """[E, N] mask bin of the heading each action leads to from the current heading."""
        h = np.rad2deg(self.hdg) + np.clip(action, -1, 1) * self.cfg.max_turn_deg
        return (np.floor((h % 360.0) / self.cfg.bin_width_deg).astype(np.int64)) % self.B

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

    # ------------------------------------------------------------------ mask
    def action_mask(self, _geo: tuple | None = None) -> np.ndarray:
        """[E, N, B] time-dependent mask over absolute heading bins.

        A bin is unsafe (0) when flying straight at any of its sample headings, from the next
        step on and for the time it takes to fly ``probe_range_nm``, brings the aircraft within
        ``separation_nm + mask_margin_nm`` of another active aircraft flying straight, or
        within ``storm_buffer_nm + mask_margin_nm`` of a storm moving at its velocity (the
        ellipse with both semi-axes grown by that amount). With ``mask_stop_at_exit`` a
        heading's look-ahead ends at the step it lands in the exit disc. When every bin of an
        aircraft is unsafe, its look-ahead is halved, up to ``mask_fallback_levels`` times,
        so that the mask still shows the headings that stay clear longest. A safe bin is
        desired (1) when its centre is within ``desired_buffer_deg`` of the bearing to the
        exit, otherwise undesired (0.5).
        """
        if self._fast:
            return self._mask_kernel(self.storm_center)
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
        E, N, B = self.E, self.N, self.B
        K = self._mask_u.shape[0]
        M = K // B
        V = cfg.step_nm
        T = float(np.max(horizon))
        (dx, dy, d2), sframe = geo
        unsafe = np.zeros((E * N, B), bool)

        def mark(rows, bad):
            bad = bad.reshape(-1, B, M)
            # OR over the M samples of each bin by slices: .any(-1) over a tiny last axis is
            # an order of magnitude slower
            acc = bad[..., 0].copy()
            for m in range(1, M):
                acc |= bad[..., m]
            p, k = np.nonzero(acc)
            unsafe[rows[p], k] = True

        # aircraft-aircraft: closest approach of straight lines in [1, T] steps; with
        # D = p_j - p_i and own velocity V u, the relative motion is linear in u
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
            mark(rows, self._closest_below(d2[e, i, j].astype(np.float32), dv, vr2, R * R, hz))
        # aircraft-storm: closest approach to the grown ellipse, in its unit-circle frame
        if self.S:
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
                mark(rows, self._closest_below(dd, qw, ww, 1.0, hz))
        if cfg.mask_boundary:
            self._mark_boundary(alive, unsafe, scale * cfg.mask_boundary_nm)
        return unsafe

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

    # ------------------------------------------------------------------ probes
    def probes(self, _geo: tuple | None = None) -> np.ndarray:
        """[E, N, B] distance (NM) along each probe to the nearest aircraft protected disc
        (radius ``separation_nm``), grown storm ellipse (``storm_buffer_nm``) or boundary,
        capped at ``probe_range_nm``."""
        cfg = self.cfg
        if self._fast:
            w, h = cfg.size_nm
            args = (
                self.pos, self.active, self.storm_center, self.s_a, self.s_b, self.s_ang,
                self._probe_u, self._probe_quad, self._nb_box, cfg.probe_range_nm,
                cfg.separation_nm, cfg.storm_buffer_nm, w, h,
            )  # fmt: skip
            return run_chunked(_nb.probes, args, range(6), self.E, self.threads, stack=True)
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
        return np.minimum(out, rng_).reshape(E, N, B)

    # ------------------------------------------------------------------ observation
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

    def observe(self, envs: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Local observations [E, N, obs_dim], the action mask [E, N, B], the global state
        [E, state_dim] and the per-aircraft active flag [E, N] (all float32 but ``active``).

        Args:
            envs: if given, indices (or a boolean mask [E]) of the scenarios to observe; the
                arrays then have that many rows instead of E (e.g. after a partial reset).
        """
        if envs is not None:
            idx = np.asarray(envs)
            idx = np.flatnonzero(idx) if idx.dtype == bool else idx.astype(np.int64)
            return self._subset(idx).observe()
        if self._fast:
            return self._observe_kernel()
        cfg = self.cfg
        E, N, S = self.E, self.N, self.S
        w, h = cfg.size_nm
        L = max(w, h)
        pr = cfg.probe_range_nm
        sc = 100.0  # NM scale of relative positions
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
        # nearest storms: one gather of a per-storm feature table. Gathers use flat indices
        # (ndarray.take): np.take_along_axis costs ten times more at these sizes
        ks = min(cfg.n_obs_storms, S)
        if ks:
            c = self.storm_center
            table = np.concatenate(
                [
                    c,
                    self.s_v / cfg.step_nm * 4.0,
                    (self.s_a / pr)[..., None],
                    (self.s_b / pr)[..., None],
                    np.sin(2 * self.s_ang)[..., None],
                    np.cos(2 * self.s_ang)[..., None],
                ],
                -1,
            ).reshape(E * S, 8)
            order = np.argsort(self.storm_dist, axis=-1)[..., :ks]  # [E, N, ks]
            g = table[order + (np.arange(E) * S)[:, None, None]]  # [E, N, ks, 8]
            feat = np.zeros((E, N, cfg.n_obs_storms, 10), np.float32)
            feat[:, :, :ks, 0:2] = np.clip((g[..., 0:2] - self.pos[:, :, None, :]) / sc, -3, 3)
            feat[:, :, :ks, 2:8] = g[..., 2:8]
            sd = self.storm_dist.take(order + (np.arange(E * N) * S).reshape(E, N, 1))
            feat[:, :, :ks, 8] = np.clip((sd - cfg.storm_buffer_nm) / pr, -1, 3)
            feat[:, :, :ks, 9] = 1.0
            obs[..., ly["storms"]] = feat.reshape(E, N, -1)
        # nearest other active aircraft
        ka = min(cfg.n_obs_aircraft, N - 1)
        if ka:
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
            obs[..., ly["aircraft"]] = feat.transpose(1, 2, 3, 0).reshape(E, N, -1)
        mask = self.action_mask(geo)
        obs[..., ly["time"]] = (self.t / cfg.episode_steps)[:, None, None]
        obs[..., ly["active"]] = self.active[..., None]
        # global state: every aircraft and storm, for centralised critics
        state = np.zeros((E, self.state_dim), np.float32)
        ac = np.concatenate(
            [
                pos_n,
                hv,
                to_exit / L,
                self.active[..., None],
                ((self.outcome == Outcome.FLYING) & ~self.active)[..., None],
            ],
            -1,
        )  # [E, N, 8]
        state[:, : 8 * N] = ac.reshape(E, -1)
        if S:
            c = self.storm_center
            st = np.concatenate(
                [
                    np.stack([c[..., 0] / w, c[..., 1] / h], -1) * 2 - 1,
                    self.s_v / cfg.step_nm * 4.0,
                    (self.s_a / pr)[..., None],
                    (self.s_b / pr)[..., None],
                    np.sin(2 * self.s_ang)[..., None],
                    np.cos(2 * self.s_ang)[..., None],
                ],
                -1,
            )
            state[:, 8 * N : 8 * N + 8 * S] = st.reshape(E, -1)
        state[:, -1] = self.t / cfg.episode_steps
        return {
            "observation": obs,
            "action_mask": mask,
            "state": state,
            "active": self.active.copy(),
        }

    def _mask_kernel(self, centre: np.ndarray) -> np.ndarray:
        """:meth:`action_mask` by the compiled kernel, with the storm centres ``centre``."""
        args = (
            self.pos, self.hdg, self.exit, self.active, self.outcome, centre, self.s_v,
            self.s_a, self.s_b, self.s_ang, self._mask_u, self._mask_lin, self._mask_poly,
            self._probe_deg, self._nb_mask_f, self._nb_mask_i,
        )  # fmt: skip
        return run_chunked(_nb.action_mask, args, range(10), self.E, self.threads, stack=True)

    def _observe_kernel(self) -> dict[str, np.ndarray]:
        """:meth:`observe` by the compiled kernels."""
        obs = np.zeros((self.E, self.N, self.obs_dim), np.float32)
        state = np.zeros((self.E, self.state_dim), np.float32)
        centre = self.storm_center
        args = (
            self.pos, self.hdg, self.exit, self.active, self.outcome, self.t, centre,
            self.s_v, self.s_a, self.s_b, self.s_ang, self.storm_dist, self._probe_u,
            self._probe_quad, self._nb_box, self._nb_obs_f, self._nb_obs_i, obs, state,
        )  # fmt: skip
        run_chunked(_nb.observe, args, _OBSERVE_PER_ENV, self.E, self.threads)
        return {
            "observation": obs,
            "action_mask": self._mask_kernel(centre),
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
