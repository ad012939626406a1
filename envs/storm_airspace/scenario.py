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
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._limits import echo, json_loads_limited, read_text_limited, yaml_safe_load_limited
from .config import MAX_EPISODE_STEPS, MAX_SIZE_NM, MAX_SPEED_KT, AirspaceConfig

__all__ = [
    "Scenario",
    "as_scenario",
    "load_scenario",
    "generate_scenario",
    "generate_arrays",
    "stack_scenarios",
]


#: largest magnitude of a storm centre coordinate (NM): ten times the largest box
MAX_STORM_OFFSET_NM = 10 * MAX_SIZE_NM
#: smallest storm semi-axis (NM)
MIN_AXIS_NM = 1e-3
_AIRCRAFT_KEYS = ("entry", "exit", "entry_step")
_STORM_KEYS = ("center", "velocity_kt", "semi_major_nm", "semi_minor_nm", "angle_deg")


def _vec(x: Any, where: str, n: int = 2, bound: float | None = None, unit: str = "") -> np.ndarray:
    if isinstance(x, (list, tuple)) and (
        len(x) != n or any(isinstance(v, (list, tuple, Mapping, set)) for v in x)
    ):
        # refused before numpy sees it: a nested list shared through YAML aliases (or built
        # in Python) is small to hold and would be expanded into an array of billions
        raise ValueError(f"scenario {where}: expected {n} finite numbers, got {echo(x)}")
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"scenario {where}: expected {n} numbers, got {echo(x)}") from None
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"scenario {where}: expected {n} finite numbers, got {echo(x)}")
    if bound is not None and np.any(np.abs(arr) > bound):
        raise ValueError(
            f"scenario {where}={arr.tolist()}: expected {n} numbers in "
            f"[-{bound:g}, {bound:g}] {unit}".rstrip()
        )
    return arr


def _num(x: Any, where: str, lo: float, hi: float, unit: str) -> float:
    # an int is compared as it is: math.isfinite(10**400) would raise OverflowError
    if (
        isinstance(x, bool)
        or not isinstance(x, (int, float))
        or (isinstance(x, float) and not math.isfinite(x))
    ):
        raise ValueError(f"scenario {where}: expected a finite number, got {echo(x)}")
    if not lo <= x <= hi:
        raise ValueError(
            f"scenario {where}={echo(x)}: expected a number in [{lo:g}, {hi:g}] {unit}"
        )
    return float(x)


def _unknown(keys: Any, allowed: Any) -> list[str]:
    """The keys of ``keys`` not in ``allowed``, as sorted names: strings as they are, other
    keys (a YAML ``1:``, which does not sort with strings) as their bounded repr."""
    return sorted(k if isinstance(k, str) else echo(k) for k in set(keys) - set(allowed))


def _check_keys(entry: Mapping, allowed: tuple[str, ...], where: str) -> None:
    unknown = _unknown(entry, allowed)
    if unknown:
        raise ValueError(
            f"scenario {where}: unknown key(s) {echo(unknown)}; allowed: {sorted(allowed)}"
        )


