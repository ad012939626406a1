"""The numpy reference generator of random scenarios (:func:`_generate_reference`).

It fixed every published scenario; the compiled path of :mod:`storm_airspace.scenario`
(:func:`storm_airspace.scenario._generate_compiled`) must match it bit for bit, and shares its
storm loop (:func:`_storm_tracks`). The steps of one scenario, each drawing from ``rng`` in
this order: the routes, the entry steps, the conflicts, the spacing of shared entries (no
draw), the storm shapes, the storm tracks. docs/environment.md describes the generator.
"""

from __future__ import annotations

import math

import numpy as np

from ._scenario_file import Scenario
from .config import AirspaceConfig

__all__: list[str] = []


# ---------------------------------------------------------------------------- helpers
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


# ---------------------------------------------------------------------------- the reference
def _generate_reference(cfg: AirspaceConfig, rng: np.random.Generator) -> Scenario:
    """:func:`storm_airspace.generate_scenario` in numpy: the reference, which fixed every
    published scenario; the compiled path (:func:`storm_airspace.scenario._generate_compiled`)
    must match it bit for bit."""
    entry, exit_ = _draw_routes(cfg, rng)
    length = np.hypot(*(exit_ - entry).T)
    t_entry, latest = _draw_entry_steps(cfg, rng, length)
    _aim_conflicts(cfg, rng, entry, exit_, length, t_entry, latest)
    t_entry = _space_shared_entries(cfg, entry, t_entry, latest)
    t_exit = t_entry + length / cfg.step_nm
    centers, vel, sa, sb, ang = _draw_storms(cfg, rng, entry, exit_, length, t_entry, t_exit)
    return _scenario(cfg, entry, exit_, t_entry, centers, vel, sa, sb, ang)


def _draw_routes(cfg: AirspaceConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """[N, 2] entries and exits: per aircraft up to 200 tries of an entry on the boundary and
    64 candidate exits, kept at the first candidate of the right length on another side."""
    w, h = cfg.size_nm
    n = cfg.n_aircraft
    big = max(w, h)
    lo, hi = cfg.route_length_frac[0] * big, cfg.route_length_frac[1] * big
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
    return entry, exit_


def _draw_entry_steps(
    cfg: AirspaceConfig, rng: np.random.Generator, length: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """([N] entry steps, [N] latest entry step of each aircraft): uniform in
    ``[0, entry_spread_steps]``, or with ``time_budget`` up to the latest step that leaves that
    budget before the cap."""
    n = cfg.n_aircraft
    spread = cfg.entry_spread_steps
    if cfg.time_budget is None:
        latest = np.full(n, spread)
        t_entry = rng.integers(0, spread + 1, size=n)
    else:  # latest entry that leaves time_budget x the straight flight time before the cap
        fly = (length - cfg.exit_radius_nm) / cfg.step_nm
        latest = np.clip(np.floor(cfg.episode_steps - cfg.time_budget * fly), 0, spread)
        latest = latest.astype(np.int64)
        t_entry = rng.integers(0, latest + 1)
    return t_entry, latest


def _aim_conflicts(cfg, rng, entry, exit_, length, t_entry, latest) -> None:
    """Conflicts: make some aircraft meet an earlier one at their routes' crossing. A
    ``conflict_fraction`` of the aircraft, in random order, take the entry step (within their
    latest) that brings them to a crossing with another route when its aircraft gets there;
    ``t_entry`` is changed in place."""
    n = cfg.n_aircraft
    step = cfg.step_nm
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


def _space_shared_entries(cfg: AirspaceConfig, entry, t_entry, latest) -> np.ndarray:
    """In-trail spacing at shared entries: nobody enters on top of another aircraft. Entries
    closer than twice the separation get entry steps at least the steps of that distance
    apart: the stress family's rule (its scenarios stay as published) without a time
    budget, :func:`_space_entries` with one."""
    gap = int(math.ceil(2 * cfg.separation_nm / cfg.step_nm))
    if cfg.time_budget is not None:
        return _space_entries(entry, t_entry, latest, gap, 2 * cfg.separation_nm)
    n = cfg.n_aircraft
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
    return t_entry


def _draw_storms(cfg, rng, entry, exit_, length, t_entry, t_exit) -> tuple:
    """(centres, velocities, semi-major axes, semi-minor axes, angles) of the storms: their
    shapes, then their tracks (:func:`_storm_tracks`), each kept clear of the entries and
    exits at the times they are used."""
    n, n_s = cfg.n_aircraft, cfg.n_storms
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
    return centers, vel, sa, sb, ang


# ----------------------------------------------------------- shared with the compiled fallback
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
