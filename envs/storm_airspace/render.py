"""Rendering of storm-airspace rollouts with matplotlib: a Figure-2-style trajectory plot and
an animated GIF.

A :class:`TrajectoryRecorder` watches one scenario of an :class:`~storm_airspace.AirspaceSim`
and keeps what a picture needs (positions, headings, outcomes, storm positions, the first loss
of separation of each aircraft). :func:`plot_trajectories` draws the whole episode like the
paper's Figure 2; :func:`draw_frame` draws one moment of it (used by :func:`save_gif` and by
the PettingZoo env's ``render()``).

Figures are built on :class:`matplotlib.figure.Figure` directly, not through ``pyplot``, so
rendering works headless and leaves no global figures behind.

The code, by job (re-exported here: import from this module): :mod:`._render_recording` (the
recorder and the recording), :mod:`._render_figure` (the static figure),
:mod:`._render_animation` (one frame, the GIF) and :mod:`._render_draw` (the drawing both
share).

Example:
    >>> import numpy as np
    >>> from storm_airspace import AirspaceSim, preset_config
    >>> from storm_airspace.render import TrajectoryRecorder, plot_trajectories
    >>> sim = AirspaceSim(preset_config("paper-n4"), seed=0)
    >>> rec = TrajectoryRecorder(sim)
    >>> sim.reset(); rec()
    >>> for _ in range(20):
    ...     _ = sim.step(np.zeros((1, 4))); rec()
    >>> rec.recording.n_frames
    21
    >>> ax = plot_trajectories(rec.recording)
"""

from __future__ import annotations

# _new_frame_axes: the PettingZoo env's render() draws into one such figure, found here
from ._render_animation import _new_frame_axes, draw_frame, render_rgb, save_gif  # noqa: F401
from ._render_figure import plot_trajectories
from ._render_recording import LOSEvent, Recording, TrajectoryRecorder

__all__ = [
    "LOSEvent",
    "Recording",
    "TrajectoryRecorder",
    "plot_trajectories",
    "draw_frame",
    "save_gif",
    "render_rgb",
]