@dataclass
class Scenario:
    """One fully specified episode.

    Attributes:
        size_nm: (width, height) of the airspace (NM).
        entry: [N, 2] entry waypoints (NM).
        exit: [N, 2] exit waypoints (NM).
        entry_step: [N] step at which each aircraft appears at its entry, heading for its exit.
        storm_center: [S, 2] storm centres at step 0 (NM).
        storm_velocity_kt: [S, 2] storm velocities (kt, x east / y north).
        storm_semi_major_nm: [S] major-axis radii (NM).
        storm_semi_minor_nm: [S] minor-axis radii (NM).
        storm_angle_deg: [S] compass bearing of each major axis (deg).

    Example:
        >>> s = Scenario.from_dict({"size_nm": [100, 100],
        ...     "aircraft": [{"entry": [0, 50], "exit": [100, 50], "entry_step": 0}],
        ...     "storms": []})
        >>> s.n_aircraft, s.n_storms
        (1, 0)
    """

    size_nm: tuple[float, float]
    entry: np.ndarray
    exit: np.ndarray
    entry_step: np.ndarray
    storm_center: np.ndarray
    storm_velocity_kt: np.ndarray
    storm_semi_major_nm: np.ndarray
    storm_semi_minor_nm: np.ndarray
    storm_angle_deg: np.ndarray

    @property
    def n_aircraft(self) -> int:
        return int(self.entry.shape[0])

    @property
    def n_storms(self) -> int:
        return int(self.storm_center.shape[0])

    # ------------------------------------------------------------------ (de)serialisation
    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Scenario:
        """Build and validate a scenario from the file format's dict; errors name the entry."""
        if not isinstance(d, Mapping):
            raise ValueError(f"scenario: expected a mapping at top level, got {type(d).__name__}")
        unknown = _unknown(d, ("size_nm", "aircraft", "storms"))
        if unknown:
            raise ValueError(
                f"scenario: unknown top-level keys {echo(unknown)}; allowed: "
                "['aircraft', 'size_nm', 'storms']"
            )
        if "size_nm" not in d or "aircraft" not in d:
            raise ValueError("scenario: 'size_nm' and 'aircraft' are required")
        size = _vec(d["size_nm"], "size_nm")
        if np.any(size <= 0) or np.any(size > MAX_SIZE_NM):
            raise ValueError(
                f"scenario size_nm={echo(d['size_nm'])}: expected sides in (0, {MAX_SIZE_NM:g}] NM"
            )
        ac = d["aircraft"]
        if not isinstance(ac, list) or len(ac) == 0:
            raise ValueError("scenario aircraft: expected a non-empty list")
        entry, exit_, steps = [], [], []
        for i, a in enumerate(ac):
            where = f"aircraft[{i}]"
            if not isinstance(a, Mapping):
                raise ValueError(f"scenario {where}: expected a mapping, got {echo(a)}")
            _check_keys(a, _AIRCRAFT_KEYS, where)
            missing = {"entry", "exit"} - set(a)
            if missing:
                raise ValueError(f"scenario {where}: missing {sorted(missing)}")
            e = _vec(a["entry"], f"{where}.entry")
            x = _vec(a["exit"], f"{where}.exit")
            for name, p in (("entry", e), ("exit", x)):
                if np.any(p < -1e-9) or np.any(p > size + 1e-9):
                    raise ValueError(
                        f"scenario {where}.{name}={p.tolist()} lies outside the "
                        f"airspace [0, {size[0]:g}] x [0, {size[1]:g}] NM"
                    )
            if np.hypot(*(x - e)) < 1e-6:
                raise ValueError(f"scenario {where}: entry and exit coincide")
            st = a.get("entry_step", 0)
            if isinstance(st, bool) or not isinstance(st, int) or not 0 <= st < MAX_EPISODE_STEPS:
                # the upper bound also keeps huge integers out of the int64 array below
                raise ValueError(
                    f"scenario {where}.entry_step={echo(st)}: expected an integer in "
                    f"[0, {MAX_EPISODE_STEPS - 1}], below the episode cap"
                )
            entry.append(e)
            exit_.append(x)
            steps.append(st)
        storms = d.get("storms", []) or []
        if not isinstance(storms, list):
            raise ValueError("scenario storms: expected a list")
        sc, sv, sa, sb, sang = [], [], [], [], []
        for k, s in enumerate(storms):
            where = f"storms[{k}]"
            if not isinstance(s, Mapping):
                raise ValueError(f"scenario {where}: expected a mapping, got {echo(s)}")
            _check_keys(s, _STORM_KEYS, where)
            missing = {"center", "semi_major_nm", "semi_minor_nm"} - set(s)
            if missing:
                raise ValueError(f"scenario {where}: missing {sorted(missing)}")
            sc.append(_vec(s["center"], f"{where}.center", bound=MAX_STORM_OFFSET_NM, unit="NM"))
            sv.append(
                _vec(
                    s.get("velocity_kt", [0.0, 0.0]),
                    f"{where}.velocity_kt",
                    bound=MAX_SPEED_KT,
                    unit="kt",
                )
            )
            # semi-axes from 1/1000 NM: the storm distance divides by them
            a_ = _num(s["semi_major_nm"], f"{where}.semi_major_nm", MIN_AXIS_NM, MAX_SIZE_NM, "NM")
            b_ = _num(s["semi_minor_nm"], f"{where}.semi_minor_nm", MIN_AXIS_NM, MAX_SIZE_NM, "NM")
            if b_ > a_:
                raise ValueError(f"scenario {where}: semi_minor_nm={b_} exceeds semi_major_nm={a_}")
            sa.append(a_)
            sb.append(b_)
            sang.append(_num(s.get("angle_deg", 0.0), f"{where}.angle_deg", -360.0, 360.0, "deg"))
        return cls(
            size_nm=(float(size[0]), float(size[1])),
            entry=np.array(entry),
            exit=np.array(exit_),
            entry_step=np.array(steps, dtype=np.int64),
            storm_center=np.array(sc).reshape(-1, 2),
            storm_velocity_kt=np.array(sv).reshape(-1, 2),
            storm_semi_major_nm=np.array(sa),
            storm_semi_minor_nm=np.array(sb),
            storm_angle_deg=np.array(sang),
        )

    def to_dict(self) -> dict:
        """The file-format dict (round-trips through :meth:`from_dict`)."""
        return {
            "size_nm": [float(v) for v in self.size_nm],
            "aircraft": [
                {
                    "entry": self.entry[i].tolist(),
                    "exit": self.exit[i].tolist(),
                    "entry_step": int(self.entry_step[i]),
                }
                for i in range(self.n_aircraft)
            ],
            "storms": [
                {
                    "center": self.storm_center[k].tolist(),
                    "velocity_kt": self.storm_velocity_kt[k].tolist(),
                    "semi_major_nm": float(self.storm_semi_major_nm[k]),
                    "semi_minor_nm": float(self.storm_semi_minor_nm[k]),
                    "angle_deg": float(self.storm_angle_deg[k]),
                }
                for k in range(self.n_storms)
            ],
        }

    def save(self, path: str | Path) -> None:
        path = Path(path)
        text = (
            _yaml_dump(self.to_dict())
            if path.suffix in (".yaml", ".yml")
            else json.dumps(self.to_dict(), indent=2)
        )
        path.write_text(text)

    def config(self, base: AirspaceConfig | None = None) -> AirspaceConfig:
        """``base`` with size, aircraft and storm counts taken from this scenario.

        The episode cap is ``base.max_steps``, or the scaled default of this box
        (``150 * larger side / 200`` steps). Every entry step must leave its aircraft at least
        the steps to fly 5 % of the larger side before the cap.

        Raises:
            ValueError: an entry step is too late for the cap (the message names the aircraft
                and the allowed range), or ``base`` does not fit the scenario.
        """
        base = base or AirspaceConfig()
        steps = base.max_steps
        if steps is None:
            # the scaled default cap of this box; computed here rather than through
            # base.replace(size_nm=...), which would validate generator-only fields
            steps = int(math.ceil(150 * max(self.size_nm) / 200.0))
        latest = self._latest_entry(base.step_nm, steps)
        late = np.flatnonzero(self.entry_step > latest)
        if late.size:
            i = int(late[0])
            cap = (
                f"max_steps={steps}"
                if base.max_steps is not None
                else f"{steps} steps, the default 150 * {max(self.size_nm):g} / 200; raise it "
                "with max_steps"
            )
            allowed = (
                f"expected an integer in [0, {latest}]"
                if latest >= 0
                else f"no entry step fits: the cap is too short for a {max(self.size_nm):g} NM box"
            )
            raise ValueError(
                f"scenario aircraft[{i}].entry_step={int(self.entry_step[i])} is too late for "
                f"the episode cap ({cap}): {allowed}, which leaves the aircraft the steps to "
                "fly 5 % of the larger side"
            )
        return base.replace(
            size_nm=self.size_nm,
            n_aircraft=self.n_aircraft,
            n_storms=self.n_storms,
            max_steps=steps,
            entry_spread_steps=int(self.entry_step.max()),
            route_length_frac=(0.05, 0.05),
        )

    def _latest_entry(self, step_nm: float, steps: int) -> int:
        """The latest entry step AirspaceConfig's checks accept for a cap of ``steps``: below
        the cap, with the (here nominal) shortest route, 5 % of the larger side, still flyable
        in the steps left. The same expression as the config's check, so the two agree."""
        longest = 0.05 * max(self.size_nm)
        latest = min(steps - 1, steps - math.ceil(longest / step_nm))
        while latest >= 0 and longest > step_nm * (steps - latest):
            latest -= 1
        while latest + 1 < steps and not longest > step_nm * (steps - latest - 1):
            latest += 1
        return latest


