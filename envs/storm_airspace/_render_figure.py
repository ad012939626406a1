"""The static figure of a whole recorded episode, like the paper's Figure 2
(:func:`plot_trajectories`). Re-exported by :mod:`storm_airspace.render`.
"""

from __future__ import annotations

import math

import numpy as np

from ._render_draw import (
    _BUFFER,
    _END_STYLE,
    _ROUTE,
    _STORM_EDGE,
    _STORM_FILL,
    _colors,
    _draw_ends,
    _draw_routes,
    _draw_storms,
    _flown_segments,
    _marker_scale,
    _minutes,
    _setup_axes,
)
from ._render_recording import Recording
from .outcomes import FINAL_OUTCOMES, Outcome

__all__ = ["plot_trajectories"]

#: the legend's label of each end marker (:data:`._render_draw._END_STYLE`)
_END_LABEL = {
    Outcome.AIRCRAFT_LOS: "aircraft LOS (< separation)",
    Outcome.STORM_LOS: "storm LOS (< storm buffer)",
    Outcome.LEFT_AIRSPACE: Outcome.LEFT_AIRSPACE.label,
    Outcome.TIMEOUT: Outcome.TIMEOUT.label,
}


def plot_trajectories(
    recording: Recording,
    ax=None,
    *,
    title: str | None = None,
    n_storm_snapshots: int = 4,
    legend: bool = True,
):
    """Draw a whole recorded episode like the paper's Figure 2.

    Air routes are dashed grey lines from entry (triangle) to exit (star), aircraft are
    numbered at their entry; storm cells are drawn at ``n_storm_snapshots`` times spread over
    the episode (and at every storm-LOS moment), fainter the earlier, the last one filled and
    with its storm buffer dashed. Each aircraft's flown track has its own colour; LOS events
    are marked where they happened (a cross with the separation circle for aircraft LOS, a
    diamond for storm LOS), and so are aircraft that left the airspace or timed out.

    Args:
        recording: a :class:`Recording` (``TrajectoryRecorder.recording``).
        ax: matplotlib Axes to draw into; a new figure (not managed by pyplot) if None.
        title: axes title; default: the outcome counts.
        n_storm_snapshots: number of evenly spread times at which storms are drawn.
        legend: draw the legend (outside the box, on the right).

    Returns:
        The Axes (``ax.figure.savefig(path)`` writes it).
    """
    rec = recording
    _check_plot_args(rec, n_storm_snapshots)
    own_figure = ax is None
    if own_figure:
        ax = _new_axes((8.6, 6.2) if legend else (6.4, 6.2), dpi=110)
    colors = _colors(rec.n_aircraft)
    _setup_axes(ax, rec)
    _draw_routes(ax, rec, colors)
    last = rec.n_frames - 1
    snaps = _snapshot_frames(rec, n_storm_snapshots)
    _draw_storm_snapshots(ax, rec, snaps)
    tracks = _flown_segments(rec, last)
    _draw_tracks(ax, rec, tracks, colors)
    _draw_snapshot_positions(ax, rec, snaps, colors)
    seen = _draw_ends(ax, rec, tracks, last, sizes=_marker_scale(rec))
    if title is None:
        title = _default_title(rec)
    ax.set_title(title, fontsize=10)
    if legend:
        _add_legend(ax, rec, seen, snaps, own_figure)
    return ax


def _check_plot_args(rec: Recording, n_storm_snapshots: int) -> None:
    if rec.n_frames == 0:
        raise ValueError("recording has no frames: call the recorder after sim.reset()")
    if not isinstance(n_storm_snapshots, int) or n_storm_snapshots < 1:
        raise ValueError(
            f"n_storm_snapshots={n_storm_snapshots!r} is invalid: expected an integer >= 1"
        )


def _draw_storm_snapshots(ax, rec: Recording, snaps: list[int]) -> None:
    """The storms at the snapshot frames, fainter the earlier, the last one filled and with
    its buffer; then each storm's motion, a thin arrow from its first to its last drawn
    centre."""
    for j, k in enumerate(snaps):
        newest = k == snaps[-1]
        a = 0.25 + 0.75 * (j + 1) / len(snaps)
        _draw_storms(ax, rec, k, alpha=a, fill=newest, buffer=newest, lw=1.5 if newest else 1.0)
    if rec.n_storms:
        # storm motion: a thin arrow from the first to the last drawn centre
        c0, c1 = rec.storm_center[snaps[0]], rec.storm_center[snaps[-1]]
        for s in range(rec.n_storms):
            if np.hypot(*(c1[s] - c0[s])) > 1.0:
                ax.annotate(
                    "",
                    xy=c1[s],
                    xytext=c0[s],
                    zorder=3,
                    arrowprops=dict(
                        arrowstyle="->", color=_STORM_EDGE, lw=0.9, alpha=0.7, shrinkA=0, shrinkB=0
                    ),
                )


def _draw_tracks(ax, rec: Recording, tracks: list[np.ndarray], colors) -> None:
    """Each aircraft's flown track, in its colour."""
    for i, tr in enumerate(tracks):
        if len(tr) > 1:
            ax.plot(
                *tr.T,
                color=colors[i],
                lw=1.9 * _marker_scale(rec) ** 0.5,
                zorder=5,
                solid_capstyle="round",
            )


