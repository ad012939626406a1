"""The BlueSky import: ``.scn`` files read within limits (:func:`read_scn`) and mapped to
our scenarios (:func:`scn_to_scenario`).

What is read, and what is refused, is described in :mod:`storm_airspace.bluesky`, which
re-exports the public names here. Every refusal is one :class:`BlueSkyImportError` line
naming the file (and the line).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._bluesky_common import (
    EARTH_RADIUS_M,
    END_TAG,
    FORMAT,
    HEADER_TAG,
    REF_LAT,
    REF_LON,
    LatLonMapping,
)
from ._limits import MAX_LINE_CHARS, echo, json_loads_limited, read_text_limited
from .config import MAX_DT_S, MAX_EPISODE_STEPS, MAX_SIZE_NM, AirspaceConfig
from .scenario import Scenario

__all__ = ["BlueSkyImportError", "read_scn", "scn_to_scenario"]


class BlueSkyImportError(ValueError):
    """A BlueSky scenario line that cannot be mapped (one line: file, line number, why)."""


# ----------------------------------------------------------------------------- reading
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

    def error(self, no: int, why: str) -> BlueSkyImportError:
        """The error of line ``no`` of the file (0: of the file as a whole)."""
        return BlueSkyImportError(f"{self.name}:{no}: {why}" if no else f"{self.name}: {why}")

    def setting(self, key: str, given: Any, default: Any) -> tuple[Any, int, str]:
        """A setting: the argument ``given``, else the header's, else ``default``; as (value,
        the line to name: the header's or 0, the name in a message)."""
        if given is not None:
            return given, 0, key
        if key in self.head:
            return self.head[key], self.head_line, f"header {key}"
        return default, 0, key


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
    fmt = _header_format(scn)
    mapping = _mapping(scn, size_nm, ref_lat, ref_lon)
    dt, base = _step(scn, dt_s)
    expect = _promised_count(scn, fmt)
    aircraft = _aircraft(scn, mapping, dt, tol_nm)
    order = _numbering(scn, aircraft, expect)
    entries = _routes(scn, aircraft, order)
    return _checked_scenario(scn, mapping, aircraft, order, entries, base)


# ----------------------------------------------------------------------------- the header
def _header_format(scn: _ScnFile) -> int:
    """The header's format (1 without one): one this version reads, and from format 2 with
    its earth radius."""
    head, hl = scn.head, scn.head_line
    fmt = head.get("format", 1)
    if head and (isinstance(fmt, bool) or fmt not in range(1, FORMAT + 1)):
        raise scn.error(hl, f"header format={echo(fmt)}: this version reads formats 1 to {FORMAT}")
    if head and fmt >= 2 and "earth_radius_m" not in head:
        raise scn.error(hl, f"header of format {fmt} without its earth_radius_m")
    return fmt


def _mapping(
    scn: _ScnFile,
    size_nm: Sequence[float] | None,
    ref_lat: float | None,
    ref_lon: float | None,
) -> LatLonMapping:
    """The mapping of the box and reference point given, else the header's, else the
    defaults; an error names the header's line where the header gave the bad value."""
    head, hl = scn.head, scn.head_line
    # the header's radius; a format-1 header (none) mapped with rwgs84 (None here); a file
    # without a header is BlueSky's own, in BlueSky's radius
    radius = head.get("earth_radius_m") if head else EARTH_RADIUS_M
    size, size_line, size_key = scn.setting("size_nm", size_nm, (200.0, 200.0))
    try:
        w, h = (float(v) for v in size)
    except (TypeError, ValueError, OverflowError):
        w = h = math.nan
    if not (20.0 <= w <= MAX_SIZE_NM and 20.0 <= h <= MAX_SIZE_NM):  # NaN fails too
        raise scn.error(
            size_line,
            f"{size_key}={echo(size)} is invalid: expected two sides in [20, {MAX_SIZE_NM:g}] NM",
        )
    lat0, lat_line, _ = scn.setting("ref_lat", ref_lat, REF_LAT)
    lon0, lon_line, _ = scn.setting("ref_lon", ref_lon, REF_LON)
    try:
        return LatLonMapping((w, h), _real(lat0), _real(lon0), radius)
    except (TypeError, ValueError) as e:
        field = str(e).partition("=")[0]  # the messages start with the field's name
        line = {"ref_lat": lat_line, "ref_lon": lon_line, "earth_radius_m": hl}.get(field, 0)
        raise scn.error(line, f"header {e}" if line else str(e)) from None


def _step(scn: _ScnFile, dt_s: float | None) -> tuple[float, AirspaceConfig]:
    """(our step length s, the default config at that step): given, else the header's,
    else the default config's."""
    dt_v, dt_line, dt_key = scn.setting("dt_s", dt_s, AirspaceConfig().dt_s)
    dt = _real(dt_v)
    if not (isinstance(dt, float) and math.isfinite(dt) and 0 < dt <= MAX_DT_S):
        raise scn.error(
            dt_line, f"{dt_key}={echo(dt_v)} is invalid: expected a number in (0, {MAX_DT_S:g}] s"
        )
    try:
        base = AirspaceConfig(dt_s=dt)
    except ValueError as e:  # a step too short for the default family's routes
        raise scn.error(dt_line, f"{dt_key}={dt:g}: {e}") from None
    return dt, base


