"""Compiled (numba) kernels of scenario generation, bit for bit the numpy reference's.

:func:`batch` draws scenarios one after the other from the numpy Generator itself: numba's
Generator methods are numpy's algorithms on the same bit generator, so the draws, their
order and the generator's final state are the reference's. Each kernel repeats the
reference's floating-point operations one by one (no fused multiply-adds, the same libm
``hypot``), so every decision and every kept value is the reference's. The one exception,
the sines and cosines of the storm courses (libm's here, numpy's in the reference), is
checked by the caller (:func:`storm_airspace.scenario._generate_compiled`), which redraws
with numpy's where one differs. tests/test_scenario_generation.py checks the whole against
stored fingerprints of the reference.

Compiled on first use and cached next to this file, like :mod:`._kernels`.
"""

from __future__ import annotations

import math

import numpy as np

from ._kernels import _njit

__all__ = ["batch", "plan", "crossings", "stress_spacing", "space_entries", "storm_clear"]


@_njit
def _clip(x, lo, hi):
    # numpy's float clip: max then min, each keeping its first argument unless the other wins
    y = x if x > lo else lo
    return y if y < hi else hi


@_njit
def _boundary(u, w, h):
    s = (u % 1.0) * 2 * (w + h)
    x = _clip(s, 0.0, w) - _clip(s - (w + h), 0.0, w)
    y = _clip(s - w, 0.0, h) - _clip(s - (2 * w + h), 0.0, h)
    return x, y


@_njit
def _side(x, y, w, h):
    # argmin of (y, w - x, h - y, x): the first smallest
    best, k = y, 0
    d = w - x
    if d < best:
        best, k = d, 1
    d = h - y
    if d < best:
        best, k = d, 2
    if x < best:
        k = 3
    return k


@_njit
def _round_half_even(x):
    # Python's round() of a float: to the nearest integer, ties to even
    r = math.floor(x)
    d = x - r
    if d > 0.5 or (d == 0.5 and r % 2 != 0):
        r += 1
    return np.int64(r)


@_njit
def _routes(rng, n, w, h, lo, hi, max_tries, entry, exit_):
    """The reference's route loop: per try an entry (one uniform) and 64 candidate exits
    (64 uniforms, all drawn); the first candidate that passes is the exit. Returns the
    first aircraft without a route in ``max_tries`` tries, or -1."""
    inner_min = 0.12 * min(w, h)
    # the squared length only rules out what lies outside [lo, hi] by far more than rounding
    lo2, hi2 = lo * lo * (1 - 1e-9), hi * hi * (1 + 1e-9)
    for i in range(n):
        placed = False
        for _ in range(max_tries):
            ex, ey = _boundary(rng.random(), w, h)
            side_e = _side(ex, ey, w, h)
            for _c in range(64):
                cx, cy = _boundary(rng.random(), w, h)
                if placed:
                    continue  # the reference draws all 64 candidates of a try
                # the reference's tests, all of which must hold, cheapest first
                if _side(cx, cy, w, h) == side_e:
                    continue
                dx, dy = cx - ex, cy - ey
                sq = dx * dx + dy * dy
                if sq < lo2 or sq > hi2:
                    continue
                d = math.hypot(dx, dy)
                if not (d >= lo and d <= hi):
                    continue
                mx = 0.5 * (cx + ex)
                my = 0.5 * (cy + ey)
                inner = min(min(min(mx, w - mx), my), h - my)
                if inner >= inner_min:
                    entry[i, 0], entry[i, 1] = ex, ey
                    exit_[i, 0], exit_[i, 1] = cx, cy
                    placed = True
            if placed:
                break
        if not placed:
            return i
    return -1


