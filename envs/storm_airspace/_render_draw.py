"""Drawing helpers shared by the static figure (:mod:`._render_figure`) and the animation
(:mod:`._render_animation`): colours and markers, the box, routes, storms with their buffer,
flown tracks and where aircraft ended. matplotlib is imported inside the helpers, so the
simulator imports without it.
"""

from __future__ import annotations

import numpy as np

from ._render_recording import Recording
from .outcomes import Outcome

# colours and markers shared by the static figure and the animation
_ROUTE = dict(color="0.55", lw=1.0, ls=(0, (5, 4)), zorder=1)
_STORM_EDGE = "#b2182b"
_STORM_FILL = "#f4a582"
_BUFFER = "#d6604d"
_END_STYLE = {
    Outcome.AIRCRAFT_LOS: dict(marker="X", s=110, c="#d7191c", edgecolors="k", linewidths=0.8),
    Outcome.STORM_LOS: dict(marker="D", s=70, c="#7b3294", edgecolors="k", linewidths=0.8),
    Outcome.LEFT_AIRSPACE: dict(marker="s", s=50, c="0.35", edgecolors="k", linewidths=0.8),
    Outcome.TIMEOUT: dict(marker="o", s=55, c="none", edgecolors="k", linewidths=1.2),
}


def _colors(n: int) -> list:
    from matplotlib import colormaps

    if n <= 10:
        cmap = colormaps["tab10"]
        return [cmap(i) for i in range(n)]
    if n <= 20:
        cmap = colormaps["tab20"]
        return [cmap(i) for i in range(n)]
    cmap = colormaps["turbo"]
    return [cmap(0.05 + 0.9 * i / (n - 1)) for i in range(n)]


def _ellipse_xy(center, a, b, angle, grow: float = 0.0, n: int = 90) -> np.ndarray:
    """[n, 2] boundary of an ellipse (major axis at compass bearing ``angle`` rad), or of the
    set of points within ``grow`` NM of it (the exact outer offset curve, not a bigger
    ellipse: that is what the storm-LOS test measures)."""
    th = np.linspace(0.0, 2 * np.pi, n)
    along, across = a * np.cos(th), b * np.sin(th)
    if grow > 0:
        nx, ny = b * np.cos(th), a * np.sin(th)
        norm = np.hypot(nx, ny)
        along = along + grow * nx / norm
        across = across + grow * ny / norm
    u = np.array([np.sin(angle), np.cos(angle)])  # major axis (x east, y north)
    v = np.array([-u[1], u[0]])  # minor axis, 90 deg counter-clockwise of it
    return center[None, :] + along[:, None] * u[None, :] + across[:, None] * v[None, :]


def _setup_axes(ax, rec: Recording, *, margin: float = 0.04) -> None:
    from matplotlib.patches import Rectangle

    w, h = rec.size_nm
    ax.add_patch(Rectangle((0, 0), w, h, fill=False, ec="0.25", lw=1.2, zorder=0))
    ax.set_xlim(-margin * w, (1 + margin) * w)
    ax.set_ylim(-margin * h, (1 + margin) * h)
    ax.set_aspect("equal")
    ax.set_xlabel("x (NM, east)")
    ax.set_ylabel("y (NM, north)")
    ax.grid(True, color="0.92", lw=0.6, zorder=-1)
    ax.set_axisbelow(True)
    ax.set_facecolor("white")


def _draw_routes(ax, rec: Recording, colors, *, alpha: float = 1.0, labels: bool = True) -> None:
    for i in range(rec.n_aircraft):
        (x0, y0), (x1, y1) = rec.entry[i], rec.exit[i]
        ax.plot([x0, x1], [y0, y1], alpha=alpha, **_ROUTE)
    for points, marker, size in ((rec.entry, "^", 70), (rec.exit, "*", 150)):
        ax.scatter(
            *points.T,
            marker=marker,
            s=size * _marker_scale(rec),
            c=colors,
            edgecolors="k",
            linewidths=0.6,
            zorder=4,
            alpha=alpha,
        )
    if labels and rec.n_aircraft <= 20:
        w, h = rec.size_nm
        off = 0.028 * max(w, h)
        for i in range(rec.n_aircraft):
            # label outside the box, away from the side the entry lies on
            p = rec.entry[i]
            d = p - np.array([w / 2, h / 2])
            d = d / max(np.hypot(*d), 1e-9)
            ax.text(
                p[0] + off * d[0],
                p[1] + off * d[1],
                str(i),
                fontsize=7,
                ha="center",
                va="center",
                color=colors[i],
                fontweight="bold",
                zorder=5,
                clip_on=False,
            )