def _yaml_dump(d: dict) -> str:
    import yaml

    return yaml.safe_dump(d, sort_keys=False)


def load_scenario(path: str | Path) -> Scenario:
    """Read a YAML or JSON scenario file (see the module docstring for the format).

    Raises:
        FileNotFoundError: there is no file at ``path`` (the message names it).
        ValueError: (one line, naming the file) the file is not ``.yaml``, ``.yml`` or
            ``.json``, is larger than 16 MiB, cannot be read as UTF-8 text, cannot be parsed
            (or nests, aliases or holds more than the limits of the module docstring), or is
            not a valid scenario.
    """
    path = Path(path)
    name = repr(str(path))
    if not path.exists():
        raise FileNotFoundError(f"scenario file {name} does not exist")
    if not path.is_file():
        raise ValueError(f"scenario file {name} is not a file (expected a .yaml or .json file)")
    if path.suffix not in (".yaml", ".yml", ".json"):
        raise ValueError(f"scenario file {name}: expected a .yaml, .yml or .json file")
    # the limits of ._limits: size before reading, nesting, aliases and values while parsing
    text = read_text_limited(path, what="scenario file")
    where = f"scenario file {name}"
    if path.suffix == ".json":
        d = json_loads_limited(text, where=where)
    else:
        d = yaml_safe_load_limited(text, where=where)
    try:
        return Scenario.from_dict(d)
    except ValueError as err:
        raise ValueError(f"scenario file {name}: {err}") from None