@_njit
def plan(rng, n, n_s, f, conflict_fraction, time_budget):
    """Everything of a scenario before the storm tracks, drawn from ``rng`` in the
    reference's order: routes, entry steps, conflicts, spacing, storm shapes and targets.

    ``f``: (w, h, lo, hi, step, spread, episode_steps, exit_radius, separation, semi-major
    low, high, axis ratio low, high). ``time_budget`` NaN: None. Returns (failed aircraft or
    -1, entry, exit, length, t_entry, semi-major, semi-minor, angle, targets).
    """
    w, h, lo, hi, step = f[0], f[1], f[2], f[3], f[4]
    spread, episode_steps = np.int64(f[5]), np.int64(f[6])
    entry = np.empty((n, 2))
    exit_ = np.empty((n, 2))
    length = np.empty(n)
    t_entry = np.zeros(n, np.int64)
    failed = _routes(rng, n, w, h, lo, hi, 200, entry, exit_)
    if failed >= 0:
        return failed, entry, exit_, length, t_entry, np.empty(0), np.empty(0), np.empty(0), t_entry
    for i in range(n):
        length[i] = math.hypot(exit_[i, 0] - entry[i, 0], exit_[i, 1] - entry[i, 1])
    latest = np.empty(n, np.int64)
    budget = not math.isnan(time_budget)
    if not budget:
        latest[:] = spread
        t_entry = rng.integers(0, spread + 1, size=n)
    else:  # numpy's integers with an array bound draws element by element, as here
        for i in range(n):
            fly = (length[i] - f[7]) / step
            v = math.floor(episode_steps - time_budget * fly)
            v = v if v > 0 else 0.0
            v = v if v < spread else float(spread)
            latest[i] = np.int64(v)
        for i in range(n):
            t_entry[i] = rng.integers(0, latest[i] + 1)
    # conflicts
    ok, tp, tq = crossings(entry, exit_)
    order = rng.permutation(n)
    for i in order:
        if rng.random() >= conflict_fraction:
            continue
        for j in rng.permutation(n):
            if j == i or not ok[i, j]:
                continue
            ti = t_entry[j] + (tq[i, j] * length[j] - tp[i, j] * length[i]) / step
            t = _round_half_even(ti + rng.uniform(-1.0, 1.0))
            if 0 <= t <= latest[i]:
                t_entry[i] = t
                break
    # spacing
    sep = f[8]
    gap = np.int64(math.ceil(2 * sep / step))
    if not budget:
        stress_spacing(entry, t_entry, 2 * sep, gap, episode_steps - 1)
    else:
        order = np.argsort(t_entry, kind="mergesort")
        t_entry = space_entries(entry, t_entry, latest, order, gap, 2 * sep)
    sa = rng.uniform(f[9], f[10], size=n_s)
    sb = sa * rng.uniform(f[11], f[12], size=n_s)
    ang = rng.uniform(0.0, 180.0, size=n_s)
    targets = rng.permutation(max(n, 1))
    return -1, entry, exit_, length, t_entry, sa, sb, ang, targets


@_njit
def crossings(entry, exit_):
    """Every pair's ``_segment_cross``: ``ok`` [n, n] and the parameters ``t_p``, ``t_q``."""
    n = entry.shape[0]
    ok = np.zeros((n, n), np.bool_)
    tp = np.zeros((n, n))
    tq = np.zeros((n, n))
    for i in range(n):
        r0 = exit_[i, 0] - entry[i, 0]
        r1 = exit_[i, 1] - entry[i, 1]
        for j in range(n):
            s0 = exit_[j, 0] - entry[j, 0]
            s1 = exit_[j, 1] - entry[j, 1]
            den = r0 * s1 - r1 * s0
            if abs(den) < 1e-9:
                continue
            q0 = entry[j, 0] - entry[i, 0]
            q1 = entry[j, 1] - entry[i, 1]
            a = (q0 * s1 - q1 * s0) / den
            b = (q0 * r1 - q1 * r0) / den
            if 0.05 < a < 0.95 and 0.05 < b < 0.95:
                ok[i, j] = True
                tp[i, j] = a
                tq[i, j] = b
    return ok, tp, tq


@_njit
def _near(entry, near_nm):
    n = entry.shape[0]
    out = np.zeros((n, n), np.bool_)
    for i in range(n):
        for j in range(n):
            out[i, j] = math.hypot(entry[i, 0] - entry[j, 0], entry[i, 1] - entry[j, 1]) < near_nm
    return out


@_njit
def stress_spacing(entry, t_entry, near_nm, gap, cap):
    """The stress family's in-trail rule, in place on ``t_entry`` (int64 [n])."""
    n = t_entry.shape[0]
    near = _near(entry, near_nm)
    for _ in range(n):
        moved = False
        for i in range(n):
            for j in range(i):
                if near[i, j] and abs(t_entry[i] - t_entry[j]) < gap:
                    t_entry[i] = min(t_entry[j] + gap, cap)
                    moved = True
        if not moved:
            break


@_njit
def space_entries(entry, t_entry, latest, order, gap, near_nm):
    """``_space_entries``: the spaced entry steps (a new int64 [n]); ``order`` is the stable
    argsort of ``t_entry``."""
    n = t_entry.shape[0]
    out = t_entry.copy()
    near = _near(entry, near_nm)
    placed = np.zeros(n, np.bool_)
    for i in order:
        any_near = False
        for j in range(n):
            if placed[j] and near[i, j]:
                any_near = True
                break
        if any_near:
            oi = out[i]
            top = max(latest[i], oi) + gap * (n + 1)
            best_in, best_in_d = -1, 0
            best_all, best_all_d = -1, 0
            for t in range(0, top + 1):
                free = True
                for j in range(n):
                    if placed[j] and near[i, j] and out[j] - gap + 1 <= t <= out[j] + gap - 1:
                        free = False
                        break
                if not free:
                    continue
                d = abs(t - oi)
                # ascending t: the first of the smallest distance is the smallest t
                if best_all < 0 or d < best_all_d:
                    best_all, best_all_d = t, d
                if t <= latest[i] and (best_in < 0 or d < best_in_d):
                    best_in, best_in_d = t, d
            out[i] = best_in if best_in >= 0 else best_all
        placed[i] = True
    return out


