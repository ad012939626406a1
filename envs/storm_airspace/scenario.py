"""Scenarios: the routes, entry steps and storm tracks of one episode.

A :class:`Scenario` fixes everything an episode needs, so it can be replayed exactly or built
from real data (ADS-B routes, tracked storm cells). Random scenarios come from
:func:`generate_scenario`, which places conflicts and storm encounters on purpose so that
flying straight is not enough.

File format (YAML or JSON), coordinates in NM, x east, y north, origin south-west::

    size_nm: [200, 200]
    aircraft:
      - {entry: [0, 100], exit: [90, 200], entry_step: 0}
    storms:
      - {center: [100, 100], velocity_kt: [-60, 0], semi_major_nm: 20,
         semi_minor_nm: 12, angle_deg: 30}

``angle_deg`` is the compass bearing of the storm's major axis (0 = north-south, 90 =
east-west), ``center`` its position at step 0.

Keys: top level ``size_nm``, ``aircraft`` (required) and ``storms``; an aircraft ``entry``,
``exit`` (required) and ``entry_step`` (default 0); a storm ``center``, ``semi_major_nm``,
``semi_minor_nm`` (required), ``velocity_kt`` (default ``[0, 0]``) and ``angle_deg``
(default 0). Any other key is an error (a typo must not silently become a default).

Bounds (every number finite; a value outside raises ValueError naming the entry and field):
box sides in (0, 5000] NM (and at least 20 NM to fly: :class:`AirspaceConfig`); entries and
exits inside the box; ``entry_step`` an integer from 0 to the latest step that leaves the
aircraft time to fly before the episode cap (``max_steps``, default ``150 * larger side /
200``; checked when the scenario meets its config, :meth:`Scenario.config`), and never above
9999; storm centre coordinates within 50 000 NM of the origin, velocity components at most
2000 kt in magnitude, semi-axes in [0.001, 5000] NM, ``angle_deg`` in [-360, 360].

Limits on the file (:mod:`._limits`, docs/environment.md): at most 16 MiB of UTF-8 text,
64 levels of nesting, and in YAML at most 100 aliases and 100 000 values once aliases are
expanded; an error echoes at most 80 characters of a value.

The code, by job: the :class:`Scenario` dataclass and its file format in
:mod:`._scenario_file` (re-exported here: import them from this module), the numpy reference
generator in :mod:`._scenario_reference`; here, the generation entry points and the choice
and check of the compiled path (:mod:`._scenario_kernels`).
"""

from __future__ import annotations

import os

import numpy as np

# the dataclass and its file format, re-exported: import them from here
from ._scenario_file import (
    MAX_STORM_OFFSET_NM,  # noqa: F401
    MIN_AXIS_NM,  # noqa: F401
    Scenario,
    as_scenario,
    load_scenario,
)
from ._scenario_reference import _generate_reference, _scenario, _storm_tracks
from .config import AirspaceConfig

__all__ = [
    "Scenario",
    "as_scenario",
    "load_scenario",
    "generate_scenario",
    "generate_arrays",
    "stack_scenarios",
]


# ---------------------------------------------------------------------------- generation
def _compiled(kernels: str | None):
    """The scenario kernels module where ``kernels`` resolves to numba, else None (the
    numpy reference). The simulator's rule (:func:`storm_airspace.sim.resolve_kernels`,
    restated here because the simulator imports this module): ``"numba"``, ``"numpy"`` or
    ``"auto"`` (numba if it imports); None reads ``STORM_AIRSPACE_KERNELS`` (unset or
    empty: ``"auto"``)."""
    if kernels == "numba" and _KERNELS[0] is not None:  # the simulator's resolved choice
        return _KERNELS[0]
    src = "kernels" if kernels is not None else _KERNELS_ENV
    name = (kernels if kernels is not None else os.environ.get(_KERNELS_ENV, "")).strip().lower()
    name = name or "auto"
    if name not in ("numpy", "numba", "auto"):
        raise ValueError(f"{src}={name!r} is invalid: expected one of numba, numpy, auto")
    if name == "numpy":
        return None
    try:
        from . import _scenario_kernels
    except ImportError as err:
        if name == "numba":
            raise ImportError(f"{src}=numba but numba does not import: {err}") from err
        return None
    _KERNELS[0] = _scenario_kernels
    return _scenario_kernels