def _draw_storms(
    ax,
    rec: Recording,
    k: int,
    *,
    alpha: float = 1.0,
    fill: bool = True,
    buffer: bool = True,
    lw: float = 1.4,
    zorder: int = 2,
) -> None:
    c = rec.storm_center[k]
    for s in range(rec.n_storms):
        xy = _ellipse_xy(c[s], rec.storm_a[s], rec.storm_b[s], rec.storm_angle[s])
        if fill:
            ax.fill(*xy.T, color=_STORM_FILL, alpha=0.55 * alpha, lw=0, zorder=zorder)
        ax.plot(*xy.T, color=_STORM_EDGE, alpha=alpha, lw=lw, zorder=zorder)
        if buffer and rec.storm_buffer_nm > 0:
            g = _ellipse_xy(
                c[s], rec.storm_a[s], rec.storm_b[s], rec.storm_angle[s], grow=rec.storm_buffer_nm
            )
            ax.plot(*g.T, color=_BUFFER, alpha=0.45 * alpha, lw=0.8, ls=(0, (2, 2)), zorder=zorder)


def _flown_segments(rec: Recording, upto: int) -> list[np.ndarray]:
    """Per aircraft, its [T_i, 2] track from its entry up to frame ``upto`` (inclusive) or
    its end, whichever comes first."""
    pos = rec.positions()[: upto + 1]
    t = np.asarray(rec.t[: upto + 1])
    out = []
    for i in range(rec.n_aircraft):
        oc = np.stack([o[i] for o in rec.outcome[: upto + 1]])
        started = t >= rec.entry_step[i]
        ended = np.flatnonzero(oc != Outcome.FLYING)
        stop = ended[0] + 1 if ended.size else len(t)
        keep = np.flatnonzero(started[:stop])
        out.append(pos[keep, i] if keep.size else np.zeros((0, 2)))
    return out


def _marker_scale(rec: Recording) -> float:
    """Smaller markers when many aircraft share the picture."""
    return float(np.clip(np.sqrt(10.0 / max(rec.n_aircraft, 1)), 0.45, 1.0))


def _minutes(rec: Recording, step: int) -> float:
    return step * rec.dt_s / 60.0


def _draw_ends(ax, rec: Recording, tracks, upto: int, *, sizes: float = 1.0) -> set:
    """Mark where aircraft ended (other than at their exit) up to frame ``upto``; LOS at the
    first violation, with the separation circle for aircraft LOS."""
    from matplotlib.patches import Circle

    seen = set()
    step_now = rec.t[upto]
    oc = rec.outcome[upto]
    marked = set()
    for ev in rec.events:
        if ev.step > step_now:
            continue
        st = dict(_END_STYLE[ev.kind])
        st["s"] = st["s"] * sizes
        ax.scatter(*ev.pos, zorder=7, **st)
        if ev.kind == Outcome.AIRCRAFT_LOS:
            ax.add_patch(
                Circle(
                    ev.pos,
                    rec.separation_nm,
                    fill=False,
                    ec="#d7191c",
                    lw=0.8,
                    ls=(0, (3, 2)),
                    zorder=6,
                )
            )
        seen.add(ev.kind)
        marked.add(ev.aircraft)
    for i in range(rec.n_aircraft):
        if oc[i] in (Outcome.LEFT_AIRSPACE, Outcome.TIMEOUT) and i not in marked and len(tracks[i]):
            st = dict(_END_STYLE[int(oc[i])])
            st["s"] = st["s"] * sizes
            ax.scatter(*tracks[i][-1], zorder=7, **st)
            seen.add(int(oc[i]))
    return seen
