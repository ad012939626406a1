"""Compiled (numba) kernels of the simulator's hot paths: step, storm distances, observation,
probes and action mask.

Each kernel loops over (env, aircraft) and, inside, over the other aircraft, the storms and
the sample headings, so nothing of size [E, N, N] or [pairs, headings] is ever built; the
numpy implementation in :mod:`.sim` stays the reference (``STORM_AIRSPACE_KERNELS=numpy``).

The kernels follow the numpy code operation by operation, rounding included, so that the
two paths agree: the mask's float32 closest-approach terms are rounded where numpy rounds
them, and the small matrix products numpy hands to BLAS (a chain of fused multiply-adds
from zero, in the order of the inner dimension, in OpenBLAS's kernels) are written as the
same chain of :func:`fma`. Masks and outcomes then come out identical, and floats within a
few units in the last place (numpy's and libm's transcendentals may differ by one).

Kernels are compiled on first use and cached next to this file (``cache=True``); where that
folder is not writable numba uses its user-wide cache, and where no cache location exists
at all the kernels compile in memory (a few seconds per process) instead of failing.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types
from numba.extending import intrinsic

__all__ = [
    "fma",
    "storm_distance",
    "step",
    "probes",
    "action_mask",
    "observe",
]


def _njit(fn):
    """``njit(cache=True)``, or uncached where numba finds no writable cache location (a
    read-only install without a writable home): numba raises at decoration then."""
    try:
        return njit(cache=True, nogil=True)(fn)
    except RuntimeError:
        return njit(cache=False, nogil=True)(fn)


@intrinsic
def fma(typingctx, a, b, c):
    """``a * b + c`` with one rounding (LLVM's ``llvm.fma``), for float32 or float64."""
    if not (isinstance(a, types.Float) and a == b == c):
        return None

    def codegen(context, builder, signature, args):
        return builder.fma(*args)

    return a(a, b, c), codegen


F32 = np.float32


@_njit
def _active_list(active, e, idx):
    """idx[:n] = the active aircraft of env ``e`` in increasing order; returns n. Pair loops
    run over this list: at large N most aircraft wait or are done, and testing each one's
    flag in the inner loop is an unpredictable branch."""
    n = 0
    for j in range(active.shape[1]):
        if active[e, j]:
            idx[n] = j
            n += 1
    return n


# ---------------------------------------------------------------------- storm distances
@_njit
def _ellipse_block(px, py, a, b, iters, buf, out):
    """geometry.ellipse_distance of the points ``(px, py)`` (|q| in the ellipse frame) to
    ellipses of semi-axes ``a >= b``: Chatfield's trig-free iteration, the same operations
    in the same order. The iteration is the outer loop and the points the inner, branch-free
    one, so that LLVM vectorises it; ``buf`` is a [6, P] scratch array."""
    P = px.shape[0]
    tx, ty, ca, cb, ia, ib = buf[0], buf[1], buf[2], buf[3], buf[4], buf[5]
    for p in range(P):
        tx[p] = 0.70710678
        ty[p] = 0.70710678
        a2b2 = a[p] * a[p] - b[p] * b[p]
        ca[p], cb[p] = a2b2 / a[p], a2b2 / b[p]
        ia[p], ib[p] = 1.0 / a[p], 1.0 / b[p]
    for _ in range(iters):
        for p in range(P):
            ap, bp, x, y, u, v = a[p], b[p], px[p], py[p], tx[p], ty[p]
            ex = u * u * u * ca[p]
            ey = v * v * v * -cb[p]
            rx = u * ap - ex
            ry = v * bp - ey
            qx = x - ex
            qy = y - ey
            r = math.sqrt(rx * rx + ry * ry) / max(math.sqrt(qx * qx + qy * qy), 1e-12)
            u = min(max((qx * r + ex) * ia[p], 0.0), 1.0)
            v = min(max((qy * r + ey) * ib[p], 0.0), 1.0)
            n = max(math.sqrt(u * u + v * v), 1e-12)
            tx[p] = u / n
            ty[p] = v / n
    for p in range(P):
        ap, bp, x, y = a[p], b[p], px[p], py[p]
        rx = x - tx[p] * ap
        ry = y - ty[p] * bp
        ua, ub = x / ap, y / bp
        d = math.sqrt(rx * rx + ry * ry)
        out[p] = 0.0 if ua * ua + ub * ub <= 1.0 else d


@_njit
def _storm_distances(pos, centre, sn, cs, s_a, s_b, iters, out):
    """out [E, N, S] = distance of every aircraft to every storm ellipse: the points of all
    scenarios in one flat block, so that the vectorised iteration runs over long loops."""
    E, N, S = pos.shape[0], pos.shape[1], centre.shape[1]
    P = E * N * S
    buf = np.empty((11, P))
    px, py, a, b, d = buf[0], buf[1], buf[2], buf[3], buf[4]
    p = 0
    for e in range(E):
        for i in range(N):
            x, y = pos[e, i, 0], pos[e, i, 1]
            for s in range(S):
                rx = x - centre[e, s, 0]
                ry = y - centre[e, s, 1]
                px[p] = abs(rx * sn[e, s] + ry * cs[e, s])
                py[p] = abs(ry * sn[e, s] - rx * cs[e, s])
                a[p] = s_a[e, s]
                b[p] = s_b[e, s]
                p += 1
    _ellipse_block(px, py, a, b, iters, buf[5:], d)
    p = 0
    for e in range(E):
        for i in range(N):
            for s in range(S):
                out[e, i, s] = d[p]
                p += 1


@_njit
def storm_distance(pos, centre, s_ang, s_a, s_b, iters):
    """[E, N, S] distance (NM) of positions ``pos`` [E, N, 2] to the storm ellipses (0 inside).

    Args:
        pos: aircraft positions [E, N, 2].
        centre: storm centres [E, S, 2].
        s_ang: major-axis bearings [E, S] (rad).
        s_a: semi-major axes [E, S].
        s_b: semi-minor axes [E, S].
        iters: Chatfield iterations (4 in the simulator).
    """
    out = np.empty((pos.shape[0], pos.shape[1], centre.shape[1]))
    _storm_distances(pos, centre, np.sin(s_ang), np.cos(s_ang), s_a, s_b, iters, out)
    return out


# ---------------------------------------------------------------------- step
@_njit
def step(
    a,
    noise,
    params,
    hdg_old,
    hdg,
    pos,
    flown,
    hchg,
    t,
    entry_step,
    active,
    outcome_old,
    outcome,
    fv_old,
    fv,
    ended,
    exit_,
    s_c0,
    s_v,
    s_a,
    s_b,
    s_ang,
    storm_dist,
    reward,
    cost,
):
    """One :meth:`AirspaceSim.step` after the action checks, in the numpy step's order.

    ``a`` [E, N] is the clipped action and ``noise`` [E, N] the standard normals of the
    displacement noise (empty when ``sigma`` is 0). ``hdg``, ``outcome``, ``fv``
    (first violation), ``ended``, ``storm_dist``, ``reward`` and ``cost`` are fresh output
    arrays; ``pos``, ``flown``, ``hchg``, ``t`` and ``active`` are updated in place, as the
    numpy step does. ``params`` holds, in order: sigma, turn (rad per unit action), step
    length, max turn (deg), storm update steps, separation squared, storm buffer, exit
    radius, box width, box height, episode steps, the five reward weights, terminate on
    violation (0/1) and the ellipse iterations.
    """
    sigma, turn, V, max_turn_deg = params[0], params[1], params[2], params[3]
    upd = np.int64(params[4])
    sep2, buf, exit_r, w, h = params[5], params[6], params[7], params[8], params[9]
    ep_steps = np.int64(params[10])
    wd, wh, ws, wc, wx = params[11], params[12], params[13], params[14], params[15]
    terminate = params[16] != 0.0
    iters = np.int64(params[17])
    E, N, S = pos.shape[0], pos.shape[1], s_c0.shape[1]
    two_pi = 2 * np.pi
    flew = np.empty((E, N), np.bool_)
    d_prev = np.empty((E, N))
    los_ac = np.empty((E, N), np.bool_)
    centre = np.empty((E, S, 2))
    sn, cs = np.sin(s_ang), np.cos(s_ang)
    aidx = np.empty(N, np.int64)
    ax, ay = np.empty(N), np.empty(N)
    # in three passes (motion and aircraft LOS, storm distances of all scenarios at once,
    # outcomes): the storm distances then run as one long vectorised block
    for e in range(E):
        for i in range(N):
            f = active[e, i]
            flew[e, i] = f
            dx, dy = exit_[e, i, 0] - pos[e, i, 0], exit_[e, i, 1] - pos[e, i, 1]
            d_prev[e, i] = math.sqrt(dx * dx + dy * dy)
            dh = a[e, i] * turn if f else 0.0
            hd = (hdg_old[e, i] + dh) % two_pi
            hdg[e, i] = hd
            st = V
            if sigma > 0:
                st = st * (1.0 + sigma * noise[e, i])
            if not f:
                st = 0.0
            pos[e, i, 0] += st * math.sin(hd)
            pos[e, i, 1] += st * math.cos(hd)
            flown[e, i] += abs(st)
            if f and abs(a[e, i]) * max_turn_deg >= 1.0:
                hchg[e, i] += 1
        t[e] += 1
        te = t[e]
        for i in range(N):
            if entry_step[e, i] == te and outcome_old[e, i] == 0 and not active[e, i]:
                active[e, i] = True
        # losses of separation among the active aircraft: positions contiguous and a
        # branch-free any() over the pairs, which vectorises (a test per pair mispredicts)
        na = _active_list(active, e, aidx)
        for m in range(na):
            ax[m] = pos[e, aidx[m], 0]
            ay[m] = pos[e, aidx[m], 1]
        for i in range(N):
            hit = False
            if active[e, i]:
                x, y = pos[e, i, 0], pos[e, i, 1]
                for m in range(na):
                    dx = ax[m] - x
                    dy = ay[m] - y
                    hit |= (dx * dx + dy * dy < sep2) & (aidx[m] != i)
            los_ac[e, i] = hit
        t_upd = np.float64(te - te % upd)
        for s in range(S):
            centre[e, s, 0] = s_c0[e, s, 0] + s_v[e, s, 0] * t_upd
            centre[e, s, 1] = s_c0[e, s, 1] + s_v[e, s, 1] * t_upd
    _storm_distances(pos, centre, sn, cs, s_a, s_b, iters, storm_dist)
    for e in range(E):
        at_cap = t[e] >= ep_steps
        for i in range(N):
            act = active[e, i]
            lac = los_ac[e, i]
            lst = False
            if act and not lac:
                for s in range(S):
                    if storm_dist[e, i, s] < buf:
                        lst = True
                        break
            x, y = pos[e, i, 0], pos[e, i, 1]
            dx, dy = exit_[e, i, 0] - x, exit_[e, i, 1] - y
            d_now = math.sqrt(dx * dx + dy * dy)
            reached = act and d_now < exit_r and not lac and not lst
            outside = x < 0 or x > w or y < 0 or y > h
            left = act and outside and not reached and not lac and not lst
            if flew[e, i]:
                progress = d_prev[e, i] - d_now
                r_dist = min(max(0.5 * (1.0 - progress / V), 0.0), 1.0)
                r = wd * r_dist + wh * abs(a[e, i])
                r = r + ws * (1.0 if lac else 0.0)
                r = r + wc * (1.0 if lst else 0.0)
                reward[e, i] = r + wx * (1.0 if reached else 0.0)
            else:
                reward[e, i] = 0.0
            cost[e, i] = 1.0 if (lac or lst) else 0.0
            viol = 2 if lac else (3 if lst else 0)
            f_v = fv_old[e, i]
            if f_v == 0 and viol != 0:
                f_v = viol
            fv[e, i] = f_v
            end = 0
            if left:
                end = 4
            if reached:
                end = 1
            if terminate and viol != 0:
                end = viol
            if at_cap and outcome_old[e, i] == 0 and end == 0:
                end = 5
            if not terminate and end != 0 and f_v != 0:
                end = f_v
            done = end != 0
            ended[e, i] = done
            outcome[e, i] = end if done else outcome_old[e, i]
            if done:
                active[e, i] = False


# ---------------------------------------------------------------------- probes
@_njit
def _probe_env(
    e,
    pos,
    active,
    centre,
    s_a,
    s_b,
    sn,
    cs,
    probe_u,
    probe_quad,
    box,
    pr,
    sep,
    g,
    w,
    h,
    out,
    eo,
    ka,
    nsel,
    nval,
    ncnt,
):
    """out[eo] = probe distances (NM) [N, B] of the aircraft of env ``e``, as
    AirspaceSim.probes (numpy); where ``ka`` > 0 also the ``ka`` nearest other active
    aircraft of each: ``nsel``/``nval`` [N, ka] their indices and squared distances in
    increasing order (first index among ties), ``ncnt`` [N] how many.

    One call per env, whole arrays and indices: a call or an array view per aircraft would
    cost atomic reference-count updates of every array argument, more than the work at
    small N.
    """
    N, B = pos.shape[1], probe_u.shape[0]
    r2 = sep * sep
    lim = (pr + sep) ** 2
    aidx = np.empty(N, np.int64)
    na = _active_list(active, e, aidx)
    # the active aircraft's positions, contiguous: the distance loop below then vectorises
    ax, ay, d2s = np.empty(na), np.empty(na), np.empty(na)
    near = np.empty(na, np.int64)
    cv = np.empty(na)
    # one aircraft's probes accumulate in a small array of their own and the probe directions
    # are contiguous: the probe loops then vectorise (read-modify-writes of ``out`` did not)
    acc = np.empty(B)
    ux, uy = probe_u[:, 0].copy(), probe_u[:, 1].copy()
    for m in range(na):
        ax[m] = pos[e, aidx[m], 0]
        ay[m] = pos[e, aidx[m], 1]
    for i in range(N):
        x, y = pos[e, i, 0], pos[e, i, 1]
        wx_, wy_ = w - x, h - y
        for b in range(B):
            # the box probe as the numpy path's product (wall, x, 1) . (1/u+, 1/u-, never)
            tx = fma(1.0, box[0, 2, b], fma(x, box[0, 1, b], wx_ * box[0, 0, b]))
            ty = fma(1.0, box[1, 2, b], fma(y, box[1, 1, b], wy_ * box[1, 0, b]))
            acc[b] = min(max(min(tx, ty), 0.0), pr)
        # each pair's squared distance once, branch-free (vectorised), then the few within a
        # probe's reach compacted in increasing j: the probe and nearest-aircraft loops visit
        # those alone, in the old order (a test on every pair mispredicts often)
        for m in range(na):
            Dx = ax[m] - x
            Dy = ay[m] - y
            d2s[m] = Dx * Dx + Dy * Dy
        nn = 0
        for m in range(na):
            near[nn] = m
            nn += d2s[m] < lim
        for c in range(nn):
            m = near[c]
            if aidx[m] == i:
                continue
            Dx = ax[m] - x
            Dy = ay[m] - y
            d2 = d2s[m]
            for b in range(B):  # branch-free: vectorised
                proj = fma(Dy, uy[b], Dx * ux[b])
                miss2 = d2 - proj * proj
                half = math.sqrt(max(r2 - miss2, 0.0))
                hit = (miss2 <= r2) & (proj + half >= 0.0)
                acc[b] = min(acc[b], max(proj - half, 0.0) if hit else np.inf)
        if ka > 0:
            # the ka smallest (d2, j): among those within reach when there are ka of them (all
            # others are farther; self counts as infinitely far), else an insertion over all
            # (_insert, written out: a call with array arguments costs reference-count
            # updates); first index among ties either way
            within = 0
            for c in range(nn):
                m = near[c]
                own = aidx[m] == i
                cv[c] = np.inf if own else d2s[m]
                within += not own
            if within >= ka:
                for k in range(ka):  # the k-th: the first smallest left, branch-free
                    best, bc = np.inf, 0
                    for c in range(nn):
                        lt = cv[c] < best
                        best = cv[c] if lt else best
                        bc = c if lt else bc
                    nsel[i, k] = aidx[near[bc]]
                    nval[i, k] = best
                    cv[bc] = np.inf
                n = ka
            else:
                n = 0
                for m in range(na):
                    j = aidx[m]
                    v = d2s[m]
                    if j == i or (n == ka and not v < nval[i, ka - 1]):
                        continue
                    p = n if n < ka else ka - 1
                    while p > 0 and v < nval[i, p - 1]:
                        nval[i, p] = nval[i, p - 1]
                        nsel[i, p] = nsel[i, p - 1]
                        p -= 1
                    nval[i, p] = v
                    nsel[i, p] = j
                    n = min(n + 1, ka)
            ncnt[i] = n
        for s in range(centre.shape[1]):
            rx = x - centre[e, s, 0]
            ry = y - centre[e, s, 1]
            reach = pr + s_a[e, s] + g
            if not rx * rx + ry * ry < reach * reach:
                continue
            sne, cse = sn[e, s], cs[e, s]
            qx = rx * sne + ry * cse
            qy = ry * sne - rx * cse
            isa, isb = 1.0 / (s_a[e, s] + g), 1.0 / (s_b[e, s] + g)
            Q0, Q1 = qx * isa, qy * isb
            qa, qb = Q0 * isa, Q1 * isb
            L0, L1 = qa * sne - qb * cse, qa * cse + qb * sne
            g0, g1 = isa * isa, isb * isb
            G0 = g0 * sne * sne + g1 * cse * cse
            G1 = 2.0 * (g0 - g1) * sne * cse
            G2 = g0 * cse * cse + g1 * sne * sne
            c = Q0 * Q0 + Q1 * Q1 - 1.0
            if c <= 0.0:  # inside the grown ellipse: every probe is 0
                for b in range(B):
                    acc[b] = 0.0
                continue
            for b in range(B):
                # first s >= 0 with |Q + s W(u)| = 1 (ray_ellipse)
                aa = max(
                    fma(G2, probe_quad[2, b], fma(G1, probe_quad[1, b], G0 * probe_quad[0, b])),
                    1e-12,
                )
                bb = fma(L1, uy[b], L0 * ux[b])
                disc = bb * bb - aa * c
                v = -(math.sqrt(max(disc, 0.0)) + bb) / aa
                acc[b] = min(acc[b], v if (disc >= 0.0) & (v >= 0.0) else np.inf)
        for b in range(B):
            out[eo, i, b] = min(acc[b], pr)


@_njit
def probes(pos, active, centre, s_a, s_b, s_ang, probe_u, probe_quad, box, pr, sep, g, w, h):
    """[E, N, B] probe distances (NM), as :meth:`AirspaceSim.probes`."""
    E, N, B = pos.shape[0], pos.shape[1], probe_u.shape[0]
    out = np.empty((E, N, B))
    sn, cs = np.sin(s_ang), np.cos(s_ang)
    nsel, nval, ncnt = np.empty((0, 0), np.int64), np.empty((0, 0)), np.empty(0, np.int64)
    for e in range(E):
        _probe_env(
            e,
            pos,
            active,
            centre,
            s_a,
            s_b,
            sn,
            cs,
            probe_u,
            probe_quad,
            box,
            pr,
            sep,
            g,
            w,
            h,
            out,
            e,
            0,
            nsel,
            nval,
            ncnt,
        )
    return out


# ---------------------------------------------------------------------- action mask
@_njit
def _closest_below(dd, dv, vr2, thr2, t_max):
    """Float32 AirspaceSim._closest_below of one pair and heading, in numpy's order."""
    ts = -(dv / max(vr2, F32(1e-12)))
    ts = min(max(ts, F32(1.0)), t_max)
    f = ts * vr2
    f = f + dv
    f = f + dv
    f = f * ts
    f = f + dd
    return f < thr2


@_njit
def _exit_horizon(pos, exit_, mask_u, V, r, T0, outcome, out):
    """out [E, N, K] = AirspaceSim._exit_horizon (float32) of the alive aircraft (outcome 0:
    the mask reads no other row); returns the maximum over all aircraft, as numpy's."""
    E, N, K = pos.shape[0], pos.shape[1], mask_u.shape[0]
    rin2 = (0.8 * r) ** 2
    top = F32(-np.inf)
    # the alive rows first; every entry is at most T0, so the others can raise a top below T0
    # only (rare: a heading away from the exit gives T0), and only then are they computed
    for alive in (True, False):
        if not alive and top >= F32(T0):
            break
        for e in range(E):
            for i in range(N):
                if (outcome[e, i] == 0) != alive:
                    continue
                rx = exit_[e, i, 0] - pos[e, i, 0]
                ry = exit_[e, i, 1] - pos[e, i, 1]
                rr = rx * rx + ry * ry
                for k in range(K):
                    along = fma(ry, mask_u[k, 1], rx * mask_u[k, 0])
                    perp2 = rr - along * along
                    v = T0
                    if along > 0 and perp2 < rin2:
                        t_in = (along - math.sqrt(max(r * r - perp2, 0.0))) / V
                        v = min(max(np.ceil(t_in), 1.0), T0)
                    v32 = F32(v)
                    out[e, i, k] = v32
                    top = max(top, v32)
    return top


@_njit
def action_mask(
    pos,
    hdg,
    exit_,
    active,
    outcome,
    centre,
    s_v,
    s_a,
    s_b,
    s_ang,
    mask_u,
    lin,
    poly,
    probe_deg,
    fp,
    ip,
):
    """[E, N, B] float32 action mask, as :meth:`AirspaceSim.action_mask` (numpy).

    ``fp`` holds V, probe range, R (separation + margin), grow (buffer + margin), box width,
    box height, boundary on (0/1), boundary look-ahead (NM), T0 (probe range / step), the
    exit radius and the desired-bin buffer (deg); ``ip`` the bins B, whether the look-ahead
    stops at the exit (0/1) and the fallback levels.

    Per aircraft and level, the tests of AirspaceSim._unsafe_bins with look-ahead
    ``min(horizon[e, i], cap)`` (float32 steps per sample heading), pruning horizon ``T``
    and boundary look-ahead scaled by ``scale``. The row code sits in the loop itself, and
    arrays are indexed, never sliced: a call or a view per aircraft costs atomic
    reference-count updates of its array arguments, more than the work at small N.
    """
    E, N, K = pos.shape[0], pos.shape[1], mask_u.shape[0]
    B, stop_at_exit, levels = ip[0], ip[1] != 0, ip[2]
    V, pr, R, grow = fp[0], fp[1], fp[2], fp[3]
    w, h, boundary, boundary_nm = fp[4], fp[5], fp[6] != 0.0, fp[7]
    T0, exit_r, desired = fp[8], fp[9], fp[10]
    M = K // B
    horizon = np.empty((E, N, K), np.float32)
    if stop_at_exit:
        top = _exit_horizon(pos, exit_, mask_u, V, exit_r, T0, outcome, horizon)
    else:
        top = F32(T0)
        horizon[:] = top
    T_all = np.float64(top)
    out = np.empty((E, N, B), np.float32)
    sn, cs = np.sin(s_ang), np.cos(s_ang)
    vxs, vys, ax, ay = np.empty(N), np.empty(N), np.empty(N), np.empty(N)
    d2s = np.empty(N)
    near = np.empty(N, np.int64)
    cand = np.empty(N, np.int64)
    bad = np.empty(K, np.bool_)
    bd, bfar = np.empty(K), np.empty(K, np.bool_)
    vr2s = np.empty((N, K), np.float32)
    unsafe = np.empty(B, np.bool_)
    thr2 = F32(R * R)
    one = F32(1.0)
    VV = V * V
    far2 = (0.5 * pr) ** 2
    aidx = np.empty(N, np.int64)
    for e in range(E):
        na = _active_list(active, e, aidx)
        for m in range(na):  # contiguous, in the order of the active list
            j = aidx[m]
            ax[m] = pos[e, j, 0]
            ay[m] = pos[e, j, 1]
            vxs[m] = V * math.sin(hdg[e, j])
            vys[m] = V * math.cos(hdg[e, j])
            # |v_j - V u_k|^2 of every heading, a term of j alone
            P0, P1, P2 = F32(vxs[m] * vxs[m] + vys[m] * vys[m] + VV), F32(vxs[m]), F32(vys[m])
            for k in range(K):
                vr2s[m, k] = fma(P2, lin[5, k], fma(P1, lin[4, k], P0 * lin[3, k]))
        for i in range(N):
            for b in range(B):
                unsafe[b] = False
            x, y = pos[e, i, 0], pos[e, i, 1]
            level, cap, T, scale = 0, F32(np.inf), T_all, 1.0
            edge = min(min(x, w - x), min(y, h - y))
            if boundary and edge < boundary_nm and outcome[e, i] == 0:
                # the rays to the box, once per aircraft: the fallback levels below only
                # shorten the look-ahead (``scale * boundary_nm``, at most ``boundary_nm``)
                ex, ey = exit_[e, i, 0], exit_[e, i, 1]
                for k in range(K):  # ray_box, branch-free (vectorised): selects, not branches
                    ux, uy = mask_u[k, 0], mask_u[k, 1]
                    tx = (w - x if ux > 0.0 else -x) / ux
                    tx = tx if abs(ux) > 1e-12 else np.inf
                    ty = (h - y if uy > 0.0 else -y) / uy
                    ty = ty if abs(uy) > 1e-12 else np.inf
                    d = max(min(tx, ty), 0.0)
                    fx = x + d * ux - ex
                    fy = y + d * uy - ey
                    bd[k] = d
                    bfar[k] = fx * fx + fy * fy > far2
            while outcome[e, i] == 0:  # alive: flying or waiting for its entry step
                for k in range(K):
                    bad[k] = False
                # aircraft-aircraft: closest approach of straight lines in [1, hz] steps
                lim = (pr + R + V * T) ** 2
                skip2 = R * R + 1.0 + 1e-5 * lim
                # the pairs in reach at the first level (``lim`` only shrinks with T): each
                # one's squared distance branch-free (vectorised), then compacted in increasing
                # j, so that no level tests every pair (a test per pair mispredicts often)
                if level == 0:
                    for m in range(na):
                        Dx = ax[m] - x
                        Dy = ay[m] - y
                        d2s[m] = Dx * Dx + Dy * Dy
                    nr = 0
                    for m in range(na):
                        near[nr] = m
                        nr += (d2s[m] < lim) & (aidx[m] != i)
                # of those, the ones that need the heading loop: a pair is skipped when out of
                # reach or when the skip below cannot change the result: the distance at step
                # t is at least g(t) = |D + t v_j| - t V, non-increasing in t (both fly at V),
                # so g(T) bounds it on [1, T] for every heading; skip when g(T)^2 clears R^2 by
                # more than the float32 test's rounding (a few 1e-7 of its terms, each below
                # ``lim``)
                # g(T)^2 < skip2 (or g(T) <= 0) is |D + T v_j| < T V + sqrt(skip2): tested
                # squared, without a root per pair, with a relative margin of 1e-9 that keeps
                # every pair the rounded test kept (its error is a few 1e-16)
                nc = 0
                hi = T * V + math.sqrt(skip2)
                hi2 = hi * hi * (1.0 + 1e-9)
                for r in range(nr):
                    m = near[r]
                    gx, gy = ax[m] - x + T * vxs[m], ay[m] - y + T * vys[m]
                    cand[nc] = m
                    nc += (d2s[m] < lim) & (gx * gx + gy * gy < hi2)
                for c in range(nc):
                    m = cand[c]
                    Dx = ax[m] - x
                    Dy = ay[m] - y
                    d2 = d2s[m]
                    vx, vy = vxs[m], vys[m]
                    F0, F1, F2 = F32(Dx * vx + Dy * vy), F32(Dx), F32(Dy)
                    dd = F32(d2)
                    # branch-free over the headings, so that LLVM vectorises the loop
                    for k in range(K):
                        dv = fma(F2, lin[2, k], fma(F1, lin[1, k], F0 * lin[0, k]))
                        bad[k] |= _closest_below(
                            dd, dv, vr2s[m, k], thr2, min(horizon[e, i, k], cap)
                        )
                # aircraft-storm: closest approach to the grown ellipse, in its unit-circle frame
                for s in range(centre.shape[1]):
                    vsx, vsy = s_v[e, s, 0], s_v[e, s, 1]
                    reach = pr + s_a[e, s] + grow + math.sqrt(vsx * vsx + vsy * vsy) * T
                    rx = x - centre[e, s, 0]
                    ry = y - centre[e, s, 1]
                    if not rx * rx + ry * ry < reach * reach:
                        continue
                    sne, cse = sn[e, s], cs[e, s]
                    qx = rx * sne + ry * cse
                    qy = ry * sne - rx * cse
                    isa, isb = 1.0 / (s_a[e, s] + grow), 1.0 / (s_b[e, s] + grow)
                    Q0, Q1 = qx * isa, qy * isb
                    qa, qb = Q0 * isa, Q1 * isb
                    L0, L1 = qa * sne - qb * cse, qa * cse + qb * sne
                    g0, g1 = isa * isa, isb * isb
                    G0 = g0 * sne * sne + g1 * cse * cse
                    G1 = 2.0 * (g0 - g1) * sne * cse
                    G2 = g0 * cse * cse + g1 * sne * sne
                    vfx = vsx * sne + vsy * cse
                    vfy = vsy * sne - vsx * cse
                    Vs0, Vs1 = vfx * isa, vfy * isb
                    va, vb = Vs0 * isa, Vs1 * isb
                    Lv0, Lv1 = va * sne - vb * cse, va * cse + vb * sne
                    A0, A1, A2 = F32(-(Q0 * Vs0 + Q1 * Vs1)), F32(V * L0), F32(V * L1)
                    W0 = F32(Vs0 * Vs0 + Vs1 * Vs1)
                    W1, W2 = F32((-2 * V) * Lv0), F32((-2 * V) * Lv1)
                    W3, W4, W5 = F32(VV * G0), F32(VV * G1), F32(VV * G2)
                    dd = F32(Q0 * Q0 + Q1 * Q1)
                    for k in range(K):
                        qw = fma(A2, poly[2, k], fma(A1, poly[1, k], A0 * poly[0, k]))
                        ww = fma(W2, poly[2, k], fma(W1, poly[1, k], W0 * poly[0, k]))
                        ww = fma(W5, poly[5, k], fma(W4, poly[4, k], fma(W3, poly[3, k], ww)))
                        bad[k] |= _closest_below(dd, qw, ww, one, min(horizon[e, i, k], cap))
                if boundary:
                    look = scale * boundary_nm
                    if edge < look:
                        for k in range(K):
                            bad[k] |= (bd[k] < look) & bfar[k]
                for b in range(B):
                    u = False
                    for m in range(M):
                        u |= bad[b * M + m]
                    unsafe[b] = u
                # every bin unsafe: halve the look-ahead, up to ``levels`` times
                trapped = True
                for b in range(B):
                    trapped &= unsafe[b]
                if not trapped or level == levels:
                    break
                level += 1
                scale *= 0.5
                cap = F32(max(1.0, T0 * scale))
                T = np.float64(min(top, cap))
            tx = exit_[e, i, 0] - x
            ty = exit_[e, i, 1] - y
            bearing = math.atan2(tx, ty) * (180.0 / np.pi)
            if bearing < 0:
                bearing += 360.0
            for b in range(B):
                if unsafe[b]:
                    out[e, i, b] = 0.0
                else:
                    diff = abs(probe_deg[b] - bearing)
                    diff = min(diff, 360.0 - diff)
                    out[e, i, b] = 1.0 if diff <= desired else 0.5
    return out


# ---------------------------------------------------------------------- observation
@_njit
def observe(
    pos,
    hdg,
    exit_,
    active,
    outcome,
    t,
    centre,
    s_v,
    s_a,
    s_b,
    s_ang,
    storm_dist,
    probe_u,
    probe_quad,
    box,
    fp,
    ip,
    obs,
    state,
):
    """Fill ``obs`` [E, N, obs_dim] and ``state`` [E, state_dim] (float32, zeroed) as
    :meth:`AirspaceSim.observe` (numpy) does, the action mask aside.

    ``fp``: box width, box height, probe range, separation, storm buffer, step length,
    episode steps. ``ip``: offsets of the probes, storms, aircraft, time and active blocks,
    n_obs_storms, n_obs_aircraft.
    """
    E, N, S, B = pos.shape[0], pos.shape[1], centre.shape[1], probe_u.shape[0]
    w, h, pr, sep, buf, V, ep = fp[0], fp[1], fp[2], fp[3], fp[4], fp[5], fp[6]
    o_pr, o_st, o_ac, o_t, o_act, n_st, n_ac = ip[0], ip[1], ip[2], ip[3], ip[4], ip[5], ip[6]
    L = max(w, h)
    sc = 100.0
    ks = min(n_st, S)
    ka = min(n_ac, N - 1)
    sn, cs = np.sin(s_ang), np.cos(s_ang)
    prb = np.empty((1, N, B))
    hx, hy = np.empty(N), np.empty(N)
    sel = np.empty(max(ks, 1), np.int64)
    val = np.empty(max(ks, 1))
    table = np.empty((S, 6))
    # the nearest other active aircraft of each, found by the probes' pass over the pairs
    nsel, nval = np.empty((N, max(ka, 1)), np.int64), np.empty((N, max(ka, 1)))
    ncnt = np.empty(N, np.int64)
    for e in range(E):
        tt = t[e] / ep
        for s in range(S):  # the per-storm features, shared by every aircraft
            table[s, 0] = s_v[e, s, 0] / V * 4.0
            table[s, 1] = s_v[e, s, 1] / V * 4.0
            table[s, 2] = s_a[e, s] / pr
            table[s, 3] = s_b[e, s] / pr
            table[s, 4] = math.sin(2 * s_ang[e, s])
            table[s, 5] = math.cos(2 * s_ang[e, s])
        for i in range(N):
            hx[i] = math.sin(hdg[e, i])
            hy[i] = math.cos(hdg[e, i])
        _probe_env(
            e,
            pos,
            active,
            centre,
            s_a,
            s_b,
            sn,
            cs,
            probe_u,
            probe_quad,
            box,
            pr,
            sep,
            buf,
            w,
            h,
            prb,
            0,
            ka,
            nsel,
            nval,
            ncnt,
        )
        # obs and state are indexed, never sliced: a view per aircraft costs atomic
        # reference-count updates
        for i in range(N):
            x, y = pos[e, i, 0], pos[e, i, 1]
            px, py = (x / w) * 2 - 1, (y / h) * 2 - 1
            obs[e, i, 0] = px
            obs[e, i, 1] = py
            obs[e, i, 2], obs[e, i, 3] = hx[i], hy[i]
            obs[e, i, 4] = 1.0
            tx, ty = exit_[e, i, 0] - x, exit_[e, i, 1] - y
            obs[e, i, 5], obs[e, i, 6] = tx / L, ty / L
            obs[e, i, 7] = math.sqrt(tx * tx + ty * ty) / L
            # sin and cos of (bearing to the exit - heading) by the angle-difference identities:
            # three libm calls fewer than numpy's arctan2, sin, cos, equal after rounding to
            # float32 but for a rare last unit
            d = math.sqrt(tx * tx + ty * ty)
            if d > 0.0:
                sb, cb = tx / d, ty / d
            else:
                rel = math.atan2(tx, ty)
                sb, cb = math.sin(rel), math.cos(rel)
            obs[e, i, 8] = sb * hy[i] - cb * hx[i]
            obs[e, i, 9] = cb * hy[i] + sb * hx[i]
            for b in range(B):
                obs[e, i, o_pr + b] = prb[0, i, b] / pr
            # nearest storms by distance to the ellipse, first index among ties (numpy's
            # argsort of these short rows is stable)
            n = 0
            for s in range(S if ks > 0 else 0):  # _smallest, written out (see _probe_env)
                v = storm_dist[e, i, s]
                if n == ks and not v < val[ks - 1]:
                    continue
                p = n if n < ks else ks - 1
                while p > 0 and v < val[p - 1]:
                    val[p] = val[p - 1]
                    sel[p] = sel[p - 1]
                    p -= 1
                val[p] = v
                sel[p] = s
                n = min(n + 1, ks)
            for k in range(n):
                s = sel[k]
                f = o_st + 10 * k
                obs[e, i, f + 0] = min(max((centre[e, s, 0] - x) / sc, -3.0), 3.0)
                obs[e, i, f + 1] = min(max((centre[e, s, 1] - y) / sc, -3.0), 3.0)
                for m in range(6):
                    obs[e, i, f + 2 + m] = table[s, m]
                obs[e, i, f + 8] = min(max((storm_dist[e, i, s] - buf) / pr, -1.0), 3.0)
                obs[e, i, f + 9] = 1.0
            # nearest other active aircraft (squared distance, first index among ties)
            n = ncnt[i]
            for k in range(ka):
                f = o_ac + 6 * k
                if k < n:
                    j = nsel[i, k]
                    obs[e, i, f + 0] = min(max((pos[e, j, 0] - x) / sc, -3.0), 3.0)
                    obs[e, i, f + 1] = min(max((pos[e, j, 1] - y) / sc, -3.0), 3.0)
                    obs[e, i, f + 2] = hx[j] - hx[i]
                    obs[e, i, f + 3] = hy[j] - hy[i]
                    obs[e, i, f + 4] = min(max(math.sqrt(nval[i, k]) / pr, 0.0), 3.0)
                    obs[e, i, f + 5] = 1.0
                else:
                    obs[e, i, f + 4] = 3.0  # absent: numpy's clip of an infinite distance
            obs[e, i, o_t] = tt
            obs[e, i, o_act] = 1.0 if active[e, i] else 0.0
            f = 8 * i
            state[e, f + 0], state[e, f + 1], state[e, f + 2], state[e, f + 3] = (
                px,
                py,
                hx[i],
                hy[i],
            )
            state[e, f + 4], state[e, f + 5] = tx / L, ty / L
            state[e, f + 6] = 1.0 if active[e, i] else 0.0
            state[e, f + 7] = 1.0 if (outcome[e, i] == 0 and not active[e, i]) else 0.0
        for s in range(S):
            f = 8 * N + 8 * s
            state[e, f + 0] = (centre[e, s, 0] / w) * 2 - 1
            state[e, f + 1] = (centre[e, s, 1] / h) * 2 - 1
            for m in range(6):
                state[e, f + 2 + m] = table[s, m]
        state[e, state.shape[1] - 1] = tt
