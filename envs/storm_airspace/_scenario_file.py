"""The :class:`Scenario` dataclass and its file format: reading, checking, writing.

The format, its keys and its bounds are described in :mod:`storm_airspace.scenario` (which
re-exports everything public here) and in docs/environment.md. Random scenarios are drawn by
:func:`storm_airspace.scenario.generate_scenario`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._limits import echo, json_loads_limited, read_text_limited, yaml_safe_load_limited
from .config import MAX_EPISODE_STEPS, MAX_SIZE_NM, MAX_SPEED_KT, AirspaceConfig

__all__ = ["Scenario", "as_scenario", "load_scenario", "MAX_STORM_OFFSET_NM", "MIN_AXIS_NM"]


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
        size = _size(d["size_nm"])
        entry, exit_, steps = _aircraft(d["aircraft"], size)
        sc, sv, sa, sb, sang = _storms(d.get("storms", []) or [])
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


# ---------------------------------------------------------------------------- the file's entries
def _size(x: Any) -> np.ndarray:
    """The box of the file's ``size_nm``: two sides in (0, MAX_SIZE_NM] NM."""
    size = _vec(x, "size_nm")
    if np.any(size <= 0) or np.any(size > MAX_SIZE_NM):
        raise ValueError(f"scenario size_nm={echo(x)}: expected sides in (0, {MAX_SIZE_NM:g}] NM")
    return size


def _aircraft(ac: Any, size: np.ndarray) -> tuple[list, list, list]:
    """(entries, exits, entry steps) of the file's ``aircraft`` list, checked in order."""
    if not isinstance(ac, list) or len(ac) == 0:
        raise ValueError("scenario aircraft: expected a non-empty list")
    entry, exit_, steps = [], [], []
    for i, a in enumerate(ac):
        e, x, st = _one_aircraft(a, f"aircraft[{i}]", size)
        entry.append(e)
        exit_.append(x)
        steps.append(st)
    return entry, exit_, steps


def _one_aircraft(a: Any, where: str, size: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """(entry, exit, entry step) of one aircraft entry: both points inside the box and
    apart, the step an integer below :data:`MAX_EPISODE_STEPS`."""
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
    return e, x, st


def _storms(storms: Any) -> tuple[list, list, list, list, list]:
    """(centres, velocities, semi-major axes, semi-minor axes, angles) of the file's
    ``storms`` list, checked in order."""
    if not isinstance(storms, list):
        raise ValueError("scenario storms: expected a list")
    sc, sv, sa, sb, sang = [], [], [], [], []
    for k, s in enumerate(storms):
        c, v, a_, b_, ang = _one_storm(s, f"storms[{k}]")
        sc.append(c)
        sv.append(v)
        sa.append(a_)
        sb.append(b_)
        sang.append(ang)
    return sc, sv, sa, sb, sang


def _one_storm(s: Any, where: str) -> tuple[np.ndarray, np.ndarray, float, float, float]:
    """(centre, velocity, semi-major, semi-minor, angle) of one storm entry, in bounds."""
    if not isinstance(s, Mapping):
        raise ValueError(f"scenario {where}: expected a mapping, got {echo(s)}")
    _check_keys(s, _STORM_KEYS, where)
    missing = {"center", "semi_major_nm", "semi_minor_nm"} - set(s)
    if missing:
        raise ValueError(f"scenario {where}: missing {sorted(missing)}")
    c = _vec(s["center"], f"{where}.center", bound=MAX_STORM_OFFSET_NM, unit="NM")
    v = _vec(
        s.get("velocity_kt", [0.0, 0.0]),
        f"{where}.velocity_kt",
        bound=MAX_SPEED_KT,
        unit="kt",
    )
    # semi-axes from 1/1000 NM: the storm distance divides by them
    a_ = _num(s["semi_major_nm"], f"{where}.semi_major_nm", MIN_AXIS_NM, MAX_SIZE_NM, "NM")
    b_ = _num(s["semi_minor_nm"], f"{where}.semi_minor_nm", MIN_AXIS_NM, MAX_SIZE_NM, "NM")
    if b_ > a_:
        raise ValueError(f"scenario {where}: semi_minor_nm={b_} exceeds semi_major_nm={a_}")
    ang = _num(s.get("angle_deg", 0.0), f"{where}.angle_deg", -360.0, 360.0, "deg")
    return c, v, a_, b_, ang


def _yaml_dump(d: dict) -> str:
    import yaml

    return yaml.safe_dump(d, sort_keys=False)


def load_scenario(path: str | Path) -> Scenario:
    """Read a YAML or JSON scenario file (the format: :mod:`storm_airspace.scenario`).

    Raises:
        FileNotFoundError: there is no file at ``path`` (the message names it).
        ValueError: (one line, naming the file) the file is not ``.yaml``, ``.yml`` or
            ``.json``, is larger than 16 MiB, cannot be read as UTF-8 text, cannot be parsed
            (or nests, aliases or holds more than the limits of :mod:`storm_airspace.scenario`),
            or is not a valid scenario.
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
