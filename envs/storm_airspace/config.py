"""Configuration of the storm airspace: one validated dataclass, units in every name.

Conventions used everywhere in the simulator:

* Positions in nautical miles (NM), x east, y north, origin at the south-west corner.
* Headings in degrees, compass convention: 0 = north, 90 = east, clockwise.
* Speeds in knots (kt); one step lasts ``dt_s`` seconds.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

# the bounds and the checks of the fields live in ._config_rules; the bounds are imported
# from here too, as before the split
from ._config_rules import (
    MAX_DT_S,  # noqa: F401
    MAX_EPISODE_STEPS,
    MAX_REWARD_WEIGHT,  # noqa: F401
    MAX_SIGMA,  # noqa: F401
    MAX_SIZE_NM,
    MAX_SPEED_KT,
    STORM_TESTS,
    _err,
    validate,
)
from .outcomes import OUTCOMES

__all__ = [
    "AirspaceConfig",
    "PRESETS",
    "Preset",
    "SCENARIO_FAMILIES",
    "preset_config",
    "make_config",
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
        """Raise ValueError at the first field out of its bounds (the table of
        :mod:`._config_rules`: the types, each field's rules, then the episode cap)."""
        validate(self)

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


def make_config(
    config: AirspaceConfig | Mapping[str, Any] | None = None,
    *,
    preset: str | None = None,
    **overrides: Any,
) -> AirspaceConfig:
    """One AirspaceConfig from a config object or a dict of its fields, a preset name and
    field overrides: ``config`` when it is an AirspaceConfig, else the preset (or the
    defaults) with the dict's fields; then ``overrides``.

    Example:
        >>> make_config({"sigma": 0.1}, preset="paper-n4", n_aircraft=3).n_aircraft
        3
    """
    base = preset_config(preset) if preset is not None else AirspaceConfig()
    if isinstance(config, AirspaceConfig):
        base = config
    elif config is not None:
        base = base.replace(**dict(config))
    return base.replace(**overrides) if overrides else base
