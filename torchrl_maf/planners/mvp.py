"""BlueSky's Modified Voltage Potential (MVP) conflict resolution, heading-only, vectorised."""

from __future__ import annotations

import numpy as np
from storm_airspace import AirspaceConfig
from storm_airspace.geometry import to_ellipse_frame

from torchrl_maf import keys

from ._common import PlannerPolicy, TrafficPicture

__all__ = ["MVPPolicy", "nearest_ellipse_point"]


def nearest_ellipse_point(q: np.ndarray, a: np.ndarray, b: np.ndarray, iters: int = 6):
    """Nearest point on the ellipse ``x^2/a^2 + y^2/b^2 = 1`` to ``q`` [..., 2] (ellipse frame).

    The same trig-free iteration as :func:`storm_airspace.geometry.ellipse_distance`, keeping
    the point; for points inside, the result is still the nearest boundary point.
    """
    px, py = np.abs(q[..., 0]), np.abs(q[..., 1])
    tx = np.full(px.shape, 0.70710678)
    ty = np.full(px.shape, 0.70710678)
    a2b2 = a * a - b * b
    for _ in range(iters):
        x, y = a * tx, b * ty
        ex = a2b2 * tx**3 / a
        ey = -a2b2 * ty**3 / b
        rx, ry = x - ex, y - ey
        qx, qy = px - ex, py - ey
        r = np.hypot(rx, ry)
        qn = np.maximum(np.hypot(qx, qy), 1e-12)
        tx = np.clip((qx * r / qn + ex) / a, 0.0, 1.0)
        ty = np.clip((qy * r / qn + ey) / b, 0.0, 1.0)
        t = np.maximum(np.hypot(tx, ty), 1e-12)
        tx, ty = tx / t, ty / t
    return np.stack([np.copysign(a * tx, q[..., 0]), np.copysign(b * ty, q[..., 1])], -1)