#: the environment variable of the simulator's choice (``storm_airspace.sim.KERNELS_ENV``)
_KERNELS_ENV = "STORM_AIRSPACE_KERNELS"
#: the compiled scenario kernels module once imported
_KERNELS: list = [None]


def generate_scenario(
    cfg: AirspaceConfig, rng: np.random.Generator, *, kernels: str | None = None
) -> Scenario:
    """Draw one random scenario of ``cfg`` with built-in conflicts and storm encounters.

    Routes join two points on different sides of the box, with straight length in
    ``cfg.route_length_frac`` of the larger side. Entry steps are uniform in
    ``[0, entry_spread_steps]`` (with ``time_budget``, up to the latest step that leaves
    that budget before the cap), then a ``conflict_fraction`` of the aircraft get the entry
    step that makes them reach a route crossing at the same time as an earlier aircraft.
    A ``storm_on_route_fraction`` of the storms are placed so that they sit on an aircraft's
    straight route when it gets there; the others start anywhere. Entries and exits are kept
    clear of storms at the times they are used. The paper does not publish its generator:
    this is the project's, documented in docs/environment.md.

    ``kernels`` picks the implementation the way the simulator picks its kernels
    (``"numba"``, ``"numpy"``, ``"auto"``; None reads ``STORM_AIRSPACE_KERNELS``): the numpy
    reference (:func:`_generate_reference`) or compiled kernels (:mod:`._scenario_kernels`),
    ten to thirty times faster. Both draw the same random numbers in the same order, give the
    same scenario bit for bit and leave ``rng`` in the same state
    (tests/test_scenario_generation.py holds fingerprints of the reference's scenarios).
    """
    arrays = generate_arrays(cfg, rng, 1, kernels=kernels)
    w, h = cfg.size_nm
    return Scenario(size_nm=(float(w), float(h)), **{k: v[0] for k, v in arrays.items()})


#: the per-scenario arrays of a Scenario, the fields of :func:`generate_arrays`' result
ARRAY_FIELDS = (
    "entry",
    "exit",
    "entry_step",
    "storm_center",
    "storm_velocity_kt",
    "storm_semi_major_nm",
    "storm_semi_minor_nm",
    "storm_angle_deg",
)


def stack_scenarios(scenarios: list[Scenario]) -> dict[str, np.ndarray]:
    """The arrays of ``scenarios`` stacked along a new first axis (they share a config)."""
    return {f: np.stack([getattr(sc, f) for sc in scenarios]) for f in ARRAY_FIELDS}


def generate_arrays(
    cfg: AirspaceConfig, rng: np.random.Generator, count: int, *, kernels: str | None = None
) -> dict[str, np.ndarray]:
    """``count`` scenarios of ``cfg`` drawn one after the other, as ``count`` calls of
    :func:`generate_scenario`, as arrays [count, ...] named like the Scenario fields
    (:data:`ARRAY_FIELDS`); the compiled path draws them in one kernel call."""
    nb = _compiled(kernels)
    if nb is None or type(rng.bit_generator) not in _RESTORABLE:
        return stack_scenarios([_generate_reference(cfg, rng) for _ in range(count)])
    return _generate_compiled(cfg, rng, count, nb)


#: bit generators whose ``state`` restores them exactly (numpy's own), which the compiled
#: path needs; any other takes the reference path
_RESTORABLE = (
    np.random.PCG64,
    np.random.PCG64DXSM,
    np.random.MT19937,
    np.random.Philox,
    np.random.SFC64,
)


