"""BlueSky scenario files (``.scn``): export our scenarios, import BlueSky's. No BlueSky needed.

`BlueSky <https://github.com/TUDelft-CNS-ATM/bluesky>`_ (TU Delft's open ATM simulator, PyPI
``bluesky-simulator``) reads scenario files of timed stack commands, one per line,
``HH:MM:SS.hh>COMMAND args``. Both directions here are pure text transforms: nothing imports
BlueSky, and the numbers it would compute (CAS from TAS, bank angle for a turn rate, bearings)
are ported from its source. docs/bluesky.md is the user guide.

**Commands used**, with the argument order checked in BlueSky's source (commit ``22fdf9e``,
``TUDelft-CNS-ATM/bluesky``): ``bluesky/stack/basecmds.py`` (``CRE acid,type,lat,lon,hdg,alt,
spd``; ``BANK acid,bankangle``; ``DT dt``; ``POLY name,lat,lon,...``; ``CIRCLE name,lat,lon,
radius`` with the radius in NM, ``bluesky/tools/shapes.py``; ``DEL shape``),
``bluesky/traffic/route.py`` (``ADDWPT acid,(wpname/lat,lon),[alt,spd,...]``),
``bluesky/traffic/traffic.py`` (``DEST acid,latlon/airport``; turn rate ``g0 tan(bank) / TAS``),
``bluesky/traffic/asas/detection.py`` (``ZONER radius_nm``, ``DTLOOK time_s``, ``ASAS
ON/OFF/method``), ``bluesky/traffic/asas/resolution.py`` (``RSZONER radius_nm``, ``RESO
OFF/method``), ``bluesky/stack/simstack.py`` (``readscn``: the ``H:M:S>`` time stamp, ``#``
comments) and ``bluesky/tools/aero.py`` (ISA ``vatmos``, ``vtas2cas``, ``vcas2tas``).

**The mapping** (:class:`LatLonMapping`): equirectangular, with the box's centre at the
reference point (default 52.0 N, 4.0 E)::

    lat = ref_lat + (y - H/2) / K
    lon = ref_lon + (x - W/2) / (K cos(ref_lat))
    K   = R pi / 180 / 1852   (NM per degree of latitude)

with ``R = 6371 km``, BlueSky's ``aero.Rearth``: the radius of its position update
(``Traffic.update_pos``) and of its conflict detector (``geo.kwikqdrdist_matrix``), so
aircraft move and conflicts are measured in BlueSky as in our box at the reference point.
(Format 1 files used the WGS-84 radius ``rwgs84(ref_lat)`` of BlueSky's ``geo.qdrdist``:
BlueSky's aircraft then flew 0.11 % too far per step in our box at the equator; the import
still reads them with that radius.) Away from the reference point, BlueSky's east-west
distances are ours times ``cos(lat) / cos(ref_lat)``: 0.962 at the top of a 200 NM box at
52 N, 1.037 at its bottom, and the initial bearing to the exit differs from our flat heading
by up to 1.6 deg (100 paper-n8 scenarios). ``ref_lat=0`` makes the mapping nearly isometric
(0.04 %, 0.02 deg).

**Export** (:func:`scenario_to_scn`): settings at 00:00:00 (``DT`` = our step length,
``ZONER`` our separation, ``RSZONER``, ``DTLOOK``, ``ASAS OFF`` and ``RESO OFF`` by default,
for straight flight), then per aircraft at ``entry_step * dt_s``: ``CRE`` at its entry heading
for its exit (the initial great-circle bearing BlueSky computes between the two mapped
points), FL200, the CAS whose ISA TAS at FL200 is our speed (299.9 kt for 400 kt), ``BANK`` for
our largest turn per step (42.476 deg: 30 deg per 12 s at 400 kt TAS)
*before* ``ADDWPT`` at its exit. Storms are areas: a ``POLY`` of ``POLY_VERTICES`` points
around the ellipse (circumscribed: it contains the storm; a ``CIRCLE`` when the axes are
equal), deleted and re-created at every storm update (every ``storm_update_steps``), where our
storm jumps. This is an approximation: BlueSky's areas are static and nothing in BlueSky
avoids them; they are for display and area checks.

**Import** (:func:`scn_to_scenario`): ``CRE`` gives the entry and entry step, the one
``ADDWPT`` or ``DEST`` (``lat,lon``) of each aircraft its exit, through the same mapping;
every other command is ignored (storms are not imported). Whatever cannot be mapped raises
:class:`BlueSkyImportError`, one line naming the file and line.

**Truncation.** The export's header gives ``n_aircraft`` and its last line is
``# storm_airspace end: N commands``; the import of a file whose header has ``n_aircraft``
requires that line and both counts, so an export cut short or lines lost or added are an
error, not a scenario with fewer aircraft (files without ``n_aircraft``, written before it or
by BlueSky, are read as they are).

**Limits** (:mod:`._limits`): files of at most 16 MiB of UTF-8 text, lines (continuations
joined) of at most 100 000 characters, values echoed in messages cut to 80 characters.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._limits import MAX_LINE_CHARS, echo, json_loads_limited, read_text_limited
from .config import MAX_DT_S, MAX_EPISODE_STEPS, MAX_SIZE_NM, AirspaceConfig, preset_config
from .scenario import Scenario, generate_scenario

__all__ = [
    "REF_LAT",
    "REF_LON",
    "EARTH_RADIUS_M",
    "FLIGHT_LEVEL",
    "POLY_VERTICES",
    "BlueSkyImportError",
    "LatLonMapping",
    "tas_to_cas_kt",
    "cas_to_tas_kt",
    "bank_for_turn_deg",
    "preset_scenarios",
    "scenario_to_scn",
    "write_scn",
    "scn_to_scenario",
    "read_scn",
]

#: default reference point (the box centre): 52.0 N, 4.0 E (BlueSky's default position)
REF_LAT, REF_LON = 52.0, 4.0
#: altitude of every exported aircraft (a flight level: hundreds of ft)
FLIGHT_LEVEL = 200
#: vertices of a storm's polygon
POLY_VERTICES = 24
#: the comment line that carries the mapping and settings (read back by the import)
HEADER_TAG = "# storm_airspace:"
#: the last line of an exported file, ``# storm_airspace end: N commands``: required (with
#: the count) where the header gives ``n_aircraft``, so a truncated export is refused
END_TAG = "# storm_airspace end:"
#: header format written by the export: 2 maps with :data:`EARTH_RADIUS_M` (1: ``rwgs84``)
FORMAT = 2
#: BlueSky's earth radius (m, ``aero.Rearth``): its position update and conflict detector
EARTH_RADIUS_M = 6371000.0

# BlueSky's constants (bluesky/tools/aero.py)
_KT = 0.514444  # m/s of 1 kt
_FT = 0.3048
_NM = 1852.0
_G0 = 9.80665
_R_AIR = 287.05287
_P0 = 101325.0
_RHO0 = 1.225
_TSTRAT = 216.65


class BlueSkyImportError(ValueError):
    """A BlueSky scenario line that cannot be mapped (one line: file, line number, why)."""


# ----------------------------------------------------------------------------- atmosphere
def _vatmos(h_m: float) -> tuple[float, float]:
    """(pressure Pa, density kg/m3) at altitude ``h_m``: BlueSky's ``aero.vatmos``."""
    t = max(288.15 - 0.0065 * h_m, _TSTRAT)
    rho = (
        1.225 * (t / 288.15) ** 4.256848030018761 * math.exp(-max(0.0, h_m - 11000.0) / 6341.552161)
    )
    return rho * _R_AIR * t, rho