def _promised_count(scn: _ScnFile, fmt: int) -> int | None:
    """The aircraft count of the header (None where it gives none), with the export's end
    line that must come with it: without them the file was cut short, whatever still
    parses."""
    hl = scn.head_line
    if scn.end is not None and not hl:
        raise scn.error(
            scn.end[0],
            f"the export's end line without its {HEADER_TAG!r} header: the header was lost "
            "(delete the end line too to read the file as BlueSky's, with the default mapping)",
        )
    # (format-1 files predate the count: one there is not the export's)
    expect = scn.head.get("n_aircraft") if fmt >= 2 else None
    if expect is not None and (
        isinstance(expect, bool) or not isinstance(expect, int) or expect < 1
    ):
        raise scn.error(
            hl, f"header n_aircraft={echo(expect)} is invalid: expected an integer >= 1"
        )
    if expect is not None:
        _check_end_line(scn)
    return expect


def _check_end_line(scn: _ScnFile) -> None:
    """The export's end line is there, well formed, and counts the file's commands."""
    if scn.end is None:
        raise scn.error(
            scn.last,
            f"the file ends without its '{END_TAG} N commands' line, which its header "
            f"(line {scn.head_line}, n_aircraft) promises: it is truncated",
        )
    end_no, end_raw = scn.end
    m = _END.fullmatch(end_raw.strip())
    if m is None:
        raise scn.error(
            end_no, f"bad end line {echo(end_raw.strip())}: expected '{END_TAG} N commands'"
        )
    if int(m.group(1)) != len(scn.cmds):
        raise scn.error(
            end_no,
            f"the end line says {m.group(1)} commands, the file has {len(scn.cmds)}: lines "
            "were lost or added (after an edit, correct the count)",
        )


# ----------------------------------------------------------------------------- the aircraft
def _aircraft(scn: _ScnFile, mapping: LatLonMapping, dt: float, tol_nm: float) -> dict[str, dict]:
    """The aircraft of the ``CRE`` lines by id, in file order: each with its line, time,
    entry, entry step and the (line, point) of each ``ADDWPT``/``DEST`` for it."""

    def point(no: int, what: str, lat: float, lon: float) -> list[float]:
        return _point(scn, mapping, tol_nm, no, what, lat, lon)

    aircraft: dict[str, dict] = {}
    for no, t, cmd, args in scn.cmds:
        if cmd in ("CRE", "CREATE"):
            acid, created = _create(scn, aircraft, no, t, args, dt, point)
            aircraft[acid] = created
        elif cmd in ("ADDWPT", "DEST"):
            _add_waypoint(scn, aircraft, no, t, cmd, args, point)
    return aircraft


def _point(
    scn: _ScnFile,
    mapping: LatLonMapping,
    tol_nm: float,
    no: int,
    what: str,
    lat: float,
    lon: float,
) -> list[float]:
    """The box point (NM) of ``lat, lon``: within ``tol_nm`` of the box, moved onto it."""
    w, h = mapping.size_nm
    p = mapping.to_xy(lat, lon)
    if np.any(p < -tol_nm) or p[0] > w + tol_nm or p[1] > h + tol_nm:
        raise scn.error(
            no,
            f"{what} at {lat:g},{lon:g} maps to ({p[0]:.3f}, {p[1]:.3f}) NM, outside the "
            f"{w:g} x {h:g} NM box centred at {mapping.ref_lat:g} N {mapping.ref_lon:g} E "
            "(set the box or the reference point)",
        )
    return np.clip(p, 0.0, [w, h]).tolist()


def _create(
    scn: _ScnFile,
    aircraft: dict[str, dict],
    no: int,
    t: float,
    args: list[str],
    dt: float,
    point: Callable[[int, str, float, float], list[float]],
) -> tuple[str, dict]:
    """(id, record) of the aircraft of a ``CRE`` line: a new id, decimal degrees inside the
    box, at a step start within the longest episode."""
    if len(args) < 4:
        raise scn.error(no, f"CRE needs acid,type,lat,lon; got {echo(','.join(args))}")
    acid = args[0].upper()
    lat, lon = _degrees(args[2], args[3])
    if lat is None or lon is None:
        raise scn.error(
            no,
            f"CRE {_w(acid)}: lat,lon {_w(args[2])},{_w(args[3])} are not decimal "
            "degrees (a latitude in [-90, 90], a longitude in [-360, 360])",
        )
    if acid in aircraft:
        raise scn.error(
            no,
            f"CRE {_w(acid)}: aircraft already created on line {aircraft[acid]['line']}",
        )
    q = t / dt
    if not q < MAX_EPISODE_STEPS:  # also keeps round() below finite
        raise scn.error(
            no,
            f"CRE {_w(acid)} at {t:g} s: step {q:.6g} of {dt:g} s, beyond the longest "
            f"episode ({MAX_EPISODE_STEPS} steps)",
        )
    step = round(q)
    if abs(t - step * dt) > 5e-3 + 1e-9 * t:
        raise scn.error(
            no,
            f"CRE {_w(acid)} at {t:g} s: not a multiple of the step {dt:g} s (ours enter "
            "at step starts)",
        )
    return acid, {
        "line": no,
        "t": t,
        "entry": point(no, f"CRE {_w(acid)}", lat, lon),
        "entry_step": int(step),
        "wpts": [],
    }


