"""The recording of a rollout: :class:`TrajectoryRecorder` watches one scenario of an
:class:`~storm_airspace.AirspaceSim` and keeps, as a :class:`Recording`, what a picture needs
(positions, headings, outcomes, storm positions, the first loss of separation of each
aircraft). Re-exported by :mod:`storm_airspace.render`, which draws recordings.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .outcomes import OUTCOMES, Outcome
from .sim import AirspaceSim

__all__ = ["LOSEvent", "Recording", "TrajectoryRecorder"]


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