def tas_to_cas_kt(tas_kt: float, alt_ft: float) -> float:
    """Calibrated airspeed (kt) of a true airspeed at an altitude, ISA (``aero.vtas2cas``).

    Example:
        >>> round(tas_to_cas_kt(400.0, 20000.0), 1)
        299.9
    """
    p, rho = _vatmos(alt_ft * _FT)
    tas = tas_kt * _KT
    qdyn = p * ((1.0 + rho * tas * tas / (7.0 * p)) ** 3.5 - 1.0)
    return math.sqrt(7.0 * _P0 / _RHO0 * ((qdyn / _P0 + 1.0) ** (2.0 / 7.0) - 1.0)) / _KT


def cas_to_tas_kt(cas_kt: float, alt_ft: float) -> float:
    """True airspeed (kt) of a calibrated airspeed at an altitude, ISA (``aero.vcas2tas``).

    Example:
        >>> round(cas_to_tas_kt(tas_to_cas_kt(400.0, 20000.0), 20000.0), 6)
        400.0
    """
    p, rho = _vatmos(alt_ft * _FT)
    cas = cas_kt * _KT
    qdyn = _P0 * ((1.0 + _RHO0 * cas * cas / (7.0 * _P0)) ** 3.5 - 1.0)
    return math.sqrt(7.0 * p / rho * ((1.0 + qdyn / p) ** (2.0 / 7.0) - 1.0)) / _KT


def bank_for_turn_deg(turn_deg: float, dt_s: float, tas_kt: float) -> float:
    """The bank angle (deg) whose BlueSky turn rate ``g0 tan(bank) / TAS`` turns ``turn_deg``
    in ``dt_s`` at ``tas_kt``.

    Example:
        >>> round(bank_for_turn_deg(30.0, 12.0, 400.0), 3)
        42.476
    """
    omega = math.radians(turn_deg) / dt_s
    return math.degrees(math.atan(omega * tas_kt * _KT / _G0))


# ----------------------------------------------------------------------------- mapping
def _rwgs84(lat_deg: float) -> float:
    """The earth radius (m) at a latitude: BlueSky's ``geo.rwgs84``."""
    lat = math.radians(lat_deg)
    a, b = 6378137.0, 6356752.314245
    an, bn = a * a * math.cos(lat), b * b * math.sin(lat)
    ad, bd = a * math.cos(lat), b * math.sin(lat)
    return math.sqrt((an * an + bn * bn) / (ad * ad + bd * bd))