def _add_waypoint(
    scn: _ScnFile,
    aircraft: dict[str, dict],
    no: int,
    t: float,
    cmd: str,
    args: list[str],
    point: Callable[[int, str, float, float], list[float]],
) -> None:
    """Add the waypoint of an ``ADDWPT``/``DEST`` line to its aircraft: one created before
    it, at decimal degrees inside the box."""
    if not args:
        raise scn.error(no, f"{cmd} without an aircraft")
    acid = args[0].upper()
    if acid not in aircraft:
        raise scn.error(
            no,
            f"{cmd} {_w(acid)}: unknown aircraft (no CRE {_w(acid)} before this line)",
        )
    if t < aircraft[acid]["t"]:
        raise scn.error(
            no,
            f"{cmd} {_w(acid)} at {t:g} s: before its CRE at {aircraft[acid]['t']:g} s",
        )
    lat, lon = _degrees(*args[1:3]) if len(args) > 2 else (None, None)
    if lat is None or lon is None:
        wp = ",".join(args[1:3]) or "nothing"
        raise scn.error(
            no,
            f"{cmd} {_w(acid)}: waypoint {echo(wp)} is not lat,lon in decimal degrees "
            "(a latitude in [-90, 90], a longitude in [-360, 360]; named waypoints and "
            "airports need BlueSky's navigation database)",
        )
    aircraft[acid]["wpts"].append((no, point(no, f"{cmd} {_w(acid)} waypoint", lat, lon)))


def _numbering(scn: _ScnFile, aircraft: dict[str, dict], expect: int | None) -> list[str]:
    """The ids in the order of our aircraft: the header's count holds and there is one;
    by ``CRE`` time, then line, except ``ACnnn`` as ``nnn`` in a file with a header."""
    if expect is not None and len(aircraft) != expect:
        raise scn.error(
            scn.head_line,
            f"the header says {expect} aircraft (n_aircraft), the file creates {len(aircraft)}: "
            "lines were lost or added (after an edit, correct the count)",
        )
    if not aircraft:
        raise scn.error(0, "no CRE line: a scenario needs at least one aircraft")
    order = sorted(aircraft, key=lambda a: (aircraft[a]["t"], aircraft[a]["line"]))
    # (at most 9 digits: int() of a longer run could be slow or refused)
    if scn.head and all(re.fullmatch(r"AC[0-9]{1,9}", a) for a in order):
        order.sort(key=lambda a: int(a[2:]))
    return order


def _routes(scn: _ScnFile, aircraft: dict[str, dict], order: list[str]) -> list[dict]:
    """The scenario's aircraft entries, in ``order``: each aircraft with one waypoint, its
    exit."""
    entries = []
    for acid in order:
        a = aircraft[acid]
        if not a["wpts"]:
            raise scn.error(
                a["line"], f"CRE {_w(acid)}: no ADDWPT or DEST for it, so it has no exit"
            )
        if len(a["wpts"]) > 1:
            lines = ", ".join(str(n) for n, _ in a["wpts"][:10])
            more = ", ..." if len(a["wpts"]) > 10 else ""
            raise scn.error(
                a["wpts"][1][0],
                f"{_w(acid)} has {len(a['wpts'])} waypoints (lines {lines}{more}): ours fly "
                "from entry to one exit",
            )
        entries.append(
            {"entry": a["entry"], "exit": a["wpts"][0][1], "entry_step": a["entry_step"]}
        )
    return entries


def _checked_scenario(
    scn: _ScnFile,
    mapping: LatLonMapping,
    aircraft: dict[str, dict],
    order: list[str],
    entries: list[dict],
    base: AirspaceConfig,
) -> Scenario:
    """The scenario of ``entries``, checked as one ours can fly at the step of ``base``; an
    error names the aircraft by its id and the line of its ``CRE``."""
    w, h = mapping.size_nm
    try:
        sc = Scenario.from_dict({"size_nm": [w, h], "aircraft": entries, "storms": []})
        sc.config(base)
    except ValueError as e:
        # name the aircraft by its id and the line of its CRE
        named = re.search(r"aircraft\[(\d+)\]", str(e))
        line = aircraft[order[int(named.group(1))]]["line"] if named else 0
        msg = re.sub(r"aircraft\[(\d+)\]", lambda m: _w(order[int(m.group(1))]), str(e))
        raise scn.error(line, msg) from None
    return sc


def _degrees(lat: str, lon: str) -> tuple[float | None, float | None]:
    """(lat, lon) in decimal degrees of two words, each None where it is not a number in
    range (beyond it, the mapping's products could overflow)."""
    la, lo = _float(lat), _float(lon)
    return (
        la if la is not None and abs(la) <= 90.0 else None,
        lo if lo is not None and abs(lo) <= 360.0 else None,
    )