def as_scenario(scenario: Any) -> Scenario | None:
    """A Scenario from a path (YAML/JSON), a dict in the file format, a Scenario, or None.

    Example:
        >>> as_scenario(None) is None
        True
    """
    if scenario is None or isinstance(scenario, Scenario):
        return scenario
    if isinstance(scenario, (str, Path)):
        return load_scenario(scenario)
    if isinstance(scenario, Mapping):
        return Scenario.from_dict(scenario)
    raise ValueError(
        f"scenario={echo(scenario)} is invalid: expected a path to a YAML/JSON file, a dict in the "
        "scenario file format, a storm_airspace.Scenario or None"
    )


# ---------------------------------------------------------------------------- generation
def _boundary_point(u: np.ndarray, w: float, h: float) -> np.ndarray:
    """Points on the box boundary at perimeter fraction u in [0, 1): counter-clockwise from
    the south-west corner (bottom, right, top, left). Clipped ramps instead of per-side masks:
    this runs a few dozen times per scenario."""
    s = (u % 1.0) * 2 * (w + h)
    x = np.clip(s, 0.0, w) - np.clip(s - (w + h), 0.0, w)
    y = np.clip(s - w, 0.0, h) - np.clip(s - (2 * w + h), 0.0, h)
    return np.stack([x, y], -1)


def _side(p: np.ndarray, w: float, h: float) -> np.ndarray:
    d = np.stack([p[..., 1], w - p[..., 0], h - p[..., 1], p[..., 0]], -1)
    return d.argmin(-1)


