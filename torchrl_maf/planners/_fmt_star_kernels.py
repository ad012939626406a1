"""Compiled (numba) kernels of space-time FMT*: the search loop and its edge checks.

:func:`fmt_search` is the loop of :meth:`FMTStarPlanner.plan` (heap, lazy best-parent
choice, collision checks, tree update) in one compiled call. It follows the batched numpy
formulation it replaced operation by operation, so that plans stay the same bit for bit:

* every unvisited neighbour ``x`` of the expanded node picks its best open parent against
  the open set *before* any of them joins it (numpy chose all of them in one batch);
* ties go to the first neighbour in table order (``argmin``) and the heap orders nodes by
  ``(cost, node)``, as ``heapq`` did with its tuples; each node is pushed once, so the keys
  are unique and the pop order does not depend on the heap's layout;
* the float expressions are numpy's, in its order (no fused multiply-adds: numba does not
  contract ``a * b + c`` without ``fastmath``), so the same edges come out free.

Kernels are compiled on first use and cached next to this file (``cache=True``); where no
cache location is writable they compile in memory instead (a few seconds per process).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["fmt_search", "edge_free"]


def _njit(fn):
    """``njit(cache=True)``, or uncached where numba finds no writable cache location (it
    raises at decoration then)."""
    try:
        return njit(cache=True, nogil=True)(fn)
    except RuntimeError:
        return njit(cache=False, nogil=True)(fn)


@_njit
def edge_free(
    ax,
    ay,
    bx,
    by,
    ta,
    tb,
    dinx,
    diny,
    goal,
    exit_r,
    cos_turn,
    horizon,
    s_c,
    s_v,
    s_ag,
    s_bg,
    s_sin,
    s_cos,
    t_now,
    update_steps,
    others,
    t_others0,
    sep2,
):
    """Whether the edge ``a -> b``, flown from step ``ta`` to ``tb`` (floats), is free.

    Args:
        ax, ay, bx, by: the edge's ends (NM).
        ta, tb: steps at its ends.
        dinx, diny: unit direction the parent was entered with (the turn limit).
        goal: [2] the exit; points within ``exit_r`` of it are not checked (the simulator
            takes the aircraft out there).
        cos_turn: cosine of the largest turn between edges (< -1.5: no limit).
        horizon: the last step a node may be reached at.
        s_c, s_v: [S, 2] storm centres at ``t_now`` and velocities (NM per step).
        s_ag, s_bg: [S] semi-axes grown by the buffer and margin.
        s_sin, s_cos: [S] sine and cosine of the major axes' bearings.
        t_now, update_steps: the forecast's step and the cells' jump period.
        others: [M, T, 2] planned positions of other aircraft from step ``t_others0`` (NaN
            where not flying).
        sep2: squared separation (with margin).
    """
    if not tb <= horizon:
        return False
    sx = bx - ax
    sy = by - ay
    length = np.hypot(sx, sy)
    if cos_turn > -1.5:
        cos = (dinx * sx + diny * sy) / max(length, 1e-9)
        if not cos >= cos_turn - 1e-9:
            return False
    lo = np.int64(math.floor(ta)) + 1
    hi = np.int64(math.floor(tb))
    if hi < lo:
        return True
    dt_span = max(tb - ta, 1e-9)
    n_s = s_c.shape[0]
    n_o = others.shape[0]
    n_t = others.shape[1]
    t_base = t_now - t_now % update_steps
    for tau in range(lo, hi + 1):
        frac = (tau - ta) / dt_span
        px = ax + frac * sx
        py = ay + frac * sy
        if np.hypot(px - goal[0], py - goal[1]) < exit_r:
            continue
        dt = np.float64((tau - tau % update_steps) - t_base)
        for s in range(n_s):
            vx = px - (s_c[s, 0] + s_v[s, 0] * dt)
            vy = py - (s_c[s, 1] + s_v[s, 1] * dt)
            along = vx * s_sin[s] + vy * s_cos[s]
            across = -vx * s_cos[s] + vy * s_sin[s]
            qa = along / s_ag[s]
            qb = across / s_bg[s]
            if qa * qa + qb * qb < 1.0:
                return False
        idx = tau - t_others0
        if 0 <= idx < n_t:
            for m in range(n_o):
                ox = others[m, idx, 0] - px
                oy = others[m, idx, 1] - py
                if ox * ox + oy * oy < sep2:  # False for NaN: that aircraft is not flying
                    return False
    return True


@_njit
def _less(ca, na, cb, nb):
    """``(ca, na) < (cb, nb)``: Python's tuple order, as ``heapq`` compared its entries."""
    return ca < cb or (ca == cb and na < nb)


