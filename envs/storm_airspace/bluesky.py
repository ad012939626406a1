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

**The code**, by job (re-exported here: import from this module): :mod:`._bluesky_common`
(the constants, the atmosphere and the mapping), :mod:`._bluesky_write` (the export) and
:mod:`._bluesky_read` (the import).
"""

from __future__ import annotations

# the file format's tags and version (END_TAG, FORMAT, HEADER_TAG) are importable from here too
from ._bluesky_common import (
    EARTH_RADIUS_M,
    END_TAG,  # noqa: F401
    FLIGHT_LEVEL,
    FORMAT,  # noqa: F401
    HEADER_TAG,  # noqa: F401
    POLY_VERTICES,
    REF_LAT,
    REF_LON,
    LatLonMapping,
    bank_for_turn_deg,
    cas_to_tas_kt,
    tas_to_cas_kt,
)
from ._bluesky_read import BlueSkyImportError, read_scn, scn_to_scenario
from ._bluesky_write import preset_scenarios, scenario_to_scn, write_scn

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
