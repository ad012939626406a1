"""The pair-pruned kernels against the kernels before them, bit for bit.

The probes, the nearest-aircraft search, the action mask's aircraft pairs and the step's
losses of separation now visit the pairs through contiguous arrays and compacted lists in
increasing j (distances computed once, branch-free and vectorised); the mask computes its
boundary rays once per aircraft and its exit horizon for the alive aircraft only. That must
change nothing: the old ``step``, ``_probe_env``, ``probes``, ``action_mask`` and ``observe``
are kept below verbatim (as they were before the change, with their unchanged helpers
imported), and every output of the new ones must equal theirs byte for byte, at N = 200 with
crowded, waiting, finished and storm-side aircraft. The numpy path is compared by
tests/test_kernels.py (within float32 ulps: libm and numpy may differ in a last unit).
benchmarks/observe_n200.py times the two against each other.
"""

from __future__ import annotations

import copy
import math
import types

import numpy as np
import pytest

pytest.importorskip("numba")

from storm_airspace import (  # noqa: E402
    AirspaceConfig,
    AirspaceSim,
    _kernels,  # noqa: E402
    preset_config,
)
from storm_airspace._kernels import (  # noqa: E402
    F32,
    _active_list,
    _closest_below,
    _njit,
    _storm_distances,
    fma,
)

pytestmark = pytest.mark.numerics


# ---------------------------------------------------------------------- the kernels before
# (envs/storm_airspace/_kernels.py before the pair pruning; renamed with a leading "old_")