def _draw_snapshot_positions(ax, rec: Recording, snaps: list[int], colors) -> None:
    """Where each flying aircraft was at the storm snapshot times: ties tracks to contours."""
    for k in snaps:
        act = rec.active[k]
        if act.any():
            ax.scatter(
                *rec.pos[k][act].T,
                s=16 * _marker_scale(rec),
                c=[colors[i] for i in np.flatnonzero(act)],
                edgecolors="white",
                linewidths=0.7,
                zorder=6,
            )


def _default_title(rec: Recording) -> str:
    """The counts and the length of the episode, and its outcomes."""
    return (
        f"{rec.n_aircraft} aircraft, {rec.n_storms} storm cells, "
        f"{_minutes(rec, rec.t[-1]):.0f} min: {_outcome_summary(rec)}"
    )


def _add_legend(ax, rec: Recording, seen: set, snaps: list[int], own_figure: bool) -> None:
    """The legend, outside the box on the right: a figure legend in a figure of our own
    (constrained layout makes room for it), else an axes legend beside the axes."""
    mins = [_minutes(rec, rec.t[k]) for k in snaps]
    handles = _legend_handles(rec, seen, mins)
    if own_figure:
        # a figure legend outside the axes: constrained layout makes room for it
        ax.figure.legend(handles=handles, loc="outside right upper", fontsize=8, frameon=False)
    else:
        ax.legend(
            handles=handles,
            loc="upper left",
            bbox_to_anchor=(1.02, 1.0),
            fontsize=8,
            frameon=False,
            borderaxespad=0,
        )


# ---------------------------------------------------------------------------- figure helpers
def _snapshot_frames(rec: Recording, n: int) -> list[int]:
    """At most ``n`` frames at which to draw storm contours: evenly spread over the episode,
    each inner one moved to the nearest storm-LOS moment within half a spacing, so that the
    contour an aircraft violated is drawn where possible."""
    last = rec.n_frames - 1
    even = np.linspace(0, last, max(n, 2)) if n > 1 else np.array([float(last)])
    spacing = last / max(len(even) - 1, 1)
    los = np.array(
        [
            rec.t.index(ev.step)
            for ev in rec.events
            if ev.kind == Outcome.STORM_LOS and ev.step in rec.t
        ]
    )
    frames = set()
    for j, v in enumerate(even):
        k = int(round(v))
        # the first and last contours stay put: they show where the storms started and ended
        if los.size and 0 < j < len(even) - 1:
            near = los[np.argmin(np.abs(los - v))]
            if abs(near - v) <= spacing / 2:
                k = int(near)
        frames.add(k)
    return sorted(frames)


def _legend_handles(rec: Recording, outcomes_seen, snapshot_minutes=None):
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [
        Line2D([], [], **{k: v for k, v in _ROUTE.items() if k != "zorder"}, label="air route"),
        Line2D([], [], marker="^", ls="", mfc="0.6", mec="k", ms=8, label="entry"),
        Line2D([], [], marker="*", ls="", mfc="0.6", mec="k", ms=11, label="exit"),
        Line2D(
            [],
            [],
            color="0.3",
            lw=1.8,
            marker="o",
            ms=4,
            mfc="0.3",
            mec="white",
            markevery=[1],
            label="flown trajectory\n(dots: at the storm times)",
        ),
    ]
    if rec.n_storms:
        label = "storm cell"
        if snapshot_minutes:
            mins = ", ".join(f"{m:.0f}" for m in snapshot_minutes)
            label = f"storm cell at\nt = {mins} min\n(fainter = earlier)"
        handles.append(Patch(fc=_STORM_FILL, ec=_STORM_EDGE, alpha=0.8, label=label))
        if rec.storm_buffer_nm > 0:
            handles.append(
                Line2D(
                    [],
                    [],
                    color=_BUFFER,
                    lw=0.9,
                    ls=(0, (2, 2)),
                    label=f"storm buffer ({rec.storm_buffer_nm:g} NM)",
                )
            )
    for code in (Outcome.AIRCRAFT_LOS, Outcome.STORM_LOS, Outcome.LEFT_AIRSPACE, Outcome.TIMEOUT):
        if code in outcomes_seen:
            st = _END_STYLE[code]
            mfc = st["c"] if st["c"] != "none" else "none"
            handles.append(
                Line2D(
                    [],
                    [],
                    marker=st["marker"],
                    ls="",
                    mfc=mfc,
                    mec="k",
                    ms=math.sqrt(st["s"]),
                    label=_END_LABEL[code],
                )
            )
    return handles


def _outcome_summary(rec: Recording) -> str:
    counts = rec.outcome_counts()
    parts = [f"{counts['reached']}/{rec.n_aircraft} reached"]
    # the failures, then those still flying (a recording cut short)
    for o in (*FINAL_OUTCOMES[1:], Outcome.FLYING):
        if counts[o.key]:
            parts.append(f"{counts[o.key]} {o.label}")
    return ", ".join(parts)


def _new_axes(figsize, dpi=100):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)  # an off-screen canvas: savefig and animations work headless
    return fig.add_subplot(1, 1, 1)
