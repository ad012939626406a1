"""Vectorised geometry: point-to-ellipse distance, ray casts, closest approach.

Angles here are compass headings in radians (0 = north, clockwise): the unit vector of a
heading ``h`` is ``(sin h, cos h)`` in (x east, y north).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "heading_vec",
    "to_ellipse_frame",
    "ellipse_distance",
    "ray_disc",
    "ray_ellipse",
    "ray_box",
    "wrap_deg",
]


def heading_vec(h: np.ndarray) -> np.ndarray:
    """Unit vectors [..., 2] of compass headings ``h`` (rad)."""
    return np.stack([np.sin(h), np.cos(h)], -1)


def wrap_deg(a: np.ndarray) -> np.ndarray:
    """Angles folded into (-180, 180]."""
    return -((-np.asarray(a) + 180.0) % 360.0 - 180.0)


def to_ellipse_frame(v: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Express vectors ``v`` [..., 2] in the frame of an ellipse whose major axis has compass
    bearing ``angle`` (rad, broadcastable to v[..., 0]): component 0 along the major axis."""
    u = np.sin(angle), np.cos(angle)  # major axis direction
    along = v[..., 0] * u[0] + v[..., 1] * u[1]
    across = -v[..., 0] * u[1] + v[..., 1] * u[0]
    return np.stack([along, across], -1)


def ellipse_distance(q: np.ndarray, a: np.ndarray, b: np.ndarray, iters: int = 4) -> np.ndarray:
    """Distance from points ``q`` [..., 2] (in the ellipse frame) to an ellipse with
    semi-axes ``a >= b``; 0 for points inside. Chatfield's trig-free iteration (error well
    below 1e-3 NM after 4 iterations for the storm sizes used here)."""
    px, py = np.abs(q[..., 0]), np.abs(q[..., 1])
    inside = (px / a) ** 2 + (py / b) ** 2 <= 1.0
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
    d = np.hypot(px - a * tx, py - b * ty)
    return np.where(inside, 0.0, d)


def ray_disc(d: np.ndarray, u: np.ndarray, r: float) -> np.ndarray:
    """Distance along unit rays ``u`` [..., 2] from the origin to discs of radius ``r`` centred
    at ``d`` [..., 2]; ``inf`` if missed, 0 if the origin is inside."""
    proj = d[..., 0] * u[..., 0] + d[..., 1] * u[..., 1]
    dd = d[..., 0] ** 2 + d[..., 1] ** 2
    perp2 = dd - proj**2
    half = np.sqrt(np.maximum(r * r - perp2, 0.0))
    hit = (perp2 <= r * r) & (proj + half >= 0.0)
    dist = np.where(hit, np.maximum(proj - half, 0.0), np.inf)
    return np.where(dd <= r * r, 0.0, dist)


def ray_ellipse(q0: np.ndarray, w: np.ndarray) -> np.ndarray:
    """First parameter s >= 0 where ``q0 + s w`` meets the unit circle (``inf`` if never,
    0 if ``q0`` is inside). ``q0`` and ``w`` are already scaled into the unit-circle frame."""
    a = w[..., 0] ** 2 + w[..., 1] ** 2
    b = q0[..., 0] * w[..., 0] + q0[..., 1] * w[..., 1]
    c = q0[..., 0] ** 2 + q0[..., 1] ** 2 - 1.0
    disc = b * b - a * c
    s = (-b - np.sqrt(np.maximum(disc, 0.0))) / np.maximum(a, 1e-12)
    out = np.where((disc >= 0.0) & (s >= 0.0), s, np.inf)
    return np.where(c <= 0.0, 0.0, out)


def ray_box(p: np.ndarray, u: np.ndarray, w: float, h: float) -> np.ndarray:
    """Distance along unit rays ``u`` from points ``p`` (inside the box) to its boundary."""
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(u[..., 0] > 1e-12, (w - p[..., 0]) / u[..., 0],
                      np.where(u[..., 0] < -1e-12, -p[..., 0] / u[..., 0], np.inf))
        ty = np.where(u[..., 1] > 1e-12, (h - p[..., 1]) / u[..., 1],
                      np.where(u[..., 1] < -1e-12, -p[..., 1] / u[..., 1], np.inf))
    return np.maximum(np.minimum(tx, ty), 0.0)
