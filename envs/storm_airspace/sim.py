"""The batched airspace simulator: E scenarios x N aircraft.

One :meth:`AirspaceSim.step` applies every aircraft's heading change, moves it (paper Eq. 6
and 7 with the multiplicative displacement noise), moves the storms, detects losses of
separation, pays the reward (Eq. 11 to 13) and the cost, and ends aircraft with exactly one
outcome each. :meth:`AirspaceSim.observe` builds the local observations, the time-dependent
action mask and the global state.

Two implementations compute the same thing: the vectorised numpy code (the reference) and
compiled numba kernels (:mod:`._kernels`), several times faster. The kernels are used when
numba imports; ``STORM_AIRSPACE_KERNELS=numpy`` (or ``AirspaceSim(..., kernels="numpy")``)
selects the numpy code, e.g. for debugging.

This module holds the simulator's state, its reset and its public methods, which call the
kernels (through the module-global ``_nb`` that :func:`resolve_kernels` sets) or the numpy
code. The numpy code, by job (mixed into :class:`AirspaceSim`; :func:`obs_layout` re-exported
here): :mod:`._sim_step` (the step), :mod:`._sim_observe` (the observation and the global
state), :mod:`._sim_mask` (the action mask) and :mod:`._sim_geometry` (the per-heading
tables, pair offsets, storm frames and the probes).
"""

from __future__ import annotations

import os

import numpy as np

from ._sim_geometry import _PAIR_BLOCK, _GeometryMixin, _mm, _norm2, heading_tables  # noqa: F401
from ._sim_mask import _MaskMixin
from ._sim_observe import _ObserveMixin, obs_layout
from ._sim_step import _StepMixin
from ._threads import chunks_for, resolve_threads, run_chunked
from .config import AirspaceConfig
from .geometry import (  # heading_vec, ray_box: kept importable from here
    ellipse_distance,
    heading_vec,  # noqa: F401
    ray_box,  # noqa: F401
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


class AirspaceSim(_StepMixin, _ObserveMixin, _MaskMixin, _GeometryMixin):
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
        self.__dict__.update(heading_tables(config, N))  # the mask's and probes' headings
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

    def _chunks(self) -> int:
        """The chunks of scenarios a kernel call runs in (``threads``, where it pays)."""
        return chunks_for(self.threads, self.E, self.N)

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
        return self._step_numpy(a)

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
        run_chunked(_nb.step, args, _STEP_PER_ENV, E, self._chunks())
        self.hdg, self.outcome, self.first_violation = hdg, outcome, first
        self.ended_now = ended
        if self.S:
            self.storm_dist = storm_dist
        return reward, cost

    # ------------------------------------------------------------------ storm distances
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
        return self._action_mask_numpy(_geo)

    def _mask_kernel(self, centre: np.ndarray) -> np.ndarray:
        """:meth:`action_mask` by the compiled kernel, with the storm centres ``centre``."""
        args = (
            self.pos, self.hdg, self.exit, self.active, self.outcome, centre, self.s_v,
            self.s_a, self.s_b, self.s_ang, self._mask_u, self._mask_lin, self._mask_poly,
            self._probe_deg, self._nb_mask_f, self._nb_mask_i,
        )  # fmt: skip
        return run_chunked(_nb.action_mask, args, range(10), self.E, self._chunks(), stack=True)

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
            return run_chunked(_nb.probes, args, range(6), self.E, self._chunks(), stack=True)
        return self._probes_numpy(_geo)

    # ------------------------------------------------------------------ observation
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
        return self._observe_numpy()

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
        run_chunked(_nb.observe, args, _OBSERVE_PER_ENV, self.E, self._chunks())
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