@_njit
def old_step(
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
        # losses of separation among the active aircraft
        na = _active_list(active, e, aidx)
        for i in range(N):
            hit = False
            if active[e, i]:
                for m in range(na):
                    j = aidx[m]
                    if j != i:
                        dx = pos[e, j, 0] - pos[e, i, 0]
                        dy = pos[e, j, 1] - pos[e, i, 1]
                        if dx * dx + dy * dy < sep2:
                            hit = True
                            break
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


@_njit
def old_probe_env(
    e, pos, active, centre, s_a, s_b, sn, cs, probe_u, probe_quad, box, pr, sep, g, w, h, out, eo
):
    """out[eo] = probe distances (NM) [N, B] of the aircraft of env ``e``, as
    AirspaceSim.probes (numpy).

    One call per env, whole arrays and indices: a call or an array view per aircraft would
    cost atomic reference-count updates of every array argument, more than the work at
    small N.
    """
    N, B = pos.shape[1], probe_u.shape[0]
    r2 = sep * sep
    lim = (pr + sep) ** 2
    aidx = np.empty(N, np.int64)
    na = _active_list(active, e, aidx)
    for i in range(N):
        x, y = pos[e, i, 0], pos[e, i, 1]
        wx_, wy_ = w - x, h - y
        for b in range(B):
            # the box probe as the numpy path's product (wall, x, 1) . (1/u+, 1/u-, never)
            tx = fma(1.0, box[0, 2, b], fma(x, box[0, 1, b], wx_ * box[0, 0, b]))
            ty = fma(1.0, box[1, 2, b], fma(y, box[1, 1, b], wy_ * box[1, 0, b]))
            out[eo, i, b] = min(max(min(tx, ty), 0.0), pr)
        for m in range(na):
            j = aidx[m]
            if j == i:
                continue
            Dx = pos[e, j, 0] - x
            Dy = pos[e, j, 1] - y
            d2 = Dx * Dx + Dy * Dy
            if not d2 < lim:
                continue
            for b in range(B):  # branch-free: vectorised
                proj = fma(Dy, probe_u[b, 1], Dx * probe_u[b, 0])
                miss2 = d2 - proj * proj
                half = math.sqrt(max(r2 - miss2, 0.0))
                hit = (miss2 <= r2) & (proj + half >= 0.0)
                out[eo, i, b] = min(out[eo, i, b], max(proj - half, 0.0) if hit else np.inf)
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
                    out[eo, i, b] = 0.0
                continue
            for b in range(B):
                # first s >= 0 with |Q + s W(u)| = 1 (ray_ellipse)
                aa = max(
                    fma(G2, probe_quad[2, b], fma(G1, probe_quad[1, b], G0 * probe_quad[0, b])),
                    1e-12,
                )
                bb = fma(L1, probe_u[b, 1], L0 * probe_u[b, 0])
                disc = bb * bb - aa * c
                v = -(math.sqrt(max(disc, 0.0)) + bb) / aa
                out[eo, i, b] = min(out[eo, i, b], v if (disc >= 0.0) & (v >= 0.0) else np.inf)
        for b in range(B):
            out[eo, i, b] = min(out[eo, i, b], pr)


@_njit
def old_probes(pos, active, centre, s_a, s_b, s_ang, probe_u, probe_quad, box, pr, sep, g, w, h):
    """[E, N, B] probe distances (NM), as :meth:`AirspaceSim.probes`."""
    E, N, B = pos.shape[0], pos.shape[1], probe_u.shape[0]
    out = np.empty((E, N, B))
    sn, cs = np.sin(s_ang), np.cos(s_ang)
    for e in range(E):
        old_probe_env(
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
        )
    return out


@_njit
def old_exit_horizon(pos, exit_, mask_u, V, r, T0, out):
    """out [E, N, K] = AirspaceSim._exit_horizon (float32); returns its maximum."""
    E, N, K = pos.shape[0], pos.shape[1], mask_u.shape[0]
    rin2 = (0.8 * r) ** 2
    top = F32(-np.inf)
    for e in range(E):
        for i in range(N):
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
def old_action_mask(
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
        top = old_exit_horizon(pos, exit_, mask_u, V, exit_r, T0, horizon)
    else:
        top = F32(T0)
        horizon[:] = top
    T_all = np.float64(top)
    out = np.empty((E, N, B), np.float32)
    sn, cs = np.sin(s_ang), np.cos(s_ang)
    vxs, vys = np.empty(N), np.empty(N)
    bad = np.empty(K, np.bool_)
    unsafe = np.empty(B, np.bool_)
    thr2 = F32(R * R)
    one = F32(1.0)
    VV = V * V
    far2 = (0.5 * pr) ** 2
    aidx = np.empty(N, np.int64)
    for e in range(E):
        na = _active_list(active, e, aidx)
        for m in range(na):
            j = aidx[m]
            vxs[j] = V * math.sin(hdg[e, j])
            vys[j] = V * math.cos(hdg[e, j])
        for i in range(N):
            for b in range(B):
                unsafe[b] = False
            x, y = pos[e, i, 0], pos[e, i, 1]
            level, cap, T, scale = 0, F32(np.inf), T_all, 1.0
            while outcome[e, i] == 0:  # alive: flying or waiting for its entry step
                for k in range(K):
                    bad[k] = False
                # aircraft-aircraft: closest approach of straight lines in [1, hz] steps
                lim = (pr + R + V * T) ** 2
                skip2 = R * R + 1.0 + 1e-5 * lim
                for m in range(na):
                    j = aidx[m]
                    if j == i:
                        continue
                    Dx = pos[e, j, 0] - x
                    Dy = pos[e, j, 1] - y
                    d2 = Dx * Dx + Dy * Dy
                    if not d2 < lim:
                        continue
                    vx, vy = vxs[j], vys[j]
                    # a skip that cannot change the result: the distance at step t is at least
                    # g(t) = |D + t v_j| - t V, non-increasing in t (both fly at V), so g(T) bounds it on
                    # [1, T] for every heading; skip when g(T)^2 clears R^2 by more than the float32
                    # test's rounding (a few 1e-7 of its terms, each below ``lim``)
                    gx, gy = Dx + T * vx, Dy + T * vy
                    g = math.sqrt(gx * gx + gy * gy) - T * V
                    if g > 0.0 and g * g >= skip2:
                        continue
                    F0, F1, F2 = F32(Dx * vx + Dy * vy), F32(Dx), F32(Dy)
                    G0, G1, G2 = F32(vx * vx + vy * vy + VV), F32(vx), F32(vy)
                    dd = F32(d2)
                    # branch-free over the headings, so that LLVM vectorises the loop
                    for k in range(K):
                        dv = fma(F2, lin[2, k], fma(F1, lin[1, k], F0 * lin[0, k]))
                        vr2 = fma(G2, lin[5, k], fma(G1, lin[4, k], G0 * lin[3, k]))
                        bad[k] |= _closest_below(dd, dv, vr2, thr2, min(horizon[e, i, k], cap))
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
                    edge = min(min(x, w - x), min(y, h - y))
                    if edge < look:
                        ex, ey = exit_[e, i, 0], exit_[e, i, 1]
                        for k in range(
                            K
                        ):  # ray_box, branch-free (vectorised): selects, not branches
                            ux, uy = mask_u[k, 0], mask_u[k, 1]
                            tx = (w - x if ux > 0.0 else -x) / ux
                            tx = tx if abs(ux) > 1e-12 else np.inf
                            ty = (h - y if uy > 0.0 else -y) / uy
                            ty = ty if abs(uy) > 1e-12 else np.inf
                            d = max(min(tx, ty), 0.0)
                            fx = x + d * ux - ex
                            fy = y + d * uy - ey
                            bad[k] |= (d < look) & (fx * fx + fy * fy > far2)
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


@_njit
def old_observe(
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
    aidx = np.empty(N, np.int64)
    sel = np.empty(max(ka, ks, 1), np.int64)
    val = np.empty(max(ka, ks, 1))
    table = np.empty((S, 6))
    for e in range(E):
        tt = t[e] / ep
        for s in range(S):  # the per-storm features, shared by every aircraft
            table[s, 0] = s_v[e, s, 0] / V * 4.0
            table[s, 1] = s_v[e, s, 1] / V * 4.0
            table[s, 2] = s_a[e, s] / pr
            table[s, 3] = s_b[e, s] / pr
            table[s, 4] = math.sin(2 * s_ang[e, s])
            table[s, 5] = math.cos(2 * s_ang[e, s])
        na = _active_list(active, e, aidx)
        for i in range(N):
            hx[i] = math.sin(hdg[e, i])
            hy[i] = math.cos(hdg[e, i])
        old_probe_env(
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
            n = _smallest(storm_dist, e, i, ks, sel, val)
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
            for k in range(ka):
                val[k] = np.inf
            n = 0
            for m in range(na):  # in increasing j: ties keep the first index
                j = aidx[m]
                if j == i:
                    continue
                dx, dy = pos[e, j, 0] - x, pos[e, j, 1] - y
                d2 = dx * dx + dy * dy
                if n < ka or d2 < val[ka - 1]:  # most are farther than the k-th: no call
                    n = _insert(d2, j, ka, n, sel, val)
            for k in range(ka):
                f = o_ac + 6 * k
                if k < n:
                    j = sel[k]
                    obs[e, i, f + 0] = min(max((pos[e, j, 0] - x) / sc, -3.0), 3.0)
                    obs[e, i, f + 1] = min(max((pos[e, j, 1] - y) / sc, -3.0), 3.0)
                    obs[e, i, f + 2] = hx[j] - hx[i]
                    obs[e, i, f + 3] = hy[j] - hy[i]
                    obs[e, i, f + 4] = min(max(math.sqrt(val[k]) / pr, 0.0), 3.0)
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


@_njit
def _insert(v, j, k, n, sel, val):
    """Insert value ``v`` of index ``j`` into the sorted ``k`` smallest ``val[:n]`` (ties
    keep the earlier index); returns the new count."""
    if k == 0 or (n == k and not v < val[n - 1]):
        return n
    p = n if n < k else k - 1
    while p > 0 and v < val[p - 1]:
        val[p] = val[p - 1]
        sel[p] = sel[p - 1]
        p -= 1
    val[p] = v
    sel[p] = j
    return min(n + 1, k)


@_njit
def _smallest(d, e, i, k, sel, val):
    """The ``k`` smallest entries of ``d[e, i]`` into ``sel``/``val`` in increasing order,
    first index among ties; returns how many."""
    n = 0
    for j in range(d.shape[2]):
        n = _insert(d[e, i, j], j, k, n, sel, val)
    return n


# ---------------------------------------------------------------------- the comparison
def old_outputs(sim: AirspaceSim, parts=("observe", "mask", "probes")) -> dict[str, np.ndarray]:
    """observe() and probes() of ``sim`` by the kernels before the change (``parts``: which
    of them to compute)."""
    out = {}
    centre = sim.storm_center
    cfg = sim.cfg
    if "observe" in parts:
        obs = np.zeros((sim.E, sim.N, sim.obs_dim), np.float32)
        state = np.zeros((sim.E, sim.state_dim), np.float32)
        old_observe(
            sim.pos, sim.hdg, sim.exit, sim.active, sim.outcome, sim.t, centre, sim.s_v,
            sim.s_a, sim.s_b, sim.s_ang, sim.storm_dist, sim._probe_u, sim._probe_quad,
            sim._nb_box, sim._nb_obs_f, sim._nb_obs_i, obs, state,
        )  # fmt: skip
        out["observation"], out["state"] = obs, state
    if "mask" in parts:
        out["action_mask"] = old_action_mask(
            sim.pos, sim.hdg, sim.exit, sim.active, sim.outcome, centre, sim.s_v, sim.s_a,
            sim.s_b, sim.s_ang, sim._mask_u, sim._mask_lin, sim._mask_poly, sim._probe_deg,
            sim._nb_mask_f, sim._nb_mask_i,
        )  # fmt: skip
    if "probes" in parts:
        out["probes"] = old_probes(
            sim.pos, sim.active, centre, sim.s_a, sim.s_b, sim.s_ang, sim._probe_u,
            sim._probe_quad, sim._nb_box, cfg.probe_range_nm, cfg.separation_nm,
            cfg.storm_buffer_nm, *cfg.size_nm,
        )  # fmt: skip
    return out


def new_outputs(sim: AirspaceSim, parts=("observe", "mask", "probes")) -> dict[str, np.ndarray]:
    """The same by the current kernels (``"observe"`` alone: the observation kernel, no
    mask)."""
    if parts == ("observe",):
        obs = np.zeros((sim.E, sim.N, sim.obs_dim), np.float32)
        state = np.zeros((sim.E, sim.state_dim), np.float32)
        _kernels.observe(
            sim.pos, sim.hdg, sim.exit, sim.active, sim.outcome, sim.t, sim.storm_center,
            sim.s_v, sim.s_a, sim.s_b, sim.s_ang, sim.storm_dist, sim._probe_u,
            sim._probe_quad, sim._nb_box, sim._nb_obs_f, sim._nb_obs_i, obs, state,
        )  # fmt: skip
        return {"observation": obs, "state": state}
    out = dict(sim.observe())
    out.pop("active")
    out["probes"] = sim.probes()
    return out


def _same_bits(a: np.ndarray, b: np.ndarray, name: str) -> None:
    assert a.dtype == b.dtype and a.shape == b.shape, name
    # bytes, not values: -0.0 against 0.0 or a moved last bit fails too
    assert a.tobytes() == b.tobytes(), f"{name}: {int((a != b).sum())} entries differ"


def _old_step_kernel(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """AirspaceSim._step_kernel with the old step kernel (bound to a copy of the sim)."""
    E, N = self.E, self.N
    noise = self.rng.standard_normal((E, N)) if self.cfg.sigma > 0 else self._nb_noise
    hdg, outcome = np.empty_like(self.hdg), np.empty_like(self.outcome)
    first, ended = np.empty_like(self.first_violation), np.empty((E, N), bool)
    storm_dist = np.empty((E, N, self.S))
    reward, cost = np.empty((E, N)), np.empty((E, N))
    old_step(
        a, noise, self._nb_step, self.hdg, hdg, self.pos, self.flown_nm,
        self.heading_changes, self.t, self.entry_step, self.active, self.outcome, outcome,
        self.first_violation, first, ended, self.exit, self.s_c0, self.s_v, self.s_a,
        self.s_b, self.s_ang, storm_dist, reward, cost,
    )  # fmt: skip
    self.hdg, self.outcome, self.first_violation = hdg, outcome, first
    self.ended_now = ended
    if self.S:
        self.storm_dist = storm_dist
    return reward, cost


STATE = ("pos", "hdg", "flown_nm", "heading_changes", "t", "active", "outcome",
         "first_violation", "storm_dist", "ended_now")  # fmt: skip


def _same_step(sim: AirspaceSim, a: np.ndarray, t: int) -> None:
    """Step ``sim`` and a copy of it on the old step kernel; everything must be equal."""
    ref = copy.deepcopy(sim)
    ref._step_kernel = types.MethodType(_old_step_kernel, ref)
    r_old, c_old = ref.step(a.copy())
    r_new, c_new = sim.step(a)
    _same_bits(r_old, r_new, f"step {t} reward")
    _same_bits(c_old, c_new, f"step {t} cost")
    for name in STATE:
        _same_bits(getattr(ref, name), getattr(sim, name), f"step {t} {name}")


def _fly(cfg: AirspaceConfig, num_envs: int, steps: int, seed: int) -> dict:
    sim = AirspaceSim(cfg, num_envs=num_envs, seed=seed, kernels="numba")
    sim.reset()
    rng = np.random.default_rng(seed + 1)
    seen = {"near": 0, "fallback": 0, "waiting": 0, "done": 0, "unsafe": 0, "storm_side": 0}
    for t in range(steps):
        old, new = old_outputs(sim), new_outputs(sim)
        for k in old:
            _same_bits(old[k], new[k], f"step {t} {k}")
        act = sim.active
        d = np.linalg.norm(sim.pos[:, :, None] - sim.pos[:, None], axis=-1)
        pair = act[:, :, None] & act[:, None, :] & ~np.eye(sim.N, dtype=bool)
        seen["near"] += int((pair & (d < cfg.separation_nm * 2)).sum())
        # aircraft with fewer than n_obs_aircraft others within a probe's reach: the scan
        within = (pair & (d < cfg.probe_range_nm + cfg.separation_nm)).sum(-1)
        seen["fallback"] += int((within < cfg.n_obs_aircraft).sum())
        seen["waiting"] += int(((sim.outcome == 0) & ~act).sum())
        seen["done"] += int((sim.outcome != 0).sum())
        seen["unsafe"] += int((new["action_mask"] == 0).sum())
        seen["storm_side"] += int((act[..., None] & (sim.storm_dist < cfg.probe_range_nm)).sum())
        a = rng.uniform(-0.5, 0.5, (num_envs, cfg.n_aircraft))
        a[rng.random(a.shape) < 0.05] = 1.5  # clipped to 1
        _same_step(sim, a, t)
        if t % 25 == 24:  # restart one scenario mid-flight
            sim.reset(np.arange(num_envs) == rng.integers(num_envs))
    return seen


@pytest.mark.parametrize(
    "overrides, steps",
    [
        ({}, 60),  # the bench's point: 200 aircraft in the default 200 NM box
        ({"size_nm": (90.0, 90.0), "n_storms": 5, "entry_spread_steps": 10}, 50),  # crowded
        ({"n_obs_aircraft": 8, "size_nm": (300.0, 300.0)}, 40),  # sparse: the scan
        ({"n_obs_aircraft": 1, "n_probes": 8, "mask_fallback_levels": 0}, 30),
    ],
    ids=("default", "crowded", "sparse", "variant"),
)
def test_large_n_bit_identical_to_the_kernels_before(overrides, steps):
    cfg = AirspaceConfig(n_aircraft=200, **overrides)
    seen = _fly(cfg, 4, steps, seed=11)
    assert seen["near"] > 0 and seen["fallback"] > 0 and seen["waiting"] > 0
    assert seen["done"] > 0 and seen["unsafe"] > 0 and seen["storm_side"] > 0


def test_small_n_bit_identical_to_the_kernels_before():
    # fewer aircraft than observed neighbours, one aircraft, and a preset
    _fly(AirspaceConfig(n_aircraft=3, n_obs_aircraft=5), 8, 60, seed=2)
    _fly(AirspaceConfig(n_aircraft=1), 4, 30, seed=3)
    seen = _fly(preset_config("stress-n8"), 16, 120, seed=4)
    assert seen["near"] > 0 and seen["storm_side"] > 0
