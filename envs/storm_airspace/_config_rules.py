"""The checks of :class:`~storm_airspace.config.AirspaceConfig`: its bounds and a table of rules.

:func:`validate` runs three passes, in this order, and raises ValueError at the first value
that fails (one line, ``AirspaceConfig.FIELD=VALUE is invalid: ALLOWED``):

1. the scalar types, read off each field's default (:func:`_check_types`);
2. the field rules, :data:`FIELD_RULES`: one ``(field, rule)`` row per check, in order;
3. the checks that join fields: the entry spread and the routes against the episode cap
   (:func:`_check_episode_fits`).

A rule is a function of the field's value that returns what is allowed (the end of the
message) when the value breaks it, else None. Imports nothing of the package, so the config
module can import it.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Callable
from typing import Any

__all__ = [
    "MAX_SIZE_NM",
    "MAX_EPISODE_STEPS",
    "MAX_SPEED_KT",
    "MAX_DT_S",
    "MAX_REWARD_WEIGHT",
    "MAX_SIGMA",
    "STORM_TESTS",
    "FIELD_RULES",
    "validate",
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

#: A field rule: what is allowed (the end of the error message) when a value breaks it, or None.
Rule = Callable[[Any], str | None]


def _err(name: str, value: Any, allowed: str) -> ValueError:
    return ValueError(f"AirspaceConfig.{name}={value!r} is invalid: {allowed}")


# ---------------------------------------------------------------------------- rule makers
def _fails_if(is_bad: Callable[[Any], bool], allowed: str) -> Rule:
    """The rule that refuses a value where ``is_bad(value)``, saying ``allowed``."""

    def rule(v: Any) -> str | None:
        return allowed if is_bad(v) else None

    return rule


def _optional(rule: Rule) -> Rule:
    """``rule`` for a field that may also be None (None passes)."""

    def optional(v: Any) -> str | None:
        return None if v is None else rule(v)

    return optional


def _positive(integer: bool = False) -> Rule:
    """A finite number > 0 (an ``int``, not a bool, where ``integer``)."""

    def rule(v: Any) -> str | None:
        if integer and (not isinstance(v, int) or isinstance(v, bool)):
            return "expected a positive integer"
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v <= 0:
            return "expected a finite number > 0"
        return None

    return rule


def _at_most(hi: float, unit: str, lo: float | None = None) -> Rule:
    """At most ``hi`` (and at least ``lo`` if given): after the type checks, the bounds that
    keep the simulation finite."""

    def rule(v: Any) -> str | None:
        if v > hi or (lo is not None and v < lo):
            low = f"[{lo:g}, " if lo is not None else "at most "
            high = f"{hi:g}]" if lo is not None else f"{hi:g}"
            return f"expected {low}{high} {unit}".rstrip()
        return None

    return rule


def _range(lo: float, hi: float, n: int = 2) -> Rule:
    """``n`` finite numbers; for ``n == 2`` a ``(low, high)`` range within ``[lo, hi]``."""

    def rule(v: Any) -> str | None:
        if len(v) != n or not all(math.isfinite(x) for x in v):
            return f"expected {n} finite numbers"
        if n == 2 and not (lo <= v[0] <= v[1] <= hi):
            return f"expected (low, high) with {lo} <= low <= high <= {hi}"
        return None

    return rule


_COUNT = _fails_if(lambda v: not isinstance(v, int) or v < 0, "expected an integer >= 0")
_FRACTION = _fails_if(lambda v: not (0.0 <= v <= 1.0), "expected a fraction in [0, 1]")
_FLAG = _fails_if(lambda v: not isinstance(v, bool), "expected True or False")
_DISTANCE = _at_most(MAX_SIZE_NM, "NM")

# ---------------------------------------------------------------------------- the table
#: The field rules, in the order they are checked (the first broken one raises). The
#: tuple-valued fields hold tuples of floats here: ``AirspaceConfig.__post_init__`` converts
#: them first.
FIELD_RULES: tuple[tuple[str, Rule], ...] = (
    # width and height in any order: (low, high) ranges are the other tuple fields
    (
        "size_nm",
        _fails_if(
            lambda v: len(v) != 2 or not all(math.isfinite(x) for x in v),
            "expected 2 finite numbers (width, height)",
        ),
    ),
    (
        "size_nm",
        _fails_if(
            lambda v: min(v) < 20 or max(v) > MAX_SIZE_NM,
            f"both sides must be in [20, {MAX_SIZE_NM:g}] NM",
        ),
    ),
    ("n_aircraft", _positive(integer=True)),
    ("speed_kt", _positive()),
    ("speed_kt", _at_most(MAX_SPEED_KT, "kt")),
    ("dt_s", _positive()),
    ("dt_s", _at_most(MAX_DT_S, "s")),
    ("max_steps", _optional(_positive(integer=True))),
    (
        "max_steps",
        _optional(
            _fails_if(
                lambda v: v > MAX_EPISODE_STEPS,
                f"expected None or an integer in [1, {MAX_EPISODE_STEPS}]",
            )
        ),
    ),
    (
        "max_turn_deg",
        _fails_if(lambda v: not (0 < v <= 180), "expected 0 < max_turn_deg <= 180"),
    ),
    ("separation_nm", _positive()),
    ("separation_nm", _DISTANCE),
    (
        "storm_buffer_nm",
        _fails_if(lambda v: not (isinstance(v, (int, float)) and v >= 0), "expected a number >= 0"),
    ),
    ("storm_buffer_nm", _DISTANCE),
    (
        "n_storms",
        _fails_if(
            lambda v: not isinstance(v, int) or isinstance(v, bool) or v < 0,
            "expected an integer >= 0",
        ),
    ),
    ("storm_semi_major_nm", _range(0.1, MAX_SIZE_NM)),
    ("storm_axis_ratio", _range(0.05, 1.0)),
    ("storm_speed_kt", _range(0.0, MAX_SPEED_KT)),
    ("storm_update_steps", _positive(integer=True)),
    ("storm_test", _fails_if(lambda v: v not in STORM_TESTS, f"allowed: {list(STORM_TESTS)}")),
    ("n_probes", _positive(integer=True)),
    ("n_probes", _fails_if(lambda v: v < 4, "expected at least 4 probes")),
    ("probe_range_nm", _positive()),
    # observations divide storm sizes by the probe range (float32): keep it >= 1 NM
    ("probe_range_nm", _at_most(MAX_SIZE_NM, "NM", lo=1.0)),
    ("mask_samples_per_bin", _positive(integer=True)),
    ("mask_margin_nm", _fails_if(lambda v: v < 0, "expected a number >= 0")),
    ("mask_margin_nm", _DISTANCE),
    ("desired_buffer_deg", _fails_if(lambda v: not (0 <= v <= 180), "expected 0..180 deg")),
    (
        "sigma",
        _fails_if(
            lambda v: not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0),
            "expected a finite number >= 0",
        ),
    ),
    ("sigma", _at_most(MAX_SIGMA, "")),
    ("entry_spread_steps", _COUNT),
    (
        "time_budget",
        _optional(
            _fails_if(
                lambda v: (
                    isinstance(v, bool)
                    or not isinstance(v, (int, float))
                    or not math.isfinite(v)
                    or v < 1
                ),
                "expected None or a finite factor >= 1",
            )
        ),
    ),
    ("exit_radius_nm", _positive()),
    ("exit_radius_nm", _DISTANCE),
    ("route_length_frac", _range(0.05, 1.4)),
    ("conflict_fraction", _FRACTION),
    ("storm_on_route_fraction", _FRACTION),
    ("n_obs_storms", _COUNT),
    ("n_obs_aircraft", _COUNT),
    ("reward_weights", _range(0, 0, n=5)),
    (
        "reward_weights",
        _fails_if(
            lambda v: max(abs(w) for w in v) > MAX_REWARD_WEIGHT,
            f"expected 5 weights of magnitude at most {MAX_REWARD_WEIGHT:g}",
        ),
    ),
    ("mask_boundary_nm", _positive()),
    ("mask_boundary_nm", _DISTANCE),
    (
        "mask_fallback_levels",
        _fails_if(
            lambda v: not isinstance(v, int) or not 0 <= v <= 6, "expected an integer in [0, 6]"
        ),
    ),
    ("mask_boundary", _FLAG),
    ("mask_stop_at_exit", _FLAG),
    ("terminate_on_violation", _FLAG),
)


# ---------------------------------------------------------------------------- the passes
def validate(cfg: Any) -> None:
    """Raise ValueError at the first value of the config ``cfg`` that breaks a check: the
    scalar types, then :data:`FIELD_RULES` in order, then the checks that join fields."""
    _check_types(cfg)
    for name, rule in FIELD_RULES:
        v = getattr(cfg, name)
        allowed = rule(v)
        if allowed is not None:
            raise _err(name, v, allowed)
    _check_episode_fits(cfg)


def _check_types(cfg: Any) -> None:
    """The scalar fields, by the type of their default: a string, a bool or a NaN/inf where a
    number belongs must raise ValueError, not TypeError or pass silently."""
    for f in dataclasses.fields(cfg):
        v, d = getattr(cfg, f.name), f.default
        if isinstance(d, bool) or not isinstance(d, (int, float)):
            continue
        if v is None and "None" in str(f.type):  # optional: checked by its rules
            continue
        if isinstance(d, int) and (isinstance(v, bool) or not isinstance(v, numbers.Integral)):
            raise _err(f.name, v, "expected an integer")
        if isinstance(d, float) and (
            isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v)
        ):
            raise _err(f.name, v, "expected a finite number")


def _check_episode_fits(cfg: Any) -> None:
    """The last entry below the episode cap, and the longest route flyable before it: within
    ``time_budget`` times its straight flight time where set, else after the last entry."""
    if cfg.entry_spread_steps >= cfg.episode_steps:
        raise _err(
            "entry_spread_steps",
            cfg.entry_spread_steps,
            f"must be below the episode cap of {cfg.episode_steps} steps",
        )
    tb = cfg.time_budget
    longest = cfg.route_length_frac[1] * max(cfg.size_nm)
    if tb is not None:
        need = tb * max(longest - cfg.exit_radius_nm, 0.0) / cfg.step_nm
        if need > cfg.episode_steps:
            raise _err(
                "time_budget",
                tb,
                f"the longest route ({longest:.0f} NM) needs {need:.0f} steps at this "
                f"budget, more than the episode cap of {cfg.episode_steps} steps; lower "
                "time_budget or route_length_frac, or raise max_steps",
            )
    elif longest > cfg.step_nm * (cfg.episode_steps - cfg.entry_spread_steps):
        raise _err(
            "route_length_frac",
            cfg.route_length_frac,
            f"the longest route ({longest:.0f} NM) cannot be flown in the "
            f"{cfg.episode_steps - cfg.entry_spread_steps} steps left after the "
            "last entry; lower it, or raise max_steps",
        )
