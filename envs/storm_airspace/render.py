"""Rendering of storm-airspace rollouts with matplotlib: a Figure-2-style trajectory plot and
an animated GIF.

A :class:`TrajectoryRecorder` watches one scenario of an :class:`~storm_airspace.AirspaceSim`
and keeps what a picture needs (positions, headings, outcomes, storm positions, the first loss
of separation of each aircraft). :func:`plot_trajectories` draws the whole episode like the
paper's Figure 2; :func:`draw_frame` draws one moment of it (used by :func:`save_gif` and by
the PettingZoo env's ``render()``).

Figures are built on :class:`matplotlib.figure.Figure` directly, not through ``pyplot``, so
rendering works headless and leaves no global figures behind.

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

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .outcomes import FINAL_OUTCOMES, OUTCOMES, Outcome
from .sim import AirspaceSim

__all__ = [
    "LOSEvent",
    "Recording",
    "TrajectoryRecorder",
    "plot_trajectories",
    "draw_frame",
    "save_gif",
    "render_rgb",
]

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
_END_LABEL = {
    Outcome.AIRCRAFT_LOS: "aircraft LOS (< separation)",
    Outcome.STORM_LOS: "storm LOS (< storm buffer)",
    Outcome.LEFT_AIRSPACE: Outcome.LEFT_AIRSPACE.label,
    Outcome.TIMEOUT: Outcome.TIMEOUT.label,
}


@dataclass(frozen=True)
class LOSEvent:
    """The first loss of separation of one aircraft.

    Attributes:
        step: simulator step at which it happened.
        aircraft: index of the aircraft.
        kind: ``AIRCRAFT_LOS`` (2) or ``STORM_LOS`` (3).
        pos: (x, y) NM of the aircraft at that step.
    """

    step: int
    aircraft: int
    kind: int
    pos: tuple[float, float]


@dataclass
class Recording:
    """One recorded episode of one scenario: static layout plus one frame per step.

    Frame arrays (``t``, ``pos``, ``hdg``, ``active``, ``outcome``, ``storm_center``) have the
    frame as their first axis; frame 0 is the state right after the reset.

    Attributes:
        size_nm: (width, height) of the airspace (NM).
        entry, exit: [N, 2] entry and exit waypoints (NM).
        entry_step: [N] step at which each aircraft enters.
        storm_a, storm_b: [S] semi-major and semi-minor axes (NM).
        storm_angle: [S] compass bearing of each major axis (rad).
        storm_velocity: [S, 2] storm velocity (NM per step).
        separation_nm, storm_buffer_nm, exit_radius_nm: the config's distances (NM).
        dt_s: seconds per step.
        events: the first LOS of each aircraft that had one, in order of time.
    """

    size_nm: tuple[float, float]
    entry: np.ndarray
    exit: np.ndarray
    entry_step: np.ndarray
    storm_a: np.ndarray
    storm_b: np.ndarray
    storm_angle: np.ndarray
    storm_velocity: np.ndarray
    separation_nm: float
    storm_buffer_nm: float
    exit_radius_nm: float
    dt_s: float
    t: list[int] = field(default_factory=list)
    pos: list[np.ndarray] = field(default_factory=list)
    hdg: list[np.ndarray] = field(default_factory=list)
    active: list[np.ndarray] = field(default_factory=list)
    outcome: list[np.ndarray] = field(default_factory=list)
    storm_center: list[np.ndarray] = field(default_factory=list)
    events: list[LOSEvent] = field(default_factory=list)

    @property
    def n_frames(self) -> int:
        return len(self.t)

    @property
    def n_aircraft(self) -> int:
        return int(self.entry.shape[0])

    @property
    def n_storms(self) -> int:
        return int(self.storm_a.shape[0])

    @property
    def final_outcome(self) -> np.ndarray:
        """[N] outcome codes at the last frame (0 = still flying or waiting)."""
        return self.outcome[-1] if self.outcome else np.zeros(self.n_aircraft, np.int64)

    def positions(self) -> np.ndarray:
        """[T, N, 2] aircraft positions of every frame (NM)."""
        return np.stack(self.pos)

    def to_dict(self) -> dict:
        """The recording as plain lists (JSON-ready), the format evaluation results store in
        ``extra["trajectories"]``: positions are NaN while an aircraft is not flying, and
        positions and storm centres are rounded to 0.01 NM."""
        pos = self.positions()
        pos = np.where(np.stack(self.active)[..., None], pos, np.nan)
        return {
            "t": list(self.t),
            "pos": np.round(pos, 2).tolist(),
            "storm_center": np.round(np.stack(self.storm_center), 2).tolist(),
            "hdg": np.round(np.stack(self.hdg), 4).tolist(),
            "storm_a": self.storm_a.tolist(),
            "storm_b": self.storm_b.tolist(),
            "storm_angle_rad": self.storm_angle.tolist(),
            "storm_velocity": self.storm_velocity.tolist(),
            "entry": self.entry.tolist(),
            "exit": self.exit.tolist(),
            "entry_step": self.entry_step.tolist(),
            "outcome": self.final_outcome.tolist(),
            "events": [[e.step, e.aircraft, e.kind, *e.pos] for e in self.events],
            "size_nm": list(self.size_nm),
            "separation_nm": self.separation_nm,
            "storm_buffer_nm": self.storm_buffer_nm,
            "exit_radius_nm": self.exit_radius_nm,
            "dt_s": self.dt_s,
        }

    @classmethod
    def from_dict(cls, d: dict, *, size_nm=None, exit_radius_nm: float = 0.0, dt_s: float = 60.0):
        """Rebuild a recording from :meth:`to_dict`'s format, for drawing.

        Files written before the format held ``t``, ``entry_step``, ``events`` and the config
        distances load too: those are rebuilt from the positions (an aircraft flies while its
        position is finite; its outcome is set in the frame after its last flying one) and
        from the keyword arguments.
        """
        pos = np.array(d["pos"], dtype=float)  # None (JSON for NaN) -> nan
        T, N = pos.shape[:2]
        flying = np.isfinite(pos[..., 0])
        final = np.asarray(d.get("outcome", [int(Outcome.REACHED)] * N), np.int64)
        last = np.where(flying.any(0), T - 1 - np.argmax(flying[::-1], 0), -1)
        frames = np.arange(T)[:, None]
        outcome = np.where((frames > last) & (last >= 0), final, int(Outcome.FLYING))
        sc = np.array(d["storm_center"], dtype=float).reshape(T, -1, 2)
        t = list(d.get("t", range(T)))
        if "storm_velocity" in d:
            vel = np.array(d["storm_velocity"], dtype=float).reshape(-1, 2)
        else:
            vel = (sc[-1] - sc[0]) / max(t[-1] - t[0], 1)
        if "entry_step" in d:
            entry_step = np.asarray(d["entry_step"], np.int64)
        else:
            entry_step = np.asarray([t[int(np.argmax(flying[:, i]))] for i in range(N)])
        if "events" in d:
            events = [LOSEvent(int(s), int(i), int(k), (x, y)) for s, i, k, x, y in d["events"]]
        else:
            # the LOS aircraft, at their last flying position (older files kept no events)
            events = [
                LOSEvent(t[min(last[i] + 1, T - 1)], i, int(final[i]), tuple(pos[last[i], i]))
                for i in range(N)
                if Outcome(int(final[i])).is_los and last[i] >= 0
            ]
        entry = np.array(d["entry"], dtype=float)
        if size_nm is None:
            size_nm = d.get("size_nm") or np.nanmax(np.concatenate([entry, pos.reshape(-1, 2)]), 0)
        # hold each aircraft at its entry before it flies and at its last position after
        held = pos.copy()
        for i in range(N):
            ok = np.flatnonzero(flying[:, i])
            if ok.size:
                held[: ok[0], i] = entry[i]
                held[ok[-1] + 1 :, i] = pos[ok[-1], i]
            else:
                held[:, i] = entry[i]
        hdg = np.array(d["hdg"], dtype=float) if "hdg" in d else np.zeros((T, N))
        return cls(
            size_nm=tuple(float(v) for v in size_nm),
            entry=entry,
            exit=np.array(d["exit"], dtype=float),
            entry_step=entry_step,
            storm_a=np.array(d["storm_a"], dtype=float),
            storm_b=np.array(d["storm_b"], dtype=float),
            storm_angle=np.array(d["storm_angle_rad"], dtype=float),
            storm_velocity=vel,
            separation_nm=float(d.get("separation_nm", 5.0)),
            storm_buffer_nm=float(d.get("storm_buffer_nm", 5.0)),
            exit_radius_nm=float(d.get("exit_radius_nm", exit_radius_nm)),
            dt_s=float(d.get("dt_s", dt_s)),
            t=t,
            pos=list(held),
            hdg=list(hdg),
            active=list(flying),
            outcome=list(outcome),
            storm_center=list(sc),
            events=sorted(events, key=lambda e: e.step),
        )

    def outcome_counts(self) -> dict[str, int]:
        """Number of aircraft per outcome name at the last frame."""
        counts = np.bincount(self.final_outcome, minlength=len(OUTCOMES))
        return {OUTCOMES[k]: int(counts[k]) for k in OUTCOMES}


class TrajectoryRecorder:
    """Records one scenario of an :class:`~storm_airspace.AirspaceSim`, frame by frame.

    Call it once after ``sim.reset()`` and once after every ``sim.step()``. A call that finds
    the scenario back at step 0 (or at an earlier step than the last frame) starts a new
    :class:`Recording`; a second call at the same step, and calls after every aircraft of the
    scenario has finished, add nothing, so a batch that runs on after this scenario is done
    does not pad the recording.

    Args:
        sim: the simulator to watch.
        env_index: which of its ``num_envs`` scenarios to record.

    Example:
        >>> import numpy as np
        >>> from storm_airspace import AirspaceConfig, AirspaceSim
        >>> sim = AirspaceSim(AirspaceConfig(n_aircraft=3), num_envs=2, seed=1)
        >>> rec = TrajectoryRecorder(sim, env_index=1)
        >>> sim.reset(); rec()
        >>> _ = sim.step(np.zeros((2, 3))); rec()
        >>> rec.recording.n_frames
        2
    """

    def __init__(self, sim: AirspaceSim, *, env_index: int = 0) -> None:
        if not isinstance(sim, AirspaceSim):
            raise TypeError(f"sim={sim!r}: expected a storm_airspace.AirspaceSim")
        if (
            not isinstance(env_index, (int, np.integer))
            or isinstance(env_index, bool)
            or not 0 <= env_index < sim.E
        ):
            raise ValueError(
                f"env_index={env_index!r} is invalid: expected an integer in [0, {sim.E - 1}]"
            )
        self.sim = sim
        self.env_index = int(env_index)
        self._rec: Recording | None = None
        self._first_violation: np.ndarray | None = None

    @property
    def recording(self) -> Recording:
        """The episode recorded so far (raises if the recorder was never called)."""
        if self._rec is None:
            raise RuntimeError("nothing recorded yet: call the recorder after sim.reset()")
        return self._rec

    def _start(self) -> Recording:
        sim, e = self.sim, self.env_index
        cfg = sim.cfg
        self._first_violation = np.zeros(sim.N, np.int64)
        return Recording(
            size_nm=tuple(float(v) for v in cfg.size_nm),
            entry=sim.entry[e].copy(),
            exit=sim.exit[e].copy(),
            entry_step=sim.entry_step[e].copy(),
            storm_a=sim.s_a[e].copy(),
            storm_b=sim.s_b[e].copy(),
            storm_angle=sim.s_ang[e].copy(),
            storm_velocity=sim.s_v[e].copy(),
            separation_nm=float(cfg.separation_nm),
            storm_buffer_nm=float(cfg.storm_buffer_nm),
            exit_radius_nm=float(cfg.exit_radius_nm),
            dt_s=float(cfg.dt_s),
        )

    def __call__(self) -> None:
        sim, e = self.sim, self.env_index
        t = int(sim.t[e])
        rec = self._rec
        if rec is None or t == 0 or t < rec.t[-1]:
            rec = self._rec = self._start()
        elif t == rec.t[-1] or (rec.final_outcome != Outcome.FLYING).all():
            return
        rec.t.append(t)
        rec.pos.append(sim.pos[e].copy())
        rec.hdg.append(sim.hdg[e].copy())
        rec.active.append(sim.active[e].copy())
        rec.outcome.append(sim.outcome[e].copy())
        rec.storm_center.append(sim.storm_center[e].copy())
        fv = sim.first_violation[e]
        for i in np.flatnonzero((fv != Outcome.FLYING) & (self._first_violation == Outcome.FLYING)):
            x, y = sim.pos[e, i]
            rec.events.append(LOSEvent(t, int(i), int(fv[i]), (float(x), float(y))))
        self._first_violation = fv.copy()


# ---------------------------------------------------------------------------- drawing helpers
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
    ax.scatter(
        *rec.entry.T,
        marker="^",
        s=70 * _marker_scale(rec),
        c=colors,
        edgecolors="k",
        linewidths=0.6,
        zorder=4,
        alpha=alpha,
    )
    ax.scatter(
        *rec.exit.T,
        marker="*",
        s=150 * _marker_scale(rec),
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


def _new_axes(figsize, dpi=100):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)  # an off-screen canvas: savefig and animations work headless
    return fig.add_subplot(1, 1, 1)


# ---------------------------------------------------------------------------- public drawing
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
    if rec.n_frames == 0:
        raise ValueError("recording has no frames: call the recorder after sim.reset()")
    if not isinstance(n_storm_snapshots, int) or n_storm_snapshots < 1:
        raise ValueError(
            f"n_storm_snapshots={n_storm_snapshots!r} is invalid: expected an integer >= 1"
        )
    own_figure = ax is None
    if own_figure:
        ax = _new_axes((8.6, 6.2) if legend else (6.4, 6.2), dpi=110)
    colors = _colors(rec.n_aircraft)
    _setup_axes(ax, rec)
    _draw_routes(ax, rec, colors)
    last = rec.n_frames - 1
    snaps = _snapshot_frames(rec, n_storm_snapshots)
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
    tracks = _flown_segments(rec, last)
    for i, tr in enumerate(tracks):
        if len(tr) > 1:
            ax.plot(
                *tr.T,
                color=colors[i],
                lw=1.9 * _marker_scale(rec) ** 0.5,
                zorder=5,
                solid_capstyle="round",
            )
    # where each flying aircraft was at the storm snapshot times: ties tracks to contours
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
    seen = _draw_ends(ax, rec, tracks, last, sizes=_marker_scale(rec))
    if title is None:
        title = (
            f"{rec.n_aircraft} aircraft, {rec.n_storms} storm cells, "
            f"{_minutes(rec, rec.t[-1]):.0f} min: {_outcome_summary(rec)}"
        )
    ax.set_title(title, fontsize=10)
    if legend:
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
    return ax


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
