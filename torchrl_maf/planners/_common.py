"""Shared pieces of the classical planners: decoding the global state, the policy base class.

The planners read the environment's global ``"state"`` key rather than holding the env: the
state is what every centralised component of the project is allowed to see, it carries the
whole traffic picture (positions, headings, exits, storms with their velocities, the step
count), and it lets a planner be built from the config alone, before any env exists. The
layout decoded here is the one written by :meth:`storm_airspace.AirspaceSim.observe`:

* per aircraft (8 values): position scaled to [-1, 1] by the box, heading unit vector
  ``(sin h, cos h)``, vector to the exit divided by the larger box side, active flag,
  waiting flag;
* per storm (8 values): centre scaled to [-1, 1], velocity in steps' flight (``4 v /
  step_nm``), semi-axes divided by ``probe_range_nm``, ``sin 2 angle``, ``cos 2 angle``;
* last value: ``t / episode_steps``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from storm_airspace import AirspaceConfig
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_maf import keys

__all__ = ["TrafficPicture", "decode_state", "PlannerPolicy", "wrap_rad"]


def wrap_rad(a: np.ndarray) -> np.ndarray:
    """Angles folded into [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@dataclass
class TrafficPicture:
    """The global state in physical units (NM, NM per step, compass radians), all numpy.

    Attributes:
        pos: [E, N, 2] aircraft positions (NM).
        hdg: [E, N] compass headings (rad).
        exit: [E, N, 2] exit waypoints (NM).
        active: [E, N] flying now.
        waiting: [E, N] not entered yet.
        storm_center: [E, S, 2] storm centres now (NM).
        storm_v: [E, S, 2] storm velocities (NM per step).
        storm_a, storm_b: [E, S] semi-axes (NM).
        storm_ang: [E, S] compass bearing of the major axis (rad, modulo pi).
        t: [E] step count.
    """

    pos: np.ndarray
    hdg: np.ndarray
    exit: np.ndarray
    active: np.ndarray
    waiting: np.ndarray
    storm_center: np.ndarray
    storm_v: np.ndarray
    storm_a: np.ndarray
    storm_b: np.ndarray
    storm_ang: np.ndarray
    t: np.ndarray


def decode_state(state: np.ndarray, cfg: AirspaceConfig) -> TrafficPicture:
    """Turn the env's ``"state"`` [E, 8 N + 8 S + 1] back into physical units."""
    state = np.asarray(state, dtype=np.float64)
    N, S = cfg.n_aircraft, cfg.n_storms
    want = 8 * N + 8 * S + 1
    if state.ndim != 2 or state.shape[-1] != want:
        raise ValueError(
            f"state has shape {state.shape}; expected [E, {want}] for n_aircraft={N}, "
            f"n_storms={S} (is the planner built with the env's config?)"
        )
    E = state.shape[0]
    w, h = cfg.size_nm
    L = max(w, h)
    ac = state[:, : 8 * N].reshape(E, N, 8)
    pos = np.stack([(ac[..., 0] + 1) / 2 * w, (ac[..., 1] + 1) / 2 * h], -1)
    hdg = np.arctan2(ac[..., 2], ac[..., 3]) % (2 * np.pi)
    exit_ = pos + ac[..., 4:6] * L
    st = state[:, 8 * N : 8 * N + 8 * S].reshape(E, S, 8)
    center = np.stack([(st[..., 0] + 1) / 2 * w, (st[..., 1] + 1) / 2 * h], -1)
    v = st[..., 2:4] * cfg.step_nm / 4.0
    a = st[..., 4] * cfg.probe_range_nm
    b = st[..., 5] * cfg.probe_range_nm
    ang = (np.arctan2(st[..., 6], st[..., 7]) / 2) % np.pi
    t = np.rint(state[:, -1] * cfg.episode_steps).astype(np.int64)
    return TrafficPicture(
        pos=pos,
        hdg=hdg,
        exit=exit_,
        active=ac[..., 6] > 0.5,
        waiting=ac[..., 7] > 0.5,
        storm_center=center,
        storm_v=v,
        storm_a=a,
        storm_b=b,
        storm_ang=ang,
        t=t,
    )


class PlannerPolicy(TensorDictModuleBase):
    """Base of the classical planners: reads ``"state"``, writes ``("agents", "action")``.

    Subclasses implement :meth:`act` on a decoded :class:`TrafficPicture` (numpy in, numpy
    out); this class does the TensorDict plumbing, so the planners run in the evaluation
    protocol exactly like a learned policy.
    """

    def __init__(
        self,
        *,
        config: AirspaceConfig | None = None,
        state_key: str | tuple = keys.STATE,
        action_key: tuple = keys.ACTION,
    ) -> None:
        super().__init__()
        if config is not None and not isinstance(config, AirspaceConfig):
            raise ValueError(
                f"config={config!r} is invalid: expected a storm_airspace.AirspaceConfig or None"
            )
        self.config = config or AirspaceConfig()
        self.in_keys = [state_key]
        self.out_keys = [action_key]

    def set_keys(self, *, state: str | tuple | None = None, action: tuple | None = None):
        """Rename the keys read and written (returns self)."""
        if state is not None:
            self.in_keys = [state]
        if action is not None:
            self.out_keys = [action]
        return self

    def act(self, pic: TrafficPicture) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def heading_action(self, pic: TrafficPicture, heading: np.ndarray) -> np.ndarray:
        """Action [E, N] that turns toward the absolute ``heading`` (rad), clipped."""
        turn = wrap_rad(heading - pic.hdg)
        return np.clip(turn / np.deg2rad(self.config.max_turn_deg), -1.0, 1.0)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get(self.in_keys[0])
        pic = decode_state(state.detach().cpu().numpy(), self.config)
        a = self.act(pic)
        a = np.where(pic.active, a, 0.0)
        out = torch.as_tensor(a[..., None], dtype=torch.float32, device=state.device)
        tensordict.set(self.out_keys[0], out)
        return tensordict