def _kernel_args(cfg: AirspaceConfig) -> tuple:
    w, h = cfg.size_nm
    big = max(w, h)
    lo, hi = cfg.route_length_frac[0] * big, cfg.route_length_frac[1] * big
    f = np.array(
        [w, h, lo, hi, cfg.step_nm, cfg.entry_spread_steps, cfg.episode_steps,
         cfg.exit_radius_nm, cfg.separation_nm, *cfg.storm_semi_major_nm, *cfg.storm_axis_ratio],
        np.float64,
    )  # fmt: skip
    budget = np.nan if cfg.time_budget is None else float(cfg.time_budget)
    return f, float(cfg.conflict_fraction), budget


def _generate_compiled(
    cfg: AirspaceConfig, rng: np.random.Generator, count: int, nb
) -> dict[str, np.ndarray]:
    """:func:`_generate_reference` ``count`` times, compiled: one kernel call draws every
    scenario from ``rng`` itself (numba's Generator methods are numpy's algorithms on the
    same bit generator). The kernel takes the courses' sines and cosines from libm, the
    reference from numpy: each one used is checked against numpy's, and where one differs
    (or a route cannot be drawn) the batch is redrawn from the same state, scenario by
    scenario, with numpy's (:func:`_generate_planned`)."""
    w, h = cfg.size_nm
    n, n_s = cfg.n_aircraft, cfg.n_storms
    f, conflicts, budget = _kernel_args(cfg)
    g = np.array(
        [*cfg.storm_speed_kt, cfg.storm_on_route_fraction, cfg.storm_buffer_nm,
         cfg.separation_nm, cfg.dt_s / 3600.0],
        np.float64,
    )  # fmt: skip
    bg = rng.bit_generator
    state = bg.state
    failed, *arrays, courses, sines, cosines, m = nb.batch(
        rng, count, n, n_s, f, g, conflicts, budget
    )
    if failed < 0 and _numpy_trig_agrees(courses[:m], sines[:m], cosines[:m]):
        return dict(zip(ARRAY_FIELDS, arrays, strict=True))
    bg.state = state
    return stack_scenarios([_generate_planned(cfg, rng, nb) for _ in range(count)])


def _numpy_trig_agrees(courses: np.ndarray, sines: np.ndarray, cosines: np.ndarray) -> bool:
    """Whether numpy's sine and cosine of every course (a float, as the reference calls
    them) are bit for bit these."""
    cl = courses.tolist()
    ns = np.array([np.sin(c) for c in cl], np.float64)
    nc = np.array([np.cos(c) for c in cl], np.float64)
    return bool(
        np.array_equal(ns.view(np.int64), sines.view(np.int64))
        and np.array_equal(nc.view(np.int64), cosines.view(np.int64))
    )


def _generate_planned(cfg: AirspaceConfig, rng: np.random.Generator, nb) -> Scenario:
    """One scenario: the compiled :func:`._scenario_kernels.plan` (everything before the
    storm tracks), then the reference's storm loop with numpy's sine and cosine."""
    w, h = cfg.size_nm
    n, n_s = cfg.n_aircraft, cfg.n_storms
    step = cfg.step_nm
    f, conflicts, budget = _kernel_args(cfg)
    failed, entry, exit_, length, t_entry, sa, sb, ang, targets = nb.plan(
        rng, n, n_s, f, conflicts, budget
    )
    if failed >= 0:
        lo, hi = f[2], f[3]
        raise ValueError(f"could not draw a route of {lo:.0f}..{hi:.0f} NM in a {w}x{h} box")
    t_exit = t_entry + length / step
    hours_per_step = cfg.dt_s / 3600.0
    clear = sa + cfg.storm_buffer_nm + cfg.separation_nm

    def clear_of(k, c0, v):
        return nb.storm_clear(c0, v, t_entry, t_exit, entry, exit_, hours_per_step, clear[k])

    centers, vel = _storm_tracks(cfg, rng, entry, exit_, length, t_entry, targets, clear_of)
    return _scenario(cfg, entry, exit_, t_entry, centers, vel, sa, sb, ang)
