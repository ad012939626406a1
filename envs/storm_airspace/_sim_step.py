"""The numpy reference step of :class:`~storm_airspace.sim.AirspaceSim`: heading change and
motion with the displacement noise, entries, losses of separation, the reward (paper Eq. 11 to
13) and the cost, and one outcome per ended aircraft."""

from __future__ import annotations

import numpy as np

from ._sim_geometry import _norm2
from .geometry import heading_vec
from .outcomes import Outcome


class _StepMixin:
    """The step of the simulator by the numpy code."""

    def _step_numpy(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`~storm_airspace.sim.AirspaceSim.step` by the numpy code (``a``: the checked,
        clipped action)."""
        cfg = self.cfg
        flew = self.active.copy()
        d_prev = _norm2(self.exit - self.pos)
        dh = np.where(flew, a * np.deg2rad(cfg.max_turn_deg), 0.0)
        self.hdg = (self.hdg + dh) % (2 * np.pi)
        step = np.full((self.E, self.N), cfg.step_nm)
        if cfg.sigma > 0:
            step = step * (1.0 + cfg.sigma * self.rng.standard_normal((self.E, self.N)))
        step = np.where(flew, step, 0.0)
        self.pos += step[..., None] * heading_vec(self.hdg)
        self.flown_nm += np.abs(step)
        self.heading_changes += (flew & (np.abs(a) * cfg.max_turn_deg >= 1.0)).astype(np.int64)
        self.t += 1
        self._enter()

        # losses of separation among active aircraft
        act = self.active
        d2 = self._pair_offsets()[2]
        pair = act[:, :, None] & act[:, None, :] & ~self._eye
        los_ac = (pair & (d2 < cfg.separation_nm**2)).any(-1)
        self._update_storm_dist()
        los_st = act & (self.storm_dist < cfg.storm_buffer_nm).any(-1) & ~los_ac
        los_ac &= act
        d_now = _norm2(self.exit - self.pos)
        reached = act & (d_now < cfg.exit_radius_nm) & ~los_ac & ~los_st
        w, h = cfg.size_nm
        outside = (
            (self.pos[..., 0] < 0)
            | (self.pos[..., 0] > w)
            | (self.pos[..., 1] < 0)
            | (self.pos[..., 1] > h)
        )
        left = act & outside & ~reached & ~los_ac & ~los_st

        # reward (paper Eq. 11-13) for the aircraft that flew this step
        progress = d_prev - d_now
        r_dist = np.clip(0.5 * (1.0 - progress / cfg.step_nm), 0.0, 1.0)
        r_head = np.abs(a)
        wd, wh, ws, wc, wx = cfg.reward_weights
        reward = wd * r_dist + wh * r_head + ws * los_ac + wc * los_st + wx * reached
        reward = np.where(flew, reward, 0.0)
        cost = (los_ac | los_st).astype(np.float64)
        self._end(los_ac, los_st, reached, left)
        return reward, cost

    def _end(self, los_ac, los_st, reached, left) -> None:
        """The outcomes of :meth:`_step_numpy` from its [E, N] flags: violations first, then
        exit, then leaving the box, then the time cap; sets ``outcome``, ``first_violation``,
        ``active`` and ``ended_now``."""
        cfg = self.cfg
        viol = np.where(
            los_ac, Outcome.AIRCRAFT_LOS, np.where(los_st, Outcome.STORM_LOS, Outcome.FLYING)
        )
        self.first_violation = np.where(
            (self.first_violation == Outcome.FLYING) & (viol != Outcome.FLYING),
            viol,
            self.first_violation,
        )
        end = np.full_like(self.outcome, Outcome.FLYING)
        end = np.where(left, Outcome.LEFT_AIRSPACE, end)
        end = np.where(reached, Outcome.REACHED, end)
        if cfg.terminate_on_violation:
            end = np.where(viol != Outcome.FLYING, viol, end)
        timeout = (
            (self.t >= cfg.episode_steps)[:, None]
            & (self.outcome == Outcome.FLYING)
            & (end == Outcome.FLYING)
        )
        end = np.where(timeout, Outcome.TIMEOUT, end)
        if not cfg.terminate_on_violation:
            # an aircraft that lost separation is counted by its first violation
            end = np.where(
                (end != Outcome.FLYING) & (self.first_violation != Outcome.FLYING),
                self.first_violation,
                end,
            )
        ended = end != Outcome.FLYING
        self.outcome = np.where(ended, end, self.outcome)
        self.active &= ~ended
        self.ended_now = ended