@_njit
def _push(hc, hn, size, c, node):
    i = size
    hc[i] = c
    hn[i] = node
    while i > 0:
        p = (i - 1) >> 1
        if _less(hc[i], hn[i], hc[p], hn[p]):
            hc[i], hc[p] = hc[p], hc[i]
            hn[i], hn[p] = hn[p], hn[i]
            i = p
        else:
            break
    return size + 1


@_njit
def _pop(hc, hn, size):
    c, node = hc[0], hn[0]
    size -= 1
    hc[0] = hc[size]
    hn[0] = hn[size]
    i = 0
    while True:
        lft = 2 * i + 1
        if lft >= size:
            break
        best = lft
        rgt = lft + 1
        if rgt < size and _less(hc[rgt], hn[rgt], hc[lft], hn[lft]):
            best = rgt
        if _less(hc[best], hn[best], hc[i], hn[i]):
            hc[i], hc[best] = hc[best], hc[i]
            hn[i], hn[best] = hn[best], hn[i]
            i = best
        else:
            break
    return c, node, size


@_njit
def fmt_search(
    P,
    nbr,
    ndist,
    start,
    goal_node,
    sin_h,
    cos_h,
    t0,
    step_nm,
    goal,
    exit_r,
    cos_turn,
    horizon,
    s_c,
    s_v,
    s_ag,
    s_bg,
    s_sin,
    s_cos,
    t_now,
    update_steps,
    others,
    t_others0,
    sep2,
):
    """FMT*'s main loop from ``start`` until ``goal_node`` is popped or the open set empties.

    Args:
        P: [n, 2] node positions (samples, then start and goal).
        nbr: [n, W] neighbour table (-1 padding; symmetric).
        ndist: [n, W] distance to each neighbour (inf on padding).
        start, goal_node: node indices.
        sin_h, cos_h: the current heading's unit vector (x east, y north).
        t0, step_nm: the start step and NM flown per step.
        goal, exit_r, cos_turn, horizon, s_c, s_v, s_ag, s_bg, s_sin, s_cos, t_now,
            update_steps, others, t_others0, sep2: :func:`edge_free`'s.

    Returns:
        ``(cost, parent, success, expanded)``: [n] costs-to-come (inf: not reached),
        [n] parents (-1: none), whether the goal was reached, nodes expanded.
    """
    n = P.shape[0]
    W = nbr.shape[1]
    cost = np.full(n, np.inf)
    parent = np.full(n, -1, np.int64)
    din = np.zeros((n, 2))
    state = np.zeros(n, np.int8)  # 0 unvisited, 1 open, 2 closed
    hc = np.empty(n + 1)
    hn = np.empty(n + 1, np.int64)
    xs = np.empty(W, np.int64)
    ys = np.empty(W, np.int64)
    cs = np.empty(W)
    cost[start] = 0.0
    din[start, 0] = sin_h
    din[start, 1] = cos_h
    state[start] = 1
    size = _push(hc, hn, 0, 0.0, start)
    expanded = 0
    success = False
    while size > 0:
        _, z, size = _pop(hc, hn, size)
        if state[z] != 1:
            continue
        if z == goal_node:
            success = True
            break
        expanded += 1
        # every unvisited neighbour's best open parent, before any of them opens
        m = 0
        for col in range(W):
            x = nbr[z, col]
            if x < 0 or state[x] != 0:
                continue
            best = np.inf
            by = nbr[x, 0] if nbr[x, 0] >= 0 else 0  # argmin of an all-inf row: column 0
            for c2 in range(W):
                y = nbr[x, c2]
                if y >= 0 and state[y] == 1:
                    c = cost[y] + ndist[x, c2]
                    if c < best:
                        best = c
                        by = y
            xs[m] = x
            ys[m] = by
            cs[m] = best
            m += 1
        free = np.zeros(m, np.bool_)
        for i in range(m):
            x, y = xs[i], ys[i]
            free[i] = edge_free(
                P[y, 0],
                P[y, 1],
                P[x, 0],
                P[x, 1],
                t0 + cost[y] / step_nm,
                t0 + cs[i] / step_nm,
                din[y, 0],
                din[y, 1],
                goal,
                exit_r,
                cos_turn,
                horizon,
                s_c,
                s_v,
                s_ag,
                s_bg,
                s_sin,
                s_cos,
                t_now,
                update_steps,
                others,
                t_others0,
                sep2,
            )
        for i in range(m):
            if free[i]:
                x, y = xs[i], ys[i]
                cost[x] = cs[i]
                parent[x] = y
                sx = P[x, 0] - P[y, 0]
                sy = P[x, 1] - P[y, 1]
                d = max(np.hypot(sx, sy), 1e-9)
                din[x, 0] = sx / d
                din[x, 1] = sy / d
                state[x] = 1
                size = _push(hc, hn, size, cs[i], x)
        state[z] = 2
    return cost, parent, success, expanded
