"""The shadow simulators of :func:`~torchrl_maf.bluesky.driver.fly_in_bluesky`.

One :class:`storm_airspace.AirspaceSim` per run replays its scenario (storms included: BlueSky
has none). At each step start its active aircraft take BlueSky's positions and headings; at
the step end it steps with the turn BlueSky actually flew, so that our own code judges what
BlueSky flew. :class:`Shadows` also measures how far the two drift apart (the largest gap at a
step end, the largest difference between a commanded and a flown turn).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from storm_airspace import AirspaceConfig, AirspaceSim, Scenario

__all__: list[str] = []


def _wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


class Shadows:
    """The shadow simulators of ``scenarios`` (reset), and the gaps measured so far.

    Attributes:
        sims: one simulator per run; cfg: their config; turn: ``max_turn_deg`` in rad.
        E, N: runs and aircraft per run.
        sync_nm: largest distance between a shadow aircraft's step end and BlueSky's.
        turn_err: largest difference between a commanded and a flown turn (rad).
    """

    def __init__(self, scenarios: Sequence[Scenario], config: AirspaceConfig) -> None:
        self.sims = [AirspaceSim(config, scenario=sc) for sc in scenarios]
        for s in self.sims:
            s.reset()
        self.cfg = self.sims[0].cfg
        self.turn = math.radians(self.cfg.max_turn_deg)
        self.E, self.N = len(self.sims), self.sims[0].N
        self.sync_nm = self.turn_err = 0.0

    def done(self) -> bool:
        """Whether every aircraft of every run has an outcome."""
        return all(bool(s.done.all()) for s in self.sims)

    def observe(self) -> list[dict]:
        """The ``observe()`` of every run."""
        return [s.observe() for s in self.sims]

    def metrics(self) -> dict[str, np.ndarray]:
        """The per-aircraft metrics [runs, N] of the runs, as ``AirspaceSim.metrics()``."""
        each = [s.metrics() for s in self.sims]
        return {k: np.concatenate([m[k] for m in each]) for k in each[0]}

    def sync(self, pos: np.ndarray, hdg: np.ndarray, present: np.ndarray, steps: int) -> np.ndarray:
        """Set the active aircraft to BlueSky's ``pos`` [E, N, 2] and ``hdg`` [E, N]; returns
        which are active [E, N].

        Raises:
            ValueError: an active aircraft of ours is not ``present`` in BlueSky.
        """
        active = np.zeros((self.E, self.N), bool)
        for e, s in enumerate(self.sims):
            act = s.active[0]
            missing = act & ~present[e]
            if missing.any():
                raise ValueError(
                    f"run {e} step {steps}: aircraft {np.flatnonzero(missing).tolist()} fly "
                    "in our simulator but not in BlueSky (entry steps or deletions differ)"
                )
            s.pos[0, act] = pos[e][act]
            s.hdg[0, act] = hdg[e][act]
            active[e] = act
        return active

    def step(
        self,
        active: np.ndarray,
        a: np.ndarray,
        start_pos: np.ndarray,
        start_hdg: np.ndarray,
        pos: np.ndarray,
        present: np.ndarray,
    ) -> np.ndarray:
        """Step every run not done with the turn BlueSky flew from ``start_pos`` and
        ``start_hdg`` to ``pos`` (the actions ``a`` were commanded), measuring the gaps;
        returns the aircraft ``present`` in BlueSky that our simulator ended [E, N]."""
        turn = self.turn
        gone = np.zeros((self.E, self.N), bool)
        for e, s in enumerate(self.sims):
            act = active[e]
            d = pos[e] - start_pos[e]
            flown = np.where(act, _wrap(np.arctan2(d[:, 0], d[:, 1]) - start_hdg[e]), 0)
            if act.any():
                self.turn_err = max(self.turn_err, float(np.abs(flown - a[e] * turn)[act].max()))
            if not s.done.all():
                s.step((flown / turn)[None])
                if act.any():
                    gap = np.hypot(*(s.pos[0] - pos[e])[act].T)
                    self.sync_nm = max(self.sync_nm, float(gap.max()))
            gone[e] = present[e] & ~s.active[0]
        return gone
