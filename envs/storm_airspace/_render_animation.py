"""One moment of a recorded episode (:func:`draw_frame`, :func:`render_rgb`, used by the
PettingZoo env's ``render()``) and the animated GIF of a whole episode (:func:`save_gif`).
Re-exported by :mod:`storm_airspace.render`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._render_draw import (
    _colors,
    _draw_ends,
    _draw_routes,
    _draw_storms,
    _flown_segments,
    _minutes,
    _setup_axes,
)
from ._render_recording import Recording
from .outcomes import OUTCOMES, Outcome

__all__ = ["draw_frame", "render_rgb", "save_gif"]


def draw_frame(recording: Recording, frame: int = -1, ax=None, *, title: str | None = None):
    """Draw one moment of a recorded episode: storms where they are at that frame (with
    their buffer), every aircraft's track so far, flying aircraft as dots with their
    half-separation disc, and LOS events that have happened.

    Args:
        recording: a :class:`Recording`.
        frame: frame index (negative counts from the end).
        ax: Axes to draw into (it is cleared first); a new figure if None.
        title: axes title; default: the time and the outcome counts so far.

    Returns:
        The Axes.
    """
    rec = recording
    k = _frame_index(rec, frame)
    if ax is None:
        ax = _new_frame_axes(520)
    else:
        ax.clear()
    colors = _colors(rec.n_aircraft)
    _draw_frame_static(ax, rec, colors)
    _draw_frame_dynamic(ax, rec, k, colors, title)
    return ax


def _frame_index(rec: Recording, frame: int) -> int:
    if rec.n_frames == 0:
        raise ValueError("recording has no frames: call the recorder after sim.reset()")
    if not -rec.n_frames <= frame < rec.n_frames:
        raise ValueError(f"frame={frame} is invalid: the recording has {rec.n_frames} frames")
    return frame % rec.n_frames


def _new_frame_axes(size_px: int, dpi: int = 100):
    """Square axes with fixed margins: animation frames skip the layout engine's cost."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(size_px / dpi, size_px / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=0.14, right=0.97, bottom=0.11, top=0.93)
    return fig.add_subplot(1, 1, 1)


def _draw_frame_static(ax, rec: Recording, colors) -> None:
    _setup_axes(ax, rec)
    _draw_routes(ax, rec, colors, alpha=0.55, labels=False)


def _draw_frame_dynamic(ax, rec: Recording, k: int, colors, title: str | None) -> list:
    """Draw what changes with the frame; returns the artists added, so an animation can
    remove them before the next frame instead of redrawing the static ones."""
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Circle

    before = set(ax.get_children())
    _draw_storms(ax, rec, k)
    tracks = _flown_segments(rec, k)
    for i, tr in enumerate(tracks):
        if len(tr) > 1:
            ax.plot(*tr.T, color=colors[i], lw=1.6, zorder=5)
    act = rec.active[k]
    pos = rec.pos[k]
    if act.any():
        idx = np.flatnonzero(act)
        # each aircraft's disc of radius separation/2: two discs touching = LOS
        discs = [Circle(pos[i], rec.separation_nm / 2) for i in idx]
        ax.add_collection(
            PatchCollection(discs, fc="none", ec=[colors[i] for i in idx], lw=0.8, zorder=6)
        )
        ax.scatter(
            *pos[act].T, s=18, c=[colors[i] for i in idx], edgecolors="k", linewidths=0.5, zorder=7
        )
    _draw_ends(ax, rec, tracks, k, sizes=0.7)
    if title is None:
        title = (
            f"t = {_minutes(rec, rec.t[k]):4.1f} min (step {rec.t[k]}): "
            f"{_outcome_summary_at(rec, k)}"
        )
    ax.set_title(title, fontsize=9)
    return [a for a in ax.get_children() if a not in before]


def _outcome_summary_at(rec: Recording, k: int) -> str:
    oc = rec.outcome[k]
    counts = np.bincount(oc, minlength=len(OUTCOMES))
    n_wait = int(((oc == Outcome.FLYING) & ~rec.active[k]).sum())
    parts = [f"{int(rec.active[k].sum())} flying"]
    if n_wait:
        parts.append(f"{n_wait} waiting")
    parts.append(f"{counts[Outcome.REACHED]} reached")
    n_los = counts[Outcome.AIRCRAFT_LOS] + counts[Outcome.STORM_LOS]
    if n_los:
        parts.append(f"{n_los} LOS")
    return ", ".join(parts)


def render_rgb(recording: Recording, frame: int = -1, *, size_px: int = 520) -> np.ndarray:
    """One frame as an ``[H, W, 3]`` uint8 image (``draw_frame`` on an off-screen canvas)."""
    if not isinstance(size_px, int) or isinstance(size_px, bool) or size_px < 64:
        raise ValueError(f"size_px={size_px!r} is invalid: expected an integer >= 64")
    ax = draw_frame(recording, frame, _new_frame_axes(size_px))
    canvas = ax.figure.canvas
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def save_gif(
    recording: Recording,
    path: str | Path,
    *,
    fps: int = 10,
    max_frames: int = 50,
    size_px: int = 420,
) -> Path:
    """Write an animated GIF of a recorded episode (matplotlib's pillow animation writer).

    Frames are subsampled evenly to at most ``max_frames`` (the first and last are always
    kept), so a 150-step episode stays a small file (about 0.5 MB with the defaults). The
    static layer (box, routes, waypoints) is drawn once; each frame replaces only the
    storms, tracks, aircraft and events.

    Args:
        recording: a :class:`Recording`.
        path: output file (``.gif``).
        fps: frames per second of the GIF.
        max_frames: most frames written.
        size_px: width and height of the GIF (pixels).

    Returns:
        The path written.
    """
    from matplotlib.animation import PillowWriter

    rec = recording
    if rec.n_frames == 0:
        raise ValueError("recording has no frames: call the recorder after sim.reset()")
    for name, v, lo in (("fps", fps, 1), ("max_frames", max_frames, 2), ("size_px", size_px, 64)):
        if not isinstance(v, int) or isinstance(v, bool) or v < lo:
            raise ValueError(f"{name}={v!r} is invalid: expected an integer >= {lo}")
    path = Path(path)
    if path.suffix.lower() != ".gif":
        raise ValueError(f"path={str(path)!r} is invalid: expected a .gif file")
    n = rec.n_frames
    frames = sorted({int(round(v)) for v in np.linspace(0, n - 1, min(n, max_frames))})
    dpi = 80
    ax = _new_frame_axes(size_px, dpi=dpi)
    colors = _colors(rec.n_aircraft)
    _draw_frame_static(ax, rec, colors)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = PillowWriter(fps=fps)
    with writer.saving(ax.figure, str(path), dpi):
        dynamic: list = []
        for k in frames:
            for artist in dynamic:
                artist.remove()
            dynamic = _draw_frame_dynamic(ax, rec, k, colors, None)
            writer.grab_frame()
    return path
