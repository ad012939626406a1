"""Configuration of the storm airspace: one validated dataclass, units in every name.

Conventions used everywhere in the simulator:

* Positions in nautical miles (NM), x east, y north, origin at the south-west corner.
* Headings in degrees, compass convention: 0 = north, 90 = east, clockwise.
* Speeds in knots (kt); one step lasts ``dt_s`` seconds.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from .outcomes import OUTCOMES

__all__ = [
    "AirspaceConfig",
    "PRESETS",
    "Preset",
    "SCENARIO_FAMILIES",
    "preset_config",
    "OUTCOMES",
    "MAX_SIZE_NM",
    "MAX_EPISODE_STEPS",
    "MAX_SPEED_KT",
    "STORM_TESTS",
    "PAPER_FAMILY",
    "STRESS_FAMILY",
    "config_family",
    "parse_overrides",
    "REMOVED_FIELDS",
]

#: Largest airspace side (NM). The step cap grows with the box (150 steps per 200 NM), so an
#: unbounded side gives an evaluation that never ends; 5000 NM (3750 steps) is 8x the paper's
#: largest box.
MAX_SIZE_NM = 5000.0
#: Largest episode cap in steps (``max_steps``, and the latest entry step of a scenario).
MAX_EPISODE_STEPS = 10_000
#: Largest aircraft or storm speed (kt).
MAX_SPEED_KT = 2000.0
#: Largest decision interval (s).
MAX_DT_S = 3600.0
#: Largest magnitude of a reward weight; the TorchRL side carries rewards as float32.
MAX_REWARD_WEIGHT = 1e6
#: Largest position-noise sigma (a step's displacement times 1 + N(0, sigma**2)).
MAX_SIGMA = 10.0

#: Aircraft-storm violation tests (``AirspaceConfig.storm_test``).
STORM_TESTS = ("ellipse", "circle")


def _err(name: str, value: Any, allowed: str) -> ValueError:
    return ValueError(f"AirspaceConfig.{name}={value!r} is invalid: {allowed}")


@dataclass(frozen=True)
class AirspaceConfig:
    """Every parameter of a storm-airspace scenario family.

    Attributes:
        size_nm: airspace width and height (NM), x east / y north.
        n_aircraft: aircraft per scenario (agents).
        speed_kt: ground speed of every aircraft (kt), constant.
        dt_s: decision interval (s); one heading change per aircraft per step.
        max_steps: episode cap in steps; ``None`` scales the paper's 150 steps for a 200 NM box
            with the larger side of the box (``150 * max(size_nm) / 200``).
        max_turn_deg: largest heading change per step (deg); action 1 means ``+max_turn_deg``
            (clockwise, to the right).
        separation_nm: minimum aircraft-aircraft separation (NM); closer is a loss of
            separation (LOS).
        storm_buffer_nm: minimum distance between an aircraft and a storm ellipse (NM).
        n_storms: storm cells per scenario.
        storm_semi_major_nm: range of the ellipse's major-axis radius (NM).
        storm_axis_ratio: range of semi-minor / semi-major.
        storm_speed_kt: range of storm cell speeds (kt).
        storm_update_steps: storm positions are updated every this many steps (they jump by
            their velocity times the elapsed time).
        storm_test: the aircraft-storm violation test, used alike by the LOS outcome, the
            mask, the probes and the observation. ``"ellipse"``: closer than
            ``storm_buffer_nm`` to the cell's ellipse. ``"circle"``: paper Eq. 4, closer than
            ``semi_major + storm_buffer_nm`` to the cell's centroid (the cell counts as the
            disc of its major-axis radius; scenarios keep their semi-minor axes, so both tests
            fly the same draws).
        n_probes: probes (and mask bins) around each aircraft, evenly spaced in absolute
            heading; bin k covers ``[k, k+1) * 360 / n_probes`` deg.
        probe_range_nm: probe detection radius (NM); also the mask look-ahead distance.
        mask_samples_per_bin: headings tested per mask bin (bin edges and interior, evenly).
        mask_margin_nm: extra distance (NM) added to separation and storm buffer in the mask's
            look-ahead, so the look-ahead errs on the safe side.
        mask_boundary: also mark a bin unsafe when its straight look-ahead leaves the airspace
            within ``mask_boundary_nm`` at a point more than ``probe_range_nm / 2`` from the exit.
        mask_boundary_nm: look-ahead (NM) of the boundary rule.
        mask_stop_at_exit: end a heading's look-ahead at the step it lands in the exit disc
            (the aircraft finishes there), so a storm or aircraft beyond the exit does not
            close the approach to it.
        mask_fallback_levels: when every bin of an aircraft is unsafe, halve its look-ahead
            (storms, aircraft and boundary) up to this many times, so the mask still shows
            the headings that stay clear longest (0: an all-unsafe mask stays all unsafe).
        desired_buffer_deg: a safe bin is desired when its centre lies within this angle of
            the bearing to the exit.
        sigma: position noise; each step's displacement is multiplied by ``1 + u``,
            ``u ~ N(0, sigma**2)`` (paper Eq. 6).
        entry_spread_steps: aircraft entry steps are drawn from ``[0, entry_spread_steps]``.
        time_budget: if set (a factor >= 1), an aircraft enters no later than the cap minus
            ``time_budget`` times its straight flight time (and not before step 0), so it has
            the time to fly that many times its straight route; None: entries ignore the cap.
        exit_radius_nm: an aircraft within this distance of its exit has reached it.
        route_length_frac: range of entry-to-exit straight distance, as a fraction of the
            larger box side.
        conflict_fraction: fraction of aircraft whose entry step is set so that, flown
            straight, they meet an earlier aircraft at their routes' crossing point.
        storm_on_route_fraction: fraction of storms placed so that, flown straight, an
            aircraft meets them mid-route.
        n_obs_storms: nearest storm cells described in each observation.
        n_obs_aircraft: nearest other aircraft described in each observation.
        reward_weights: (dist, heading, sepa, cell, exit) weights of paper Eq. 12/13.
        terminate_on_violation: True (paper protocol): an aircraft's first LOS ends its flight.
            False: it flies on, and every step in violation costs 1.

    Bounds: every number must be finite, and sizes are bounded so that an episode ends and
    the simulation stays finite: box sides in [20, 5000] NM (:data:`MAX_SIZE_NM`),
    ``max_steps`` at most 10 000 (:data:`MAX_EPISODE_STEPS`), speeds (``speed_kt``,
    ``storm_speed_kt``) at most 2000 kt, ``dt_s`` at most 3600 s, distances
    (``separation_nm``, ``storm_buffer_nm``, ``storm_semi_major_nm``, ``probe_range_nm``,
    ``mask_margin_nm``, ``mask_boundary_nm``, ``exit_radius_nm``) at most 5000 NM,
    ``probe_range_nm`` at least 1 NM, ``sigma`` at most 10 and reward weights at most 1e6 in
    magnitude. A value outside raises ValueError naming the field and the allowed range.
    """

    size_nm: tuple[float, float] = (200.0, 200.0)
    n_aircraft: int = 8
    speed_kt: float = 400.0
    dt_s: float = 12.0
    max_steps: int | None = None
    max_turn_deg: float = 30.0
    separation_nm: float = 5.0
    storm_buffer_nm: float = 5.0
    n_storms: int = 3
    storm_semi_major_nm: tuple[float, float] = (10.0, 25.0)
    storm_axis_ratio: tuple[float, float] = (0.4, 0.8)
    storm_speed_kt: tuple[float, float] = (50.0, 90.0)
    storm_update_steps: int = 5
    storm_test: str = "ellipse"
    n_probes: int = 12
    probe_range_nm: float = 30.0
    mask_samples_per_bin: int = 3
    mask_margin_nm: float = 2.0
    mask_boundary: bool = True
    mask_boundary_nm: float = 10.0
    mask_stop_at_exit: bool = True
    mask_fallback_levels: int = 2
    desired_buffer_deg: float = 30.0
    sigma: float = 0.0
    entry_spread_steps: int = 40
    time_budget: float | None = None
    exit_radius_nm: float = 5.0
    route_length_frac: tuple[float, float] = (0.45, 0.7)
    conflict_fraction: float = 0.3
    storm_on_route_fraction: float = 1 / 3
    n_obs_storms: int = 3
    n_obs_aircraft: int = 3
    reward_weights: tuple[float, float, float, float, float] = (-0.5, -1.0, -10.0, -8.0, 10.0)
    terminate_on_violation: bool = True

    def __post_init__(self) -> None:
        # tuples from yaml/hydra arrive as lists: normalise so the dataclass stays hashable
        for f in (
            "size_nm",
            "storm_semi_major_nm",
            "storm_axis_ratio",
            "storm_speed_kt",
            "route_length_frac",
            "reward_weights",
        ):
            v = getattr(self, f)
            if isinstance(v, (int, float)) and f == "size_nm":
                v = (float(v), float(v))
            if not isinstance(v, Sequence) or isinstance(v, str):
                raise _err(f, v, "expected a sequence of numbers")
            try:
                v = tuple(float(x) for x in v)
            except (TypeError, ValueError):
                raise _err(f, v, "expected a sequence of numbers") from None
            object.__setattr__(self, f, v)
        self._validate()

    # ------------------------------------------------------------------ validation
    def _validate(self) -> None:
        # scalar fields first, by the type of their default: a string, a bool or a NaN/inf
        # where a number belongs must raise ValueError, not TypeError or pass silently
        for f in dataclasses.fields(self):
            v, d = getattr(self, f.name), f.default
            if isinstance(d, bool) or not isinstance(d, (int, float)):
                continue
            if v is None and "None" in str(f.type):  # optional: checked on its own below
                continue
            if isinstance(d, int) and (isinstance(v, bool) or not isinstance(v, numbers.Integral)):
                raise _err(f.name, v, "expected an integer")
            if isinstance(d, float) and (
                isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v)
            ):
                raise _err(f.name, v, "expected a finite number")

        def positive(name, integer=False):
            v = getattr(self, name)
            if integer and (not isinstance(v, int) or isinstance(v, bool)):
                raise _err(name, v, "expected a positive integer")
            if (
                not isinstance(v, (int, float))
                or isinstance(v, bool)
                or not math.isfinite(v)
                or v <= 0
            ):
                raise _err(name, v, "expected a finite number > 0")

        def at_most(name, hi, unit, lo=None):
            # after the type checks: the bounds that keep the simulation finite
            v = getattr(self, name)
            if v > hi or (lo is not None and v < lo):
                low = f"[{lo:g}, " if lo is not None else "at most "
                high = f"{hi:g}]" if lo is not None else f"{hi:g}"
                raise _err(name, v, f"expected {low}{high} {unit}".rstrip())

        def rng(name, lo, hi, n=2):
            v = getattr(self, name)
            if len(v) != n or not all(math.isfinite(x) for x in v):
                raise _err(name, v, f"expected {n} finite numbers")
            if n == 2 and not (lo <= v[0] <= v[1] <= hi):
                raise _err(name, v, f"expected (low, high) with {lo} <= low <= high <= {hi}")

        # width and height in any order: (low, high) ranges are the other tuple fields
        if len(self.size_nm) != 2 or not all(math.isfinite(x) for x in self.size_nm):
            raise _err("size_nm", self.size_nm, "expected 2 finite numbers (width, height)")
        if min(self.size_nm) < 20 or max(self.size_nm) > MAX_SIZE_NM:
            raise _err("size_nm", self.size_nm, f"both sides must be in [20, {MAX_SIZE_NM:g}] NM")
        positive("n_aircraft", integer=True)
        positive("speed_kt")
        at_most("speed_kt", MAX_SPEED_KT, "kt")
        positive("dt_s")
        at_most("dt_s", MAX_DT_S, "s")
        if self.max_steps is not None:
            positive("max_steps", integer=True)
            if self.max_steps > MAX_EPISODE_STEPS:
                raise _err(
                    "max_steps",
                    self.max_steps,
                    f"expected None or an integer in [1, {MAX_EPISODE_STEPS}]",
                )
        if not (0 < self.max_turn_deg <= 180):
            raise _err("max_turn_deg", self.max_turn_deg, "expected 0 < max_turn_deg <= 180")
        positive("separation_nm")
        at_most("separation_nm", MAX_SIZE_NM, "NM")
        if not (isinstance(self.storm_buffer_nm, (int, float)) and self.storm_buffer_nm >= 0):
            raise _err("storm_buffer_nm", self.storm_buffer_nm, "expected a number >= 0")
        at_most("storm_buffer_nm", MAX_SIZE_NM, "NM")
        if (
            not isinstance(self.n_storms, int)
            or isinstance(self.n_storms, bool)
            or self.n_storms < 0
        ):
            raise _err("n_storms", self.n_storms, "expected an integer >= 0")
        rng("storm_semi_major_nm", 0.1, MAX_SIZE_NM)
        rng("storm_axis_ratio", 0.05, 1.0)
        rng("storm_speed_kt", 0.0, MAX_SPEED_KT)
        positive("storm_update_steps", integer=True)
        if self.storm_test not in STORM_TESTS:
            raise _err("storm_test", self.storm_test, f"allowed: {list(STORM_TESTS)}")
        positive("n_probes", integer=True)
        if self.n_probes < 4:
            raise _err("n_probes", self.n_probes, "expected at least 4 probes")
        positive("probe_range_nm")
        # observations divide storm sizes by the probe range (float32): keep it >= 1 NM
        at_most("probe_range_nm", MAX_SIZE_NM, "NM", lo=1.0)
        positive("mask_samples_per_bin", integer=True)
        if self.mask_margin_nm < 0:
            raise _err("mask_margin_nm", self.mask_margin_nm, "expected a number >= 0")
        at_most("mask_margin_nm", MAX_SIZE_NM, "NM")
        if not (0 <= self.desired_buffer_deg <= 180):
            raise _err("desired_buffer_deg", self.desired_buffer_deg, "expected 0..180 deg")
        if not (
            isinstance(self.sigma, (int, float)) and math.isfinite(self.sigma) and self.sigma >= 0
        ):
            raise _err("sigma", self.sigma, "expected a finite number >= 0")
        at_most("sigma", MAX_SIGMA, "")
        if not isinstance(self.entry_spread_steps, int) or self.entry_spread_steps < 0:
            raise _err("entry_spread_steps", self.entry_spread_steps, "expected an integer >= 0")
        tb = self.time_budget
        if tb is not None and (
            isinstance(tb, bool)
            or not isinstance(tb, (int, float))
            or not math.isfinite(tb)
            or tb < 1
        ):
            raise _err("time_budget", tb, "expected None or a finite factor >= 1")
        positive("exit_radius_nm")
        at_most("exit_radius_nm", MAX_SIZE_NM, "NM")
        rng("route_length_frac", 0.05, 1.4)
        for name in ("conflict_fraction", "storm_on_route_fraction"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0):
                raise _err(name, v, "expected a fraction in [0, 1]")
        for name in ("n_obs_storms", "n_obs_aircraft"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 0:
                raise _err(name, v, "expected an integer >= 0")
        rng("reward_weights", 0, 0, n=5)
        if max(abs(w) for w in self.reward_weights) > MAX_REWARD_WEIGHT:
            raise _err(
                "reward_weights",
                self.reward_weights,
                f"expected 5 weights of magnitude at most {MAX_REWARD_WEIGHT:g}",
            )
        positive("mask_boundary_nm")
        at_most("mask_boundary_nm", MAX_SIZE_NM, "NM")
        if (
            not isinstance(self.mask_fallback_levels, int)
            or not 0 <= self.mask_fallback_levels <= 6
        ):
            raise _err(
                "mask_fallback_levels", self.mask_fallback_levels, "expected an integer in [0, 6]"
            )
        for flag in ("mask_boundary", "mask_stop_at_exit"):
            if not isinstance(getattr(self, flag), bool):
                raise _err(flag, getattr(self, flag), "expected True or False")
        if not isinstance(self.terminate_on_violation, bool):
            raise _err(
                "terminate_on_violation", self.terminate_on_violation, "expected True or False"
            )
        if self.entry_spread_steps >= self.episode_steps:
            raise _err(
                "entry_spread_steps",
                self.entry_spread_steps,
                f"must be below the episode cap of {self.episode_steps} steps",
            )
        longest = self.route_length_frac[1] * max(self.size_nm)
        if tb is not None:
            need = tb * max(longest - self.exit_radius_nm, 0.0) / self.step_nm
            if need > self.episode_steps:
                raise _err(
                    "time_budget",
                    tb,
                    f"the longest route ({longest:.0f} NM) needs {need:.0f} steps at this "
                    f"budget, more than the episode cap of {self.episode_steps} steps; lower "
                    "time_budget or route_length_frac, or raise max_steps",
                )
        elif longest > self.step_nm * (self.episode_steps - self.entry_spread_steps):
            raise _err(
                "route_length_frac",
                self.route_length_frac,
                f"the longest route ({longest:.0f} NM) cannot be flown in the "
                f"{self.episode_steps - self.entry_spread_steps} steps left after the "
                "last entry; lower it, or raise max_steps",
            )

    # ------------------------------------------------------------------ derived values
    @property
    def step_nm(self) -> float:
        """Distance flown in one step (NM)."""
        return self.speed_kt * self.dt_s / 3600.0

    @property
    def episode_steps(self) -> int:
        """The episode cap in steps (``max_steps`` or its scaled default)."""
        if self.max_steps is not None:
            return int(self.max_steps)
        return int(math.ceil(150 * max(self.size_nm) / 200.0))

    @property
    def bin_width_deg(self) -> float:
        return 360.0 / self.n_probes

    def replace(self, **overrides: Any) -> AirspaceConfig:
        """A copy with some fields changed; unknown names raise.

        A field removed since (:data:`REMOVED_FIELDS`) is dropped when it holds the value
        that made it a no-op, so stored configs (policy files, result JSONs) still load; any
        other value raises ValueError naming the field.
        """
        overrides = _drop_removed(overrides)
        names = {f.name for f in dataclasses.fields(self) if not f.name.startswith("_")}
        bad = sorted(set(overrides) - names)
        if bad:
            raise ValueError(f"unknown AirspaceConfig field(s) {bad}; allowed: {sorted(names)}")
        return dataclasses.replace(self, **overrides)

    def to_dict(self) -> dict:
        return {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if not f.name.startswith("_")
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> AirspaceConfig:
        """The config of a stored dict (``to_dict``'s); see :meth:`replace` for removed
        fields."""
        return cls().replace(**dict(d))


#: Fields removed after measurements showed they gave nothing (docs/environment.md names them
#: and the measurements), with the value that made each a no-op (its old default). Stored
#: configs may still hold them, so that value still loads; any other is refused, naming the
#: commit that still has the field.
REMOVED_FIELDS: dict[str, Any] = {"obs_action_mask": False, "mask_storm_lookahead_nm": None}


def _drop_removed(d: Mapping[str, Any]) -> dict[str, Any]:
    """``d`` without the removed fields that hold their no-op value; another value raises."""
    out = dict(d)
    for name, noop in REMOVED_FIELDS.items():
        if name in out:
            v = out.pop(name)
            if v is not noop:  # both no-ops are singletons (False, None): 0 is not False
                raise ValueError(
                    f"AirspaceConfig.{name}={v!r}: the field was removed in version 0.2.0 (only "
                    f"its no-op value {noop!r} still loads); `git checkout ed36d61` to use it"
                )
    return out


#: The paper's reading of what it leaves unstated (docs/environment.md, "Scenario families"):
#: storms placed independently of the routes, routes of 0.3-0.5 of the larger side, and
#: entries early enough to leave each aircraft twice its straight flight time before the cap.
#: Its Table 2 (no timeouts) and Table 4 (99 % goal reach at a distance ratio of 1.33 +- 0.32
#: under a 150-step cap) rule out the harder stress reading below. Its storm violation is the
#: paper's own Eq. 4 (``storm_test="circle"``): the choice and its measured cost are in
#: docs/results/paper_family.md.
PAPER_FAMILY: dict[str, Any] = dict(
    storm_on_route_fraction=0.0, route_length_frac=(0.3, 0.5), time_budget=2.0, storm_test="circle"
)
#: The project's first reading (the ``paper-*`` / ``scale-*`` presets until 2026-12-15, so
#: every result published before then used it): a third of the storms aimed to sit on a
#: route, routes of 0.45-0.7 of the side, entries spread regardless of the route's length.
#: These stay the defaults of :class:`AirspaceConfig`, so that every config stored before the
#: change (policy files, checkpoints, result JSONs: dicts without the newer fields) keeps its
#: meaning; build the paper's benchmark with ``preset_config("paper-n8")``.
STRESS_FAMILY: dict[str, Any] = dict(
    storm_on_route_fraction=1 / 3,
    route_length_frac=(0.45, 0.7),
    time_budget=None,
    storm_test="ellipse",
)


#: The known scenario families by name: the values each gives the choices the paper leaves
#: unstated. A preset names one (:attr:`Preset.family`); :func:`config_family` tells them apart
#: in a stored config. A new reading is a new entry here.
SCENARIO_FAMILIES: dict[str, dict[str, Any]] = {"paper": PAPER_FAMILY, "stress": STRESS_FAMILY}


@dataclass(frozen=True)
class Preset:
    """A named scenario setting: the family it reads the paper in, and its own fields.

    The family is data, not read from the preset's name, so a preset registered at run time
    carries one like the shipped ones.

    Args:
        family: a key of :data:`SCENARIO_FAMILIES`.
        settings: AirspaceConfig fields over the defaults, beyond the family's own choices
            (which a preset may not change: that would be another family).

    Example:
        >>> p = Preset("paper", {"n_aircraft": 10})
        >>> p.family, p.fields["n_aircraft"], p.fields["storm_test"]
        ('paper', 10, 'circle')
    """

    family: str
    settings: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.family not in SCENARIO_FAMILIES:
            raise ValueError(
                f"Preset family {self.family!r} is unknown; allowed: {sorted(SCENARIO_FAMILIES)}"
            )
        settings = dict(self.settings)  # a copy: the caller's dict may change later
        names = {f.name for f in dataclasses.fields(AirspaceConfig) if not f.name.startswith("_")}
        bad = sorted(set(settings) - names)
        if bad:
            raise ValueError(f"Preset settings: unknown AirspaceConfig field(s) {bad}")
        clash = sorted(set(settings) & set(SCENARIO_FAMILIES[self.family]))
        if clash:
            raise ValueError(
                f"Preset settings {clash} are the {self.family} family's own choices; "
                "a preset may not change them"
            )
        object.__setattr__(self, "settings", settings)

    @property
    def fields(self) -> dict[str, Any]:
        """The AirspaceConfig fields the preset sets: its family's choices, then its own."""
        return {**SCENARIO_FAMILIES[self.family], **self.settings}

    def config(self, **overrides: Any) -> AirspaceConfig:
        """The preset's config, with optional field overrides."""
        return AirspaceConfig().replace(**{**self.fields, **overrides})


def _scale_preset(size: float, n: int, n_storms: int, family: str) -> Preset:
    return Preset(
        family,
        dict(
            size_nm=(size, size),
            n_aircraft=n,
            n_storms=n_storms,
            entry_spread_steps=int(40 * size / 200),
        ),
    )


#: Table 3 of the paper: box side (NM), aircraft, and our storm count (not stated).
_SCALES = ((200, 5, 3), (300, 12, 5), (400, 20, 6), (500, 30, 8), (600, 45, 9))

#: Named scenario settings: Table 2 (``paper-n*``) and Table 3 (``scale-*``) of the paper in
#: the paper's reading, and the same settings in the stress reading (``stress-*``). Add an
#: entry (a :class:`Preset`) to make a name known to every command.
PRESETS: dict[str, Preset] = {
    **{f"paper-n{n}": Preset("paper", dict(n_aircraft=n)) for n in (4, 6, 8)},
    **{f"scale-{s}": _scale_preset(s, n, k, "paper") for s, n, k in _SCALES},
    **{f"stress-n{n}": Preset("stress", dict(n_aircraft=n)) for n in (4, 6, 8)},
    **{f"stress-scale-{s}": _scale_preset(s, n, k, "stress") for s, n, k in _SCALES},
}


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """``FIELD=VALUE`` strings (a command line's ``--set``) as AirspaceConfig overrides.

    Each value is read by its field's type: ``true``/``false`` for flags, ``none``/``null``
    for optional fields, comma-separated numbers for tuple fields, else a number or a word.
    Names and types are checked here; ranges (which may depend on the other fields) when
    the caller builds its config.

    Example:
        >>> parse_overrides(["route_length_frac=0.3,0.5", "time_budget=2", "storm_test=circle"])
        {'route_length_frac': (0.3, 0.5), 'time_budget': 2.0, 'storm_test': 'circle'}
    """
    fields = {f.name: f for f in dataclasses.fields(AirspaceConfig)}
    out: dict[str, Any] = {}
    for item in items:
        key, eq, text = str(item).partition("=")
        key, text = key.strip(), text.strip()
        if not eq or not key:
            raise ValueError(f"--set {item!r} is invalid: expected FIELD=VALUE")
        if key not in fields:
            raise ValueError(
                f"--set {item!r}: unknown AirspaceConfig field {key!r}; allowed: {sorted(fields)}"
            )
        out[key] = _field_value(key, text, fields[key])
    return out


def _field_value(key: str, text: str, f: dataclasses.Field) -> Any:
    kind, low = str(f.type), text.lower()
    if "None" in kind and low in ("none", "null"):
        return None
    try:
        if kind.startswith("tuple"):
            parts = [p for p in text.strip("()[] ").split(",") if p.strip()]
            return tuple(float(p) for p in parts)
        if kind == "bool":
            if low not in ("true", "false"):
                raise ValueError
            return low == "true"
        if kind.startswith("int"):
            return int(text)
        if kind.startswith("float"):
            return float(text)
    except ValueError:
        want = {"bool": "true or false"}.get(kind, kind.replace("tuple", "a tuple"))
        raise ValueError(f"--set {key}={text!r} is invalid: expected {want}") from None
    return text


def config_family(config: AirspaceConfig | Mapping[str, Any]) -> str:
    """Which reading of the unstated scenario choices a config uses.

    The name of the first family of :data:`SCENARIO_FAMILIES` (``"paper"``, ``"stress"``)
    whose storm placement, route lengths, time budget and storm test it has, else
    ``"custom"``. Results store
    their config, so a result written when ``paper-n8`` still meant the stress reading is
    labelled by what it flew, not by its preset name.

    Example:
        >>> config_family(preset_config("paper-n8")), config_family(AirspaceConfig())
        ('paper', 'stress')
    """
    cfg = config if isinstance(config, AirspaceConfig) else AirspaceConfig.from_dict(config)
    for name, fam in SCENARIO_FAMILIES.items():
        if all(_same(getattr(cfg, k), v) for k, v in fam.items()):
            return name
    return "custom"


def _same(a: Any, b: Any) -> bool:
    if a is None or b is None or isinstance(b, str):
        return a == b
    if isinstance(b, tuple):
        return len(a) == len(b) and all(
            math.isclose(x, y, abs_tol=1e-9) for x, y in zip(a, b, strict=True)
        )
    return math.isclose(a, b, abs_tol=1e-9)


def preset_config(name: str, **overrides: Any) -> AirspaceConfig:
    """The config of a named preset, with optional field overrides.

    Args:
        name: a key of :data:`PRESETS`: ``paper-n4/n6/n8`` and ``scale-200..600`` (the
            paper's reading), ``stress-n4/n6/n8`` and ``stress-scale-200..600`` (the harder
            reading every result before 2026-12-15 used).
        **overrides: AirspaceConfig fields to change.

    Example:
        >>> preset_config("paper-n8").n_aircraft
        8
        >>> preset_config("stress-n8").storm_on_route_fraction > 0
        True
    """
    if not isinstance(name, str) or name not in PRESETS:
        raise ValueError(
            f"unknown preset {name!r}; allowed: {sorted(PRESETS)} "
            f"(families: {sorted(SCENARIO_FAMILIES)})"
        )
    return PRESETS[name].config(**overrides)