@_njit
def storm_clear(c0, v, t_entry, t_exit, entry, exit_, hours_per_step, clear):
    """Whether a storm starting at ``c0`` with velocity ``v`` stays farther than ``clear``
    from every entry at its entry step and every exit at its exit time."""
    n = entry.shape[0]
    for a in range(n):
        dt = t_entry[a] * hours_per_step
        x = c0[0] + v[0] * dt
        y = c0[1] + v[1] * dt
        if not math.hypot(x - entry[a, 0], y - entry[a, 1]) > clear:
            return False
    for a in range(n):
        dt = t_exit[a] * hours_per_step
        x = c0[0] + v[0] * dt
        y = c0[1] + v[1] * dt
        if not math.hypot(x - exit_[a, 0], y - exit_[a, 1]) > clear:
            return False
    return True


@_njit
def batch(rng, k, n, n_s, f, g, conflict_fraction, time_budget):
    """``k`` scenarios drawn one after the other from ``rng``, as ``k`` calls of the
    reference: :func:`plan`, then the storm tracks (per try a speed, a course, the on-route
    draw, then the fraction along the route or the two box coordinates; kept when
    :func:`storm_clear`).

    The courses' sines and cosines are libm's here, where the reference takes numpy's: every
    course used is returned with them, for the caller to check against numpy (and to redo
    the batch the reference's way where one differs). ``f`` as :func:`plan`'s; ``g``:
    (speed low, speed high, on-route fraction, storm buffer, separation, hours per step).

    Returns (the first scenario without routes or -1, entry [k, n, 2], exit, entry steps
    [k, n], storm centres [k, n_s, 2], velocities, semi-major [k, n_s], semi-minor, angles,
    courses, their sines and cosines [number of storm tries], that number).
    """
    entry = np.empty((k, n, 2))
    exit_ = np.empty((k, n, 2))
    steps = np.empty((k, n), np.int64)
    centers = np.empty((k, n_s, 2))
    vel = np.empty((k, n_s, 2))
    semi_a = np.empty((k, n_s))
    semi_b = np.empty((k, n_s))
    angle = np.empty((k, n_s))
    courses = np.empty(k * n_s * 50)
    sines = np.empty(k * n_s * 50)
    cosines = np.empty(k * n_s * 50)
    m = 0
    step = f[4]
    s_lo, s_hi, on_route, buffer, sep, hps = g[0], g[1], g[2], g[3], g[4], g[5]
    w, h = f[0], f[1]
    c0 = np.empty(2)
    v = np.empty(2)
    for e in range(k):
        failed, en, ex, length, t_entry, sa, sb, ang, targets = plan(
            rng, n, n_s, f, conflict_fraction, time_budget
        )
        if failed >= 0:
            return (
                e,
                entry,
                exit_,
                steps,
                centers,
                vel,
                semi_a,
                semi_b,
                angle,
                courses,
                sines,
                cosines,
                m,
            )
        t_exit = t_entry + length / step
        for s in range(n_s):
            clear = sa[s] + buffer + sep  # the reference's order of additions
            for _ in range(50):
                speed = rng.uniform(s_lo, s_hi)
                course = rng.uniform(0, 2 * np.pi)
                sn, cs = math.sin(course), math.cos(course)
                courses[m], sines[m], cosines[m] = course, sn, cs
                m += 1
                v[0], v[1] = speed * sn, speed * cs
                if rng.random() < on_route:
                    a = targets[s % n]
                    fr = rng.uniform(0.35, 0.65)
                    t_meet = t_entry[a] + fr * length[a] / step
                    for d in range(2):
                        meet = en[a, d] + fr * (ex[a, d] - en[a, d])
                        c0[d] = meet - v[d] * t_meet * hps
                else:  # rng.uniform([0, 0], [w, h])
                    c0[0] = rng.uniform(0.0, w)
                    c0[1] = rng.uniform(0.0, h)
                if storm_clear(c0, v, t_entry, t_exit, en, ex, hps, clear):
                    break
            centers[e, s, 0], centers[e, s, 1] = c0[0], c0[1]
            vel[e, s, 0], vel[e, s, 1] = v[0], v[1]
        entry[e] = en
        exit_[e] = ex
        steps[e] = t_entry
        semi_a[e] = sa
        semi_b[e] = sb
        angle[e] = ang
    return -1, entry, exit_, steps, centers, vel, semi_a, semi_b, angle, courses, sines, cosines, m