def _bearing_deg(lat1, lon1, lat2, lon2) -> np.ndarray:
    """Initial great-circle bearing (deg, [0, 360)): the ``qdr`` of BlueSky's ``geo.qdrdist``."""
    la1, lo1, la2, lo2 = (np.radians(np.asarray(v, np.float64)) for v in (lat1, lon1, lat2, lon2))
    qdr = np.degrees(
        np.arctan2(
            np.sin(lo2 - lo1) * np.cos(la2),
            np.cos(la1) * np.sin(la2) - np.sin(la1) * np.cos(la2) * np.cos(lo2 - lo1),
        )
    )
    return qdr % 360.0


@dataclass(frozen=True)
class LatLonMapping:
    """Flat NM (x east, y north, origin the box's south-west corner) <-> lat/lon (deg).

    The box centre sits at (``ref_lat``, ``ref_lon``); see the module docstring for the
    formulas. ``earth_radius_m`` is BlueSky's radius (:data:`EARTH_RADIUS_M`); None is the
    format-1 radius, ``rwgs84(ref_lat)``.

    Example:
        >>> m = LatLonMapping((200.0, 200.0))
        >>> lat, lon = m.to_latlon([[100.0, 100.0]])
        >>> float(lat[0]), float(lon[0])
        (52.0, 4.0)
        >>> [round(float(v), 9) for v in m.to_xy(*m.to_latlon([[0.0, 200.0]]))[0]]
        [0.0, 200.0]
        >>> round(m.nm_per_deg_lat, 3)
        60.04
    """

    size_nm: tuple[float, float]
    ref_lat: float = REF_LAT
    ref_lon: float = REF_LON
    earth_radius_m: float | None = EARTH_RADIUS_M

    def __post_init__(self) -> None:
        r = self.earth_radius_m
        if r is not None and (
            isinstance(r, bool) or not isinstance(r, (int, float)) or not 6.3e6 <= r <= 6.4e6
        ):
            raise ValueError(
                f"earth_radius_m={echo(r)} is invalid: expected an earth radius in [6.3e6, 6.4e6] m "
                "or None"
            )
        for name in ("ref_lat", "ref_lon"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{name}={echo(v)} is invalid: expected a finite number")
        if not -80.0 <= self.ref_lat <= 80.0:
            raise ValueError(
                f"ref_lat={self.ref_lat!r} is invalid: expected a latitude in [-80, 80]"
            )
        if not -180.0 <= self.ref_lon <= 180.0:
            raise ValueError(
                f"ref_lon={self.ref_lon!r} is invalid: expected a longitude in [-180, 180]"
            )
        try:
            w, h = (float(v) for v in self.size_nm)
        except (TypeError, ValueError, OverflowError):
            w = h = math.nan
        if not (w > 0 and h > 0 and math.isfinite(w) and math.isfinite(h)):
            raise ValueError(f"size_nm={echo(self.size_nm)} is invalid: expected two sides > 0 NM")
        object.__setattr__(self, "size_nm", (w, h))

    @property
    def radius_m(self) -> float:
        """The earth radius of the mapping (m)."""
        r = self.earth_radius_m
        return _rwgs84(self.ref_lat) if r is None else float(r)

    @property
    def nm_per_deg_lat(self) -> float:
        return self.radius_m * math.pi / 180.0 / _NM

    @property
    def nm_per_deg_lon(self) -> float:
        return self.nm_per_deg_lat * math.cos(math.radians(self.ref_lat))

    def to_latlon(self, xy: Any) -> tuple[np.ndarray, np.ndarray]:
        """(lat, lon) arrays of [..., 2] points in NM."""
        p = np.asarray(xy, np.float64)
        w, h = self.size_nm
        lat = self.ref_lat + (p[..., 1] - h / 2) / self.nm_per_deg_lat
        lon = self.ref_lon + (p[..., 0] - w / 2) / self.nm_per_deg_lon
        return lat, lon

    def to_xy(self, lat: Any, lon: Any) -> np.ndarray:
        """[..., 2] points in NM of lat/lon arrays (the inverse of :meth:`to_latlon`)."""
        w, h = self.size_nm
        x = w / 2 + (np.asarray(lon, np.float64) - self.ref_lon) * self.nm_per_deg_lon
        y = h / 2 + (np.asarray(lat, np.float64) - self.ref_lat) * self.nm_per_deg_lat
        return np.stack([x, y], -1)

    def to_dict(self) -> dict:
        return {
            "projection": "equirectangular, box centre at the reference point",
            "size_nm": list(self.size_nm),
            "ref_lat": self.ref_lat,
            "ref_lon": self.ref_lon,
            "earth_radius_m": self.radius_m,
            "nm_per_deg_lat": self.nm_per_deg_lat,
            "nm_per_deg_lon": self.nm_per_deg_lon,
        }


# ----------------------------------------------------------------------------- export
def preset_scenarios(
    preset: str, seed: int, runs: int, **overrides: Any
) -> tuple[AirspaceConfig, list[Scenario]]:
    """The config and the ``runs`` scenarios of ``(preset, seed)``: the ones
    ``AirspaceSim(cfg, num_envs=runs, seed=seed)`` draws on its first reset, and so the ones
    ``torchrl-maf evaluate --presets PRESET --seed SEED --runs RUNS`` flies (its scenarios come
    from one stream ``default_rng(seed)``, run after run, whatever the chunking).

    Example:
        >>> cfg, scs = preset_scenarios("paper-n4", seed=0, runs=2)
        >>> len(scs), scs[0].n_aircraft
        (2, 4)
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed={seed!r} is invalid: expected an integer >= 0")
    if isinstance(runs, bool) or not isinstance(runs, (int, np.integer)) or runs < 1:
        raise ValueError(f"runs={runs!r} is invalid: expected an integer >= 1")
    cfg = preset_config(preset, **overrides)
    rng = np.random.default_rng(int(seed))
    return cfg, [generate_scenario(cfg, rng) for _ in range(int(runs))]


def _stamp(t_s: float) -> str:
    cs = int(round(t_s * 100))
    h, rest = divmod(cs, 360000)
    m, rest = divmod(rest, 6000)
    return f"{h:02d}:{m:02d}:{rest // 100:02d}.{rest % 100:02d}>"


def _ll(lat: float, lon: float) -> str:
    return f"{lat:.8f},{lon:.8f}"


def _storm_outline(c: np.ndarray, a: float, b: float, ang_deg: float, n: int) -> np.ndarray:
    """[n, 2] vertices of a polygon circumscribed about the ellipse (NM): the affine image of a
    regular n-gon circumscribed about the unit circle, so it contains the ellipse."""
    th = math.radians(ang_deg)
    u = np.array([math.sin(th), math.cos(th)])  # major axis (compass bearing ang_deg)
    v = np.array([math.cos(th), -math.sin(th)])
    phi = 2 * np.pi * np.arange(n) / n
    k = 1.0 / math.cos(math.pi / n)
    return c + k * (a * np.cos(phi)[:, None] * u + b * np.sin(phi)[:, None] * v)


def scenario_to_scn(
    scenario: Scenario,
    config: AirspaceConfig | None = None,
    *,
    ref_lat: float = REF_LAT,
    ref_lon: float = REF_LON,
    actype: str = "B744",
    lookahead_s: float = 300.0,
    resolution_factor: float = 1.05,
    asas: str = "OFF",
    reso: str = "OFF",
    storms: bool = True,
    meta: dict | None = None,
) -> str:
    """The BlueSky ``.scn`` text of one scenario (see the module docstring).

    Args:
        scenario: the scenario.
        config: its family's config (speed, step, separation, turn, storm updates); None for
            the default config. Its size and counts are taken from the scenario.
        ref_lat, ref_lon: where the box centre goes (deg).
        actype: BlueSky aircraft type of every aircraft.
        lookahead_s: ``DTLOOK`` (s); our MVP's default, 300 s, is BlueSky's too.
        resolution_factor: ``RSZONER`` = this times the separation (BlueSky's ``resofach``).
        asas, reso: ``ASAS`` (detection) and ``RESO`` (resolution) methods; OFF flies straight.
        storms: write the storm areas.
        meta: extra keys for the header comment (preset, seed, run).

    Example:
        >>> s = Scenario.from_dict({"size_nm": [100, 100],
        ...     "aircraft": [{"entry": [0, 50], "exit": [100, 50], "entry_step": 2}]})
        >>> [line.split(">")[1].split()[0] for line in scenario_to_scn(s).splitlines()
        ...  if not line.startswith("#")][-3:]
        ['CRE', 'BANK', 'ADDWPT']
    """
    cfg = scenario.config(config)
    mapping = LatLonMapping(scenario.size_nm, ref_lat, ref_lon)
    dt = float(cfg.dt_s)
    alt_ft = FLIGHT_LEVEL * 100.0
    cas = tas_to_cas_kt(cfg.speed_kt, alt_ft)
    bank = bank_for_turn_deg(cfg.max_turn_deg, dt, cfg.speed_kt)
    header = {
        "format": FORMAT,
        "size_nm": list(mapping.size_nm),
        "ref_lat": mapping.ref_lat,
        "ref_lon": mapping.ref_lon,
        "earth_radius_m": mapping.radius_m,
        "dt_s": dt,
        "speed_kt": float(cfg.speed_kt),
        **(meta or {}),
        # with the end line below: the import refuses a file cut short
        "n_aircraft": scenario.n_aircraft,
    }
    lines = [
        "# BlueSky scenario written by storm_airspace.bluesky (torchrl-maf export-bluesky)",
        f"# mapping: equirectangular, box centre at {ref_lat:g} N {ref_lon:g} E, "
        f"{mapping.nm_per_deg_lat:.6f} NM per deg lat, {mapping.nm_per_deg_lon:.6f} per deg lon",
        f"# speed: TAS {cfg.speed_kt:g} kt at FL{FLIGHT_LEVEL} is CAS {cas:.2f} kt (ISA); "
        f"BANK {bank:.3f} turns {cfg.max_turn_deg:g} deg per {dt:g} s step",
        f"{HEADER_TAG} {json.dumps(header, sort_keys=True)}",
    ]
    events: list[tuple[float, int, str]] = []  # (time, order, command)
    t0 = 0.0
    for cmd in (
        f"DT {dt:g}",
        f"ZONER {cfg.separation_nm:g}",
        f"RSZONER {resolution_factor * cfg.separation_nm:g}",
        f"DTLOOK {lookahead_s:g}",
        f"ASAS {asas}",
        f"RESO {reso}",
    ):
        events.append((t0, len(events), cmd))
    if storms and scenario.n_storms:
        u = int(cfg.storm_update_steps)
        v_step = scenario.storm_velocity_kt * dt / 3600.0
        for t_upd in range(0, int(cfg.episode_steps), u):
            for k in range(scenario.n_storms):
                name = f"STORM{k}"
                c = scenario.storm_center[k] + v_step[k] * t_upd
                a, b = scenario.storm_semi_major_nm[k], scenario.storm_semi_minor_nm[k]
                t = t_upd * dt
                if t_upd:
                    events.append((t, len(events), f"DEL {name}"))
                if abs(a - b) <= 1e-9 * a:
                    lat, lon = mapping.to_latlon(c)
                    _check_lat(lat, name)
                    shape = f"CIRCLE {name},{_ll(float(lat), float(lon))},{a:.6f}"
                else:
                    pts = _storm_outline(c, a, b, float(scenario.storm_angle_deg[k]), POLY_VERTICES)
                    lat, lon = mapping.to_latlon(pts)
                    _check_lat(lat, name)
                    shape = f"POLY {name}," + ",".join(
                        _ll(la, lo) for la, lo in zip(lat, lon, strict=True)
                    )
                events.append((t, len(events), shape))
    lat_e, lon_e = mapping.to_latlon(scenario.entry)
    lat_x, lon_x = mapping.to_latlon(scenario.exit)
    hdg = _bearing_deg(lat_e, lon_e, lat_x, lon_x)
    for i in range(scenario.n_aircraft):
        acid = f"AC{i:03d}"
        t = int(scenario.entry_step[i]) * dt
        for cmd in (
            f"CRE {acid},{actype},{_ll(lat_e[i], lon_e[i])},{hdg[i]:.4f},FL{FLIGHT_LEVEL},"
            f"{cas:.2f}",
            f"BANK {acid},{bank:.3f}",
            f"ADDWPT {acid},{_ll(lat_x[i], lon_x[i])}",
        ):
            events.append((t, len(events), cmd))
    events.sort(key=lambda e: (e[0], e[1]))
    lines += [f"{_stamp(t)}{cmd}" for t, _, cmd in events]
    lines.append(f"{END_TAG} {len(events)} commands")
    return "\n".join(lines) + "\n"


def _check_lat(lat, name: str) -> None:
    if np.any(np.abs(lat) > 89.0):
        raise ValueError(
            f"{name} maps beyond latitude 89 deg (storm centre too far from the box): "
            "choose a reference latitude nearer the equator"
        )


def write_scn(
    scenario: Scenario, path: str | Path, config: AirspaceConfig | None = None, **kw
) -> Path:
    """Write :func:`scenario_to_scn` to ``path`` (a ``.scn`` file); returns the path."""
    path = Path(path)
    path.write_text(scenario_to_scn(scenario, config, **kw))
    return path


# ----------------------------------------------------------------------------- import
_TOKEN = re.compile(r"[,\s]+")


def _float(text: str) -> float | None:
    try:
        v = float(text)
    except ValueError:
        return None
    return v if math.isfinite(v) else None


def _parse_time(stamp: str) -> float | None:
    """Seconds of ``H:M:S[.ss]`` (BlueSky's ``readscn``), None if it is not one (or is too
    large for a float: a 400-digit hour)."""
    parts = stamp.strip().split(":")
    if len(parts) != 3:
        return None
    try:
        h, m, s = int(parts[0]), int(parts[1]), float(parts[2])
        t = h * 3600.0 + m * 60.0 + s
    except (ValueError, OverflowError):
        return None
    if h < 0 or m < 0 or s < 0 or not math.isfinite(t):
        return None
    return t


def _name(path: Path) -> str:
    """The file in a message: its path, or the path's repr where it holds a line break."""
    text = str(path)
    return text if text.isprintable() else repr(text)


def _w(word: str) -> str:
    """A word of the file in a message: as it is, or its bounded repr if long or unprintable."""
    return word if len(word) <= 40 and word.isprintable() else echo(word)


@dataclass
class _ScnFile:
    """A ``.scn`` file read once: its commands, its header and its end line."""

    name: str
    #: (line number, time s, COMMAND, args) of each timed line
    cmds: list[tuple[int, float, str, list[str]]]
    #: the header's settings ({} without a header) and its line (0 without)
    head: dict
    head_line: int
    #: (line number, text) of the last non-empty line where it is an end line, else None
    end: tuple[int, str] | None
    #: the number of the last non-empty line (0 in an empty file)
    last: int


def _read(path: str | Path) -> _ScnFile:
    """Read and split a ``.scn`` file within the limits (see :func:`read_scn`)."""
    path = Path(path)
    name = _name(path)
    try:
        text = read_text_limited(path, what="BlueSky scenario")
    except FileNotFoundError:
        raise
    except ValueError as err:  # too big, not a file, not UTF-8: one line naming it already
        raise BlueSkyImportError(str(err)) from None
    out: list[tuple[int, float, str, list[str]]] = []
    head: dict = {}
    head_line = last = start = size = 0
    end: tuple[int, str] | None = None
    parts: list[str] = []  # a line continued with '\\', joined once it ends (not quadratic)
    for no, raw in enumerate(text.splitlines(), 1):
        if len(raw) > MAX_LINE_CHARS:
            raise BlueSkyImportError(
                f"{name}:{no}: the line is {len(raw)} characters long; the limit is "
                f"{MAX_LINE_CHARS}"
            )
        line = raw.strip()
        if not line:
            continue
        last, end = no, None
        if line.startswith("#"):
            if not head_line and raw.startswith(HEADER_TAG):
                head, head_line = _parse_header(name, no, raw), no
            elif raw.startswith(END_TAG):
                end = (no, raw)
            continue
        if not parts:
            start, size = no, 0
        size += len(line) + 1
        if size > MAX_LINE_CHARS:
            raise BlueSkyImportError(
                f"{name}:{start}: the line continued from here is over {MAX_LINE_CHARS} "
                "characters long, the limit"
            )
        if line.endswith("\\"):
            parts.append(line[:-1].strip())
            continue
        parts.append(line)
        line, parts = " ".join(parts), []
        line = line.split("#")[0].strip()
        stamp, gt, cmd = line.partition(">")
        t = _parse_time(stamp) if gt else None
        words = [w for w in _TOKEN.split(cmd.strip()) if w]
        if t is None or not words:
            raise BlueSkyImportError(
                f"{name}:{start}: bad line {echo(raw.strip())}: expected 'HH:MM:SS.hh>COMMAND args'"
            )
        out.append((start, t, words[0].upper(), words[1:]))
    if parts:
        raise BlueSkyImportError(f"{name}:{start}: the last line ends in a continuation '\\'")
    return _ScnFile(name, out, head, head_line, end, last)


def read_scn(path: str | Path) -> list[tuple[int, float, str, list[str]]]:
    """The timed commands of a ``.scn`` file: (line number, time s, COMMAND, args), in file
    order. Empty and ``#`` lines are skipped; ``\\`` continues a line.

    Raises:
        FileNotFoundError: no file at ``path``.
        BlueSkyImportError: (one line, ``FILE:LINE: why``) a line without a ``H:M:S>`` time
            stamp or command, a line over 100 000 characters, a header comment that is not a
            JSON object; or (``FILE: why``) a file over 16 MiB, not a file, not UTF-8 text.
    """
    return _read(path).cmds


def _parse_header(name: str, no: int, raw: str) -> dict:
    """The settings of the header comment on line ``no``: a JSON object, else an error (the
    tag says this module wrote the file, so an unreadable header is a damaged file)."""
    where = f"{name}:{no}: the {HEADER_TAG!r} header"
    try:
        d = json_loads_limited(raw[len(HEADER_TAG) :], where=where)
    except ValueError as err:
        raise BlueSkyImportError(str(err)) from None
    if not isinstance(d, dict):
        raise BlueSkyImportError(f"{where} is not a JSON object: {echo(d)}")
    return d


def _real(v: Any) -> Any:
    """``float(v)`` where it converts (a header may write "52"), else ``v`` for the check."""
    try:
        return float(v)
    except (TypeError, ValueError, OverflowError):
        return v


_END = re.compile(re.escape(END_TAG) + r" ([0-9]{1,9}) commands")


def scn_to_scenario(
    path: str | Path,
    *,
    size_nm: Sequence[float] | None = None,
    ref_lat: float | None = None,
    ref_lon: float | None = None,
    dt_s: float | None = None,
    tol_nm: float = 0.01,
) -> Scenario:
    """A scenario of ours from a BlueSky ``.scn`` file's ``CRE`` and ``ADDWPT``/``DEST`` lines.

    Each ``CRE acid,type,lat,lon,...`` is an aircraft entering at ``(lat, lon)`` at step
    ``time / dt_s``; its one ``ADDWPT acid,lat,lon`` or ``DEST acid,lat,lon`` is its exit.
    Aircraft are numbered in ``CRE`` order (by time, then line), except in a file this
    module wrote (its header comment), where ``ACnnn`` is aircraft ``nnn`` again. Other
    commands are ignored; the scenario has no storms. Mapping and step come from the
    arguments, else from the file's header comment (a file this module wrote), else the
    defaults (200 x 200 NM, 52.0 N 4.0 E, 12 s).

    Args:
        path: the ``.scn`` file.
        size_nm, ref_lat, ref_lon: the box and where its centre lies.
        dt_s: our step length (s); every ``CRE`` time must be a multiple of it.
        tol_nm: how far outside the box an entry or exit may map (rounding) before it is an
            error; such points are moved onto the box's side.

    Raises:
        FileNotFoundError: no file at ``path``.
        BlueSkyImportError: (one line, ``FILE:LINE: why``) a bad line, a ``CRE`` with too few
            or non-numeric arguments or outside the box, a time that is not a multiple of the
            step, a duplicate aircraft, a waypoint for an aircraft never created (or before its
            ``CRE``), a named waypoint (not ``lat,lon``), an aircraft without a waypoint or with
            more than one, an exit outside the box, or a scenario ours cannot fly; a header
            that is not a JSON object or whose settings are out of range; in a file whose
            header gives ``n_aircraft``, a missing or wrong end line or a count that does not
            hold (a truncated or edited export); a line over the limits (:func:`read_scn`);
            ``FILE: why`` for a file over 16 MiB or not UTF-8, a bad argument, or no ``CRE``.
    """
    scn = _read(path)
    name, cmds, head, hl = scn.name, scn.cmds, scn.head, scn.head_line

    def err(no: int, why: str) -> BlueSkyImportError:
        return BlueSkyImportError(f"{name}:{no}: {why}" if no else f"{name}: {why}")

    def setting(key: str, given: Any, default: Any) -> tuple[Any, int, str]:
        """(value, the line to name: the header's or 0, the name in a message)."""
        if given is not None:
            return given, 0, key
        if key in head:
            return head[key], hl, f"header {key}"
        return default, 0, key

    fmt = head.get("format", 1)
    if head and (isinstance(fmt, bool) or fmt not in range(1, FORMAT + 1)):
        raise err(hl, f"header format={echo(fmt)}: this version reads formats 1 to {FORMAT}")
    # the header's radius; a format-1 header (none) mapped with rwgs84 (None here); a file
    # without a header is BlueSky's own, in BlueSky's radius
    if head and fmt >= 2 and "earth_radius_m" not in head:
        raise err(hl, f"header of format {fmt} without its earth_radius_m")
    radius = head.get("earth_radius_m") if head else EARTH_RADIUS_M
    size, size_line, size_key = setting("size_nm", size_nm, (200.0, 200.0))
    try:
        w, h = (float(v) for v in size)
    except (TypeError, ValueError, OverflowError):
        w = h = math.nan
    if not (20.0 <= w <= MAX_SIZE_NM and 20.0 <= h <= MAX_SIZE_NM):  # NaN fails too
        raise err(
            size_line,
            f"{size_key}={echo(size)} is invalid: expected two sides in [20, {MAX_SIZE_NM:g}] NM",
        )
    lat0, lat_line, _ = setting("ref_lat", ref_lat, REF_LAT)
    lon0, lon_line, _ = setting("ref_lon", ref_lon, REF_LON)
    try:
        mapping = LatLonMapping((w, h), _real(lat0), _real(lon0), radius)
    except (TypeError, ValueError) as e:
        field = str(e).partition("=")[0]  # the messages start with the field's name
        line = {"ref_lat": lat_line, "ref_lon": lon_line, "earth_radius_m": hl}.get(field, 0)
        raise err(line, f"header {e}" if line else str(e)) from None
    dt_v, dt_line, dt_key = setting("dt_s", dt_s, AirspaceConfig().dt_s)
    dt = _real(dt_v)
    if not (isinstance(dt, float) and math.isfinite(dt) and 0 < dt <= MAX_DT_S):
        raise err(
            dt_line, f"{dt_key}={echo(dt_v)} is invalid: expected a number in (0, {MAX_DT_S:g}] s"
        )
    try:
        base = AirspaceConfig(dt_s=dt)
    except ValueError as e:  # a step too short for the default family's routes
        raise err(dt_line, f"{dt_key}={dt:g}: {e}") from None
    if scn.end is not None and not hl:
        raise err(
            scn.end[0],
            f"the export's end line without its {HEADER_TAG!r} header: the header was lost "
            "(delete the end line too to read the file as BlueSky's, with the default mapping)",
        )
    # (format-1 files predate the count: one there is not the export's)
    expect = head.get("n_aircraft") if fmt >= 2 else None
    if expect is not None and (
        isinstance(expect, bool) or not isinstance(expect, int) or expect < 1
    ):
        raise err(hl, f"header n_aircraft={echo(expect)} is invalid: expected an integer >= 1")
    if expect is not None:
        # the export's end line: without it the file was cut short, whatever still parses
        if scn.end is None:
            raise err(
                scn.last,
                f"the file ends without its '{END_TAG} N commands' line, which its header "
                f"(line {hl}, n_aircraft) promises: it is truncated",
            )
        end_no, end_raw = scn.end
        m = _END.fullmatch(end_raw.strip())
        if m is None:
            raise err(
                end_no, f"bad end line {echo(end_raw.strip())}: expected '{END_TAG} N commands'"
            )
        if int(m.group(1)) != len(cmds):
            raise err(
                end_no,
                f"the end line says {m.group(1)} commands, the file has {len(cmds)}: lines were "
                "lost or added (after an edit, correct the count)",
            )
    w, h = mapping.size_nm

    def point(no: int, what: str, lat: float, lon: float) -> list[float]:
        p = mapping.to_xy(lat, lon)
        if np.any(p < -tol_nm) or p[0] > w + tol_nm or p[1] > h + tol_nm:
            raise err(
                no,
                f"{what} at {lat:g},{lon:g} maps to ({p[0]:.3f}, {p[1]:.3f}) NM, outside the "
                f"{w:g} x {h:g} NM box centred at {mapping.ref_lat:g} N {mapping.ref_lon:g} E "
                "(set the box or the reference point)",
            )
        return np.clip(p, 0.0, [w, h]).tolist()

    aircraft: dict[str, dict] = {}
    for no, t, cmd, args in cmds:
        if cmd in ("CRE", "CREATE"):
            if len(args) < 4:
                raise err(no, f"CRE needs acid,type,lat,lon; got {echo(','.join(args))}")
            acid = args[0].upper()
            lat, lon = _degrees(args[2], args[3])
            if lat is None or lon is None:
                raise err(
                    no,
                    f"CRE {_w(acid)}: lat,lon {_w(args[2])},{_w(args[3])} are not decimal "
                    "degrees (a latitude in [-90, 90], a longitude in [-360, 360])",
                )
            if acid in aircraft:
                raise err(
                    no,
                    f"CRE {_w(acid)}: aircraft already created on line {aircraft[acid]['line']}",
                )
            q = t / dt
            if not q < MAX_EPISODE_STEPS:  # also keeps round() below finite
                raise err(
                    no,
                    f"CRE {_w(acid)} at {t:g} s: step {q:.6g} of {dt:g} s, beyond the longest "
                    f"episode ({MAX_EPISODE_STEPS} steps)",
                )
            step = round(q)
            if abs(t - step * dt) > 5e-3 + 1e-9 * t:
                raise err(
                    no,
                    f"CRE {_w(acid)} at {t:g} s: not a multiple of the step {dt:g} s (ours enter "
                    "at step starts)",
                )
            aircraft[acid] = {
                "line": no,
                "t": t,
                "entry": point(no, f"CRE {_w(acid)}", lat, lon),
                "entry_step": int(step),
                "wpts": [],
            }
        elif cmd in ("ADDWPT", "DEST"):
            if not args:
                raise err(no, f"{cmd} without an aircraft")
            acid = args[0].upper()
            if acid not in aircraft:
                raise err(
                    no,
                    f"{cmd} {_w(acid)}: unknown aircraft (no CRE {_w(acid)} before this line)",
                )
            if t < aircraft[acid]["t"]:
                raise err(
                    no,
                    f"{cmd} {_w(acid)} at {t:g} s: before its CRE at {aircraft[acid]['t']:g} s",
                )
            lat, lon = _degrees(*args[1:3]) if len(args) > 2 else (None, None)
            if lat is None or lon is None:
                wp = ",".join(args[1:3]) or "nothing"
                raise err(
                    no,
                    f"{cmd} {_w(acid)}: waypoint {echo(wp)} is not lat,lon in decimal degrees "
                    "(a latitude in [-90, 90], a longitude in [-360, 360]; named waypoints and "
                    "airports need BlueSky's navigation database)",
                )
            aircraft[acid]["wpts"].append((no, point(no, f"{cmd} {_w(acid)} waypoint", lat, lon)))
    if expect is not None and len(aircraft) != expect:
        raise err(
            hl,
            f"the header says {expect} aircraft (n_aircraft), the file creates {len(aircraft)}: "
            "lines were lost or added (after an edit, correct the count)",
        )
    if not aircraft:
        raise err(0, "no CRE line: a scenario needs at least one aircraft")
    entries = []
    order = sorted(aircraft, key=lambda a: (aircraft[a]["t"], aircraft[a]["line"]))
    # (at most 9 digits: int() of a longer run could be slow or refused)
    if head and all(re.fullmatch(r"AC[0-9]{1,9}", a) for a in order):
        order.sort(key=lambda a: int(a[2:]))
    for acid in order:
        a = aircraft[acid]
        if not a["wpts"]:
            raise err(a["line"], f"CRE {_w(acid)}: no ADDWPT or DEST for it, so it has no exit")
        if len(a["wpts"]) > 1:
            lines = ", ".join(str(n) for n, _ in a["wpts"][:10])
            more = ", ..." if len(a["wpts"]) > 10 else ""
            raise err(
                a["wpts"][1][0],
                f"{_w(acid)} has {len(a['wpts'])} waypoints (lines {lines}{more}): ours fly "
                "from entry to one exit",
            )
        entries.append(
            {"entry": a["entry"], "exit": a["wpts"][0][1], "entry_step": a["entry_step"]}
        )
    try:
        sc = Scenario.from_dict({"size_nm": [w, h], "aircraft": entries, "storms": []})
        sc.config(base)
    except ValueError as e:
        # name the aircraft by its id and the line of its CRE
        named = re.search(r"aircraft\[(\d+)\]", str(e))
        line = aircraft[order[int(named.group(1))]]["line"] if named else 0
        msg = re.sub(r"aircraft\[(\d+)\]", lambda m: _w(order[int(m.group(1))]), str(e))
        raise err(line, msg) from None
    return sc


def _degrees(lat: str, lon: str) -> tuple[float | None, float | None]:
    """(lat, lon) in decimal degrees of two words, each None where it is not a number in
    range (beyond it, the mapping's products could overflow)."""
    la, lo = _float(lat), _float(lon)
    return (
        la if la is not None and abs(la) <= 90.0 else None,
        lo if lo is not None and abs(lo) <= 360.0 else None,
    )
