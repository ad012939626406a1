"""What the BlueSky export and import share: the file's constants, BlueSky's ISA atmosphere
and the flat <-> lat/lon mapping. Public names are re-exported by :mod:`storm_airspace.bluesky`
(whose docstring gives the formulas and the BlueSky sources they are ported from).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._limits import echo

__all__ = [
    "REF_LAT",
    "REF_LON",
    "EARTH_RADIUS_M",
    "FLIGHT_LEVEL",
    "POLY_VERTICES",
    "HEADER_TAG",
    "END_TAG",
    "FORMAT",
    "LatLonMapping",
    "tas_to_cas_kt",
    "cas_to_tas_kt",
    "bank_for_turn_deg",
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

    The box centre sits at (``ref_lat``, ``ref_lon``); see :mod:`storm_airspace.bluesky` for
    the formulas. ``earth_radius_m`` is BlueSky's radius (:data:`EARTH_RADIUS_M`); None is the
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
