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


def _norm(x: np.ndarray, y: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``sqrt(x**2 + y**2)`` into ``out``; several times faster than ``np.hypot``, and the
    values here (NM, far from overflow) need none of its care."""
    np.multiply(x, x, out=out)
    out += y * y
    return np.sqrt(out, out=out)


def ellipse_distance(q: np.ndarray, a: np.ndarray, b: np.ndarray, iters: int = 4) -> np.ndarray:
    """Distance from points ``q`` [..., 2] or ``(qx, qy)`` (in the ellipse frame) to an ellipse with
    semi-axes ``a >= b``; 0 for points inside. Chatfield's trig-free iteration (error well
    below 1e-3 NM after 4 iterations for the storm sizes used here).

    Example:
        >>> float(ellipse_distance(np.array([30.0, 0.0]), 20.0, 10.0).round(6))
        10.0
    """
    qx, qy = q if isinstance(q, tuple) else (q[..., 0], q[..., 1])
    px, py = np.abs(qx), np.abs(qy)
    a = np.asarray(a, dtype=px.dtype)
    b = np.asarray(b, dtype=px.dtype)
    shape = np.broadcast_shapes(px.shape, a.shape, b.shape)
    # flat contiguous copies, then blocks of _BLOCK points: the iteration keeps a dozen
    # temporaries alive, and blocks that fit in cache run 1.4x (small batches) to 2.6x
    # (E = 1024, N = 45) faster than one pass over everything
    flat = [np.ascontiguousarray(np.broadcast_to(v, shape)).reshape(-1) for v in (px, py, a, b)]
    out = np.empty(flat[0].shape)
    for k in range(0, out.size, _BLOCK):
        sl = slice(k, k + _BLOCK)
        out[sl] = _ellipse_block(*(v[sl] for v in flat), iters)
    return out.reshape(shape)


_BLOCK = 8192


def _ellipse_block(px, py, a, b, iters):
    """:func:`ellipse_distance` of flat contiguous |q| components and semi-axes."""
    shape = px.shape
    inside = (px / a) ** 2 + (py / b) ** 2 <= 1.0
    a2b2 = a * a - b * b
    ca, cb = a2b2 / a, a2b2 / b
    ia, ib = 1.0 / a, 1.0 / b
    tx = np.full(shape, 0.70710678)
    ty = np.full(shape, 0.70710678)
    # the same iteration as the textbook form, written with in-place buffers: this runs on
    # every aircraft-storm pair of every step, so temporaries dominate its cost
    ex, ey, rx, ry, qx, qy, r, qn = (np.empty(shape) for _ in range(8))
    for _ in range(iters):
        np.multiply(tx, tx, out=ex)
        ex *= tx
        ex *= ca  # ex = a2b2 tx^3 / a
        np.multiply(ty, ty, out=ey)
        ey *= ty
        ey *= -cb  # ey = -a2b2 ty^3 / b
        np.multiply(tx, a, out=rx)
        rx -= ex
        np.multiply(ty, b, out=ry)
        ry -= ey
        np.subtract(px, ex, out=qx)
        np.subtract(py, ey, out=qy)
        _norm(rx, ry, r)
        _norm(qx, qy, qn)
        np.maximum(qn, 1e-12, out=qn)
        r /= qn
        np.multiply(qx, r, out=tx)
        tx += ex
        tx *= ia
        np.clip(tx, 0.0, 1.0, out=tx)
        np.multiply(qy, r, out=ty)
        ty += ey
        ty *= ib
        np.clip(ty, 0.0, 1.0, out=ty)
        _norm(tx, ty, r)
        np.maximum(r, 1e-12, out=r)
        tx /= r
        ty /= r
    np.multiply(tx, a, out=rx)
    np.subtract(px, rx, out=rx)
    np.multiply(ty, b, out=ry)
    np.subtract(py, ry, out=ry)
    d = _norm(rx, ry, qx)
    d[inside] = 0.0
    return d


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
        tx = np.where(
            u[..., 0] > 1e-12,
            (w - p[..., 0]) / u[..., 0],
            np.where(u[..., 0] < -1e-12, -p[..., 0] / u[..., 0], np.inf),
        )
        ty = np.where(
            u[..., 1] > 1e-12,
            (h - p[..., 1]) / u[..., 1],
            np.where(u[..., 1] < -1e-12, -p[..., 1] / u[..., 1], np.inf),
        )
    return np.maximum(np.minimum(tx, ty), 0.0)