def _from_ellipse_frame(v: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Inverse of :func:`storm_airspace.geometry.to_ellipse_frame`."""
    ux, uy = np.sin(angle), np.cos(angle)
    x = v[..., 0] * ux - v[..., 1] * uy
    y = v[..., 0] * uy + v[..., 1] * ux
    return np.stack([x, y], -1)


#: BlueSky's head-on guard, 10 m in NM (its MVP replaces a predicted miss vector shorter than
#: this by a perpendicular one); ours defaults to 1e-3 NM (1.85 m), with which every published
#: MVP result was made. The BlueSky cross-check flies ours with BlueSky's.
BLUESKY_HEAD_ON_NM = 10.0 / 1852.0


def mvp_dv(d, v_rel, radius, lookahead, resolution_factor, eps=1e-3):
    """MVP resolution velocity of the ownship for intruders at relative positions ``d``.

    Args:
        d: [..., 2] intruder minus ownship position (NM).
        v_rel: [..., 2] intruder minus ownship velocity (NM per step).
        radius: protected-zone radius R (NM), broadcastable to ``d[..., 0]``.
        lookahead: conflict look-ahead (steps).
        resolution_factor: R_m = factor * R (BlueSky's ``resofach``).

    Returns:
        ``(dv, conflict)``: [..., 2] velocity change to subtract from the ownship's velocity
        (zero where there is no conflict) and the [...] conflict flags.
    """
    dist = np.maximum(np.hypot(d[..., 0], d[..., 1]), 1e-9)
    vr2 = (v_rel * v_rel).sum(-1)
    moving = vr2 > 1e-12
    t_cpa = np.where(moving, -(d * v_rel).sum(-1) / np.maximum(vr2, 1e-12), 0.0)
    m = d + v_rel * t_cpa[..., None]
    d_cpa = np.hypot(m[..., 0], m[..., 1])
    half = np.sqrt(np.maximum(radius * radius - d_cpa * d_cpa, 0.0)) / np.sqrt(
        np.maximum(vr2, 1e-12)
    )
    t_in, t_out = t_cpa - half, t_cpa + half
    conflict = moving & (d_cpa < radius) & (t_in < lookahead) & (t_out > 0)
    # head-on guard (BlueSky): a vanishing miss vector is replaced by one perpendicular to d,
    # so that both aircraft of the pair turn the same way relative to their own track
    head_on = d_cpa < eps
    perp = np.stack([d[..., 1], -d[..., 0]], -1) / dist[..., None] * eps
    m = np.where(head_on[..., None], perp, m)
    d_cpa = np.maximum(d_cpa, eps)
    r_m = resolution_factor * radius
    outside = (r_m < dist) & (d_cpa < dist)
    with np.errstate(invalid="ignore"):
        err = np.cos(
            np.arcsin(np.clip(r_m / dist, -1, 1)) - np.arcsin(np.clip(d_cpa / dist, -1, 1))
        )
    err = np.where(outside, np.maximum(err, 1e-3), 1.0)
    gain = np.where(outside, r_m / err - d_cpa, r_m - d_cpa)
    tc = np.maximum(np.abs(t_cpa), 0.5)  # |t_cpa| as in BlueSky, kept off 0 during intrusions
    dv = (gain / (tc * d_cpa))[..., None] * m
    return np.where(conflict[..., None], dv, 0.0), conflict


class MVPPolicy(PlannerPolicy):
    """Modified Voltage Potential (BlueSky's default resolver), heading-only, clipped.

    Per conflict pair (ownship i, intruder j) with d = p_j - p_i and v_r = v_j - v_i:
    ``t_cpa = -(d . v_r) / |v_r|^2``, miss vector ``m = d + v_r t_cpa``, ``d_cpa = |m|``; a
    conflict when ``d_cpa < R`` and the intrusion starts within ``lookahead_s`` and has not
    ended. With ``R_m = resolution_factor * R``, the ownship's velocity change is
    ``dv = (R_m / e - d_cpa) m / (|t_cpa| d_cpa)`` with ``e = cos(asin(R_m/|d|) -
    asin(d_cpa/|d|))`` (or ``(R_m - d_cpa) m / (|t_cpa| d_cpa)`` inside the zone), summed over
    intruders and subtracted: ``v' = v - sum dv``. Heading-only: the new track is the direction
    of ``v'`` at unchanged speed, reached with at most ``max_turn_deg`` per step.

    Choices of this project (documented in docs/evaluation.md):

    * The ownship velocity the resolution starts from is its *preferred* velocity (straight to
      its exit), not its current one: without conflicts the aircraft flies to the exit, and
      once a conflict is past it resumes with no separate resume logic and no oscillation.
    * A storm cell is an intruder located at the nearest point of its ellipse, moving with the
      cell's velocity, with ``R = storm_buffer_nm + storm_margin_nm``.
    * Aircraft-aircraft ``R = separation_nm + separation_margin_nm``; only active aircraft
      are intruders.
    * Near the sides of the box the resolution may not push an aircraft out of the airspace
      (``boundary_guard_nm``), since leaving it is a failure of its own.
    * The policy reads the global ``"state"`` key (see :mod:`torchrl_maf.planners._common`),
      so it needs the env's config, not the env.

    Args:
        config: the env's AirspaceConfig (default config if None).
        lookahead_s: conflict look-ahead (s); BlueSky's default is 300 s.
        resolution_factor: R_m / R (BlueSky's ``resofach``, 1.05).
        separation_margin_nm: added to ``separation_nm`` for the protected zone.
        storm_margin_nm: added to ``storm_buffer_nm`` for storm intruders (a cell is an
            extended intruder: its nearest point slides as the aircraft turns, so the margin
            is larger than for aircraft).
        boundary_guard_nm: near a side of the box the resolution may not push the aircraft
            out (0 disables the guard).
        head_on_guard_nm: a predicted miss distance below this is replaced by a miss vector
            perpendicular to the line of sight, so both aircraft of a head-on pair turn the
            same way (BlueSky: :data:`BLUESKY_HEAD_ON_NM`, 10 m).
        state_key, action_key: keys read and written.

    Example:
        >>> from torchrl_maf.envs import StormAirspaceEnv
        >>> env = StormAirspaceEnv(num_envs=2, n_aircraft=4, seed=0)
        >>> policy = MVPPolicy(config=env.config)
        >>> td = policy(env.reset())
        >>> bool(td["agents", "action"].abs().max() <= 1)
        True
    """

    def __init__(
        self,
        *,
        config: AirspaceConfig | None = None,
        lookahead_s: float = 300.0,
        resolution_factor: float = 1.05,
        separation_margin_nm: float = 1.0,
        storm_margin_nm: float = 5.0,
        boundary_guard_nm: float = 5.0,
        head_on_guard_nm: float = 1e-3,
        state_key: str | tuple = keys.STATE,
        action_key: tuple = keys.ACTION,
    ) -> None:
        super().__init__(config=config, state_key=state_key, action_key=action_key)
        for name, v, lo in (
            ("lookahead_s", lookahead_s, 0.0),
            ("resolution_factor", resolution_factor, 1.0),
        ):
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > lo):
                raise ValueError(f"MVPPolicy {name}={v!r} is invalid: expected a number > {lo}")
        for name, v in (
            ("separation_margin_nm", separation_margin_nm),
            ("storm_margin_nm", storm_margin_nm),
            ("boundary_guard_nm", boundary_guard_nm),
            ("head_on_guard_nm", head_on_guard_nm),
        ):
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"MVPPolicy {name}={v!r} is invalid: expected a number >= 0")
        self.lookahead_s = float(lookahead_s)
        self.resolution_factor = float(resolution_factor)
        self.separation_margin_nm = float(separation_margin_nm)
        self.storm_margin_nm = float(storm_margin_nm)
        self.boundary_guard_nm = float(boundary_guard_nm)
        self.head_on_guard_nm = float(head_on_guard_nm)

    def _boundary_guard(self, pos, v_new, v_pref):
        """Within ``boundary_guard_nm`` of a side of the box, the resolution may not push the
        aircraft further out than its preferred velocity does (exits lie on the boundary, so
        the preferred velocity may point out; the resolution alone may not)."""
        g = self.boundary_guard_nm
        if g <= 0:
            return v_new
        w, h = self.config.size_nm
        v = v_new.copy()
        for axis, lo, hi in ((0, 0.0, w), (1, 0.0, h)):
            p = pos[..., axis]
            pref = v_pref[..., axis]
            near_hi = p > hi - g
            near_lo = p < lo + g
            v[..., axis] = np.where(
                near_hi, np.minimum(v[..., axis], np.maximum(pref, 0.0)), v[..., axis]
            )
            v[..., axis] = np.where(
                near_lo, np.maximum(v[..., axis], np.minimum(pref, 0.0)), v[..., axis]
            )
        return v

    def act(self, pic: TrafficPicture) -> np.ndarray:
        cfg = self.config
        V = cfg.step_nm
        look = self.lookahead_s / cfg.dt_s
        to_exit = pic.exit - pic.pos
        h_pref = np.arctan2(to_exit[..., 0], to_exit[..., 1])
        v_own = V * np.stack([np.sin(h_pref), np.cos(h_pref)], -1)  # [E, N, 2]
        v_cur = V * np.stack([np.sin(pic.hdg), np.cos(pic.hdg)], -1)
        N = v_own.shape[1]
        # aircraft intruders: d[e, i, j] = p_j - p_i
        d = pic.pos[:, None, :, :] - pic.pos[:, :, None, :]
        v_rel = v_cur[:, None, :, :] - v_own[:, :, None, :]
        R = cfg.separation_nm + self.separation_margin_nm
        dv, conf = mvp_dv(d, v_rel, R, look, self.resolution_factor, eps=self.head_on_guard_nm)
        pair = pic.active[:, :, None] & pic.active[:, None, :] & ~np.eye(N, dtype=bool)
        total = (dv * pair[..., None]).sum(2)
        # storm intruders at the nearest boundary point of each ellipse
        if pic.storm_center.shape[1]:
            rel = pic.pos[:, :, None, :] - pic.storm_center[:, None, :, :]  # [E, N, S, 2]
            ang = pic.storm_ang[:, None, :]
            q = nearest_ellipse_point(
                to_ellipse_frame(rel, ang), pic.storm_a[:, None, :], pic.storm_b[:, None, :]
            )
            point = pic.storm_center[:, None, :, :] + _from_ellipse_frame(q, ang)
            ds = point - pic.pos[:, :, None, :]
            vs = pic.storm_v[:, None, :, :] - v_own[:, :, None, :]
            R = cfg.storm_buffer_nm + self.storm_margin_nm
            dvs, _ = mvp_dv(ds, vs, R, look, self.resolution_factor, eps=self.head_on_guard_nm)
            total = total + dvs.sum(2)
        v_new = self._boundary_guard(pic.pos, v_own - total, v_own)
        heading = np.arctan2(v_new[..., 0], v_new[..., 1])
        return self.heading_action(pic, heading)