def _segment_cross(p1, p2, q1, q2):
    """Intersection parameters (s, t) of segments p1->p2 and q1->q2, or None."""
    r = p2 - p1
    s = q2 - q1
    den = r[0] * s[1] - r[1] * s[0]
    if abs(den) < 1e-9:
        return None
    qp = q1 - p1
    t_p = (qp[0] * s[1] - qp[1] * s[0]) / den
    t_q = (qp[0] * r[1] - qp[1] * r[0]) / den
    if 0.05 < t_p < 0.95 and 0.05 < t_q < 0.95:
        return t_p, t_q
    return None


def _space_entries(entry, t_entry, latest, gap: int, near_nm: float) -> np.ndarray:
    """Entry steps at least ``gap`` apart for entries closer than ``near_nm``, keeping each
    aircraft's time budget where a free slot allows: aircraft are placed in order of their
    drawn step, each at the free step nearest to it, preferring ones within ``[0, latest]``."""
    n = len(t_entry)
    out = np.asarray(t_entry, np.int64).copy()
    placed: list[int] = []
    for i in np.argsort(out, kind="stable"):
        near = [j for j in placed if np.hypot(*(entry[i] - entry[j])) < near_nm]
        if near:
            busy = [(out[j] - gap + 1, out[j] + gap - 1) for j in near]
            free = [
                t
                for t in range(0, int(max(latest[i], out[i])) + gap * (n + 1) + 1)
                if all(not lo <= t <= hi for lo, hi in busy)
            ]
            inside = [t for t in free if t <= latest[i]]
            pool = inside or free
            out[i] = min(pool, key=lambda t: (abs(t - int(out[i])), t))
        placed.append(int(i))
    return out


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


def _storm_tracks(cfg, rng, entry, exit_, length, t_entry, targets, clear_of):
    """The storm loop of the reference, shared by the planned path: per storm up to 50 tries
    of a speed, a course and a start (on an aircraft's route or anywhere), kept at the first
    that ``clear_of(k, c0, v)`` accepts (else the last). Returns centres and velocities."""
    w, h = cfg.size_nm
    n, n_s = cfg.n_aircraft, cfg.n_storms
    step = cfg.step_nm
    centers = np.empty((n_s, 2))
    vel = np.empty((n_s, 2))
    hours_per_step = cfg.dt_s / 3600.0
    for k in range(n_s):
        for _tries in range(50):
            speed = rng.uniform(*cfg.storm_speed_kt)
            course = rng.uniform(0, 2 * np.pi)
            v = speed * np.array([np.sin(course), np.cos(course)])
            if rng.random() < cfg.storm_on_route_fraction:
                a_i = targets[k % n]
                f = rng.uniform(0.35, 0.65)
                meet = entry[a_i] + f * (exit_[a_i] - entry[a_i])
                t_meet = t_entry[a_i] + f * length[a_i] / step
                c0 = meet - v * t_meet * hours_per_step
            else:
                c0 = rng.uniform([0, 0], [w, h])
            # entries and exits clear of this storm at the time they are used
            if clear_of(k, c0, v):
                break
        centers[k], vel[k] = c0, v
    return centers, vel


def _scenario(cfg, entry, exit_, t_entry, centers, vel, sa, sb, ang) -> Scenario:
    w, h = cfg.size_nm
    return Scenario(
        size_nm=(float(w), float(h)),
        entry=entry,
        exit=exit_,
        entry_step=t_entry.astype(np.int64),
        storm_center=centers,
        storm_velocity_kt=vel,
        storm_semi_major_nm=sa,
        storm_semi_minor_nm=sb,
        storm_angle_deg=ang,
    )


