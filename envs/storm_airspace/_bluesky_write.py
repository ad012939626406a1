"""The BlueSky export: our scenarios as ``.scn`` text (:func:`scenario_to_scn`).

The commands written and their order are described in :mod:`storm_airspace.bluesky`, which
re-exports the public names here.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ._bluesky_common import (
    END_TAG,
    FLIGHT_LEVEL,
    FORMAT,
    HEADER_TAG,
    POLY_VERTICES,
    REF_LAT,
    REF_LON,
    LatLonMapping,
    _bearing_deg,
    bank_for_turn_deg,
    tas_to_cas_kt,
)
from .config import AirspaceConfig, preset_config
from .scenario import Scenario, generate_scenario

__all__ = ["preset_scenarios", "scenario_to_scn", "write_scn"]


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
    """The BlueSky ``.scn`` text of one scenario (see :mod:`storm_airspace.bluesky`).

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
    lines = _header_lines(scenario, cfg, mapping, cas, bank, meta)
    timed = _setting_commands(cfg, lookahead_s, resolution_factor, asas, reso)
    if storms and scenario.n_storms:
        timed += _storm_commands(scenario, cfg, mapping)
    timed += _aircraft_commands(scenario, mapping, dt, actype, cas, bank)
    # (time, order, command): by time, then in the order written above
    events = [(t, k, cmd) for k, (t, cmd) in enumerate(timed)]
    events.sort(key=lambda e: (e[0], e[1]))
    lines += [f"{_stamp(t)}{cmd}" for t, _, cmd in events]
    lines.append(f"{END_TAG} {len(events)} commands")
    return "\n".join(lines) + "\n"


def _header_lines(
    scenario: Scenario,
    cfg: AirspaceConfig,
    mapping: LatLonMapping,
    cas: float,
    bank: float,
    meta: dict | None,
) -> list[str]:
    """The comment lines that open the file: what wrote it, the mapping, the speed and turn,
    and the header the import reads back (:data:`HEADER_TAG`, a JSON object)."""
    dt = float(cfg.dt_s)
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
    return [
        "# BlueSky scenario written by storm_airspace.bluesky (torchrl-maf export-bluesky)",
        f"# mapping: equirectangular, box centre at {mapping.ref_lat:g} N {mapping.ref_lon:g} E, "
        f"{mapping.nm_per_deg_lat:.6f} NM per deg lat, {mapping.nm_per_deg_lon:.6f} per deg lon",
        f"# speed: TAS {cfg.speed_kt:g} kt at FL{FLIGHT_LEVEL} is CAS {cas:.2f} kt (ISA); "
        f"BANK {bank:.3f} turns {cfg.max_turn_deg:g} deg per {dt:g} s step",
        f"{HEADER_TAG} {json.dumps(header, sort_keys=True)}",
    ]


def _setting_commands(
    cfg: AirspaceConfig, lookahead_s: float, resolution_factor: float, asas: str, reso: str
) -> list[tuple[float, str]]:
    """(time s, command) of the settings at 00:00:00: step, zones, look-ahead, ASAS, RESO."""
    return [
        (0.0, cmd)
        for cmd in (
            f"DT {float(cfg.dt_s):g}",
            f"ZONER {cfg.separation_nm:g}",
            f"RSZONER {resolution_factor * cfg.separation_nm:g}",
            f"DTLOOK {lookahead_s:g}",
            f"ASAS {asas}",
            f"RESO {reso}",
        )
    ]


def _storm_commands(
    scenario: Scenario, cfg: AirspaceConfig, mapping: LatLonMapping
) -> list[tuple[float, str]]:
    """(time s, command) of the storm areas: at every storm update, each storm's area of
    the last update deleted and drawn again where the storm has jumped to (a ``CIRCLE`` for
    equal axes, else a ``POLY`` of :data:`POLY_VERTICES` points about the ellipse)."""
    dt = float(cfg.dt_s)
    out: list[tuple[float, str]] = []
    u = int(cfg.storm_update_steps)
    v_step = scenario.storm_velocity_kt * dt / 3600.0
    for t_upd in range(0, int(cfg.episode_steps), u):
        for k in range(scenario.n_storms):
            name = f"STORM{k}"
            c = scenario.storm_center[k] + v_step[k] * t_upd
            a, b = scenario.storm_semi_major_nm[k], scenario.storm_semi_minor_nm[k]
            t = t_upd * dt
            if t_upd:
                out.append((t, f"DEL {name}"))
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
            out.append((t, shape))
    return out


def _aircraft_commands(
    scenario: Scenario, mapping: LatLonMapping, dt: float, actype: str, cas: float, bank: float
) -> list[tuple[float, str]]:
    """(time s, command) of each aircraft at its entry: ``CRE`` heading for its exit (the
    initial great-circle bearing), ``BANK``, then ``ADDWPT`` at its exit."""
    out: list[tuple[float, str]] = []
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
            out.append((t, cmd))
    return out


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