def _generate_reference(cfg: AirspaceConfig, rng: np.random.Generator) -> Scenario:
    """:func:`generate_scenario` in numpy: the reference, which fixed every published
    scenario; the compiled path (:func:`_generate_compiled`) must match it bit for bit."""
    w, h = cfg.size_nm
    n, n_s = cfg.n_aircraft, cfg.n_storms
    big = max(w, h)
    lo, hi = cfg.route_length_frac[0] * big, cfg.route_length_frac[1] * big
    step = cfg.step_nm
    entry = np.empty((n, 2))
    exit_ = np.empty((n, 2))
    for i in range(n):
        for _ in range(200):
            e = _boundary_point(rng.random(1), w, h)[0]
            cand = _boundary_point(rng.random(64), w, h)
            d = np.hypot(*(cand - e).T)
            mid = 0.5 * (cand + e)
            inner = np.minimum.reduce([mid[:, 0], w - mid[:, 0], mid[:, 1], h - mid[:, 1]])
            # different sides, and not hugging the boundary (an exit at a corner next to the
            # entry side would otherwise count as another side)
            ok = (
                (d >= lo)
                & (d <= hi)
                & (_side(cand, w, h) != _side(e[None], w, h)[0])
                & (inner >= 0.12 * min(w, h))
            )
            if ok.any():
                entry[i], exit_[i] = e, cand[np.flatnonzero(ok)[0]]
                break
        else:  # pragma: no cover - only for extreme configs
            raise ValueError(f"could not draw a route of {lo:.0f}..{hi:.0f} NM in a {w}x{h} box")
    length = np.hypot(*(exit_ - entry).T)
    spread = cfg.entry_spread_steps
    if cfg.time_budget is None:
        latest = np.full(n, spread)
        t_entry = rng.integers(0, spread + 1, size=n)
    else:  # latest entry that leaves time_budget x the straight flight time before the cap
        fly = (length - cfg.exit_radius_nm) / step
        latest = np.clip(np.floor(cfg.episode_steps - cfg.time_budget * fly), 0, spread)
        latest = latest.astype(np.int64)
        t_entry = rng.integers(0, latest + 1)
    # conflicts: make some aircraft meet an earlier one at their routes' crossing
    order = rng.permutation(n)
    for i in order:
        if rng.random() >= cfg.conflict_fraction:
            continue
        for j in rng.permutation(n):
            if j == i:
                continue
            hit = _segment_cross(entry[i], exit_[i], entry[j], exit_[j])
            if hit is None:
                continue
            ti = t_entry[j] + (hit[1] * length[j] - hit[0] * length[i]) / step
            ti = int(round(ti + rng.uniform(-1.0, 1.0)))
            if 0 <= ti <= latest[i]:
                t_entry[i] = ti
                break
    # in-trail spacing at shared entries: nobody enters on top of another aircraft
    gap = int(math.ceil(2 * cfg.separation_nm / step))
    if cfg.time_budget is None:  # the stress family's rule (its scenarios stay as published)
        for _ in range(n):
            moved = False
            for i in range(n):
                for j in range(i):
                    if (
                        np.hypot(*(entry[i] - entry[j])) < 2 * cfg.separation_nm
                        and abs(int(t_entry[i]) - int(t_entry[j])) < gap
                    ):
                        t_entry[i] = min(int(t_entry[j]) + gap, cfg.episode_steps - 1)
                        moved = True
            if not moved:
                break
    else:
        t_entry = _space_entries(entry, t_entry, latest, gap, 2 * cfg.separation_nm)
    t_exit = t_entry + length / step

    # storms
    sa = rng.uniform(*cfg.storm_semi_major_nm, size=n_s)
    sb = sa * rng.uniform(*cfg.storm_axis_ratio, size=n_s)
    ang = rng.uniform(0.0, 180.0, size=n_s)
    targets = rng.permutation(max(n, 1))
    hours_per_step = cfg.dt_s / 3600.0
    clear = sa + cfg.storm_buffer_nm + cfg.separation_nm

    def clear_of(k, c0, v):
        ce = c0 + v * (t_entry[:, None] * hours_per_step)
        cx = c0 + v * (t_exit[:, None] * hours_per_step)
        return (
            np.hypot(*(ce - entry).T).min() > clear[k]
            and np.hypot(*(cx - exit_).T).min() > clear[k]
        )

    centers, vel = _storm_tracks(cfg, rng, entry, exit_, length, t_entry, targets, clear_of)
    return _scenario(cfg, entry, exit_, t_entry, centers, vel, sa, sb, ang)
