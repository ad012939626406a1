"""The straight-line baseline: turn toward the exit, no avoidance."""

from __future__ import annotations

import torch
from storm_airspace import AirspaceConfig, obs_layout
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_maf import keys

__all__ = ["StraightLinePolicy"]


class StraightLinePolicy(TensorDictModuleBase):
    """Fly to the exit: the heading change is the bearing to the exit, clipped to max turn.

    It reads only the local observation (its ``exit_bearing_rel`` slice, the sine and cosine
    of the exit bearing relative to the heading), so it is what every avoidance method must
    beat: it ignores storms and traffic entirely.

    Args:
        config: the env's config (for ``max_turn_deg`` and the observation layout); the
            default config if None.
        observation_key: where the local observation is read.
        action_key: where the action in [-1, 1] is written.

    Example:
        >>> from torchrl_maf.envs import StormAirspaceEnv
        >>> env = StormAirspaceEnv(num_envs=2, n_aircraft=3, seed=0)
        >>> policy = StraightLinePolicy(config=env.config)
        >>> td = policy(env.reset())
        >>> td["agents", "action"].shape
        torch.Size([2, 3, 1])
    """

    def __init__(
        self,
        *,
        config: AirspaceConfig | None = None,
        observation_key: tuple = keys.OBSERVATION,
        action_key: tuple = keys.ACTION,
    ) -> None:
        super().__init__()
        if config is not None and not isinstance(config, AirspaceConfig):
            raise ValueError(
                f"config={config!r} is invalid: expected a storm_airspace.AirspaceConfig or None"
            )
        self.config = config or AirspaceConfig()
        self._slice = obs_layout(self.config)["exit_bearing_rel"]
        self._max_turn = float(torch.deg2rad(torch.tensor(self.config.max_turn_deg)))
        self.in_keys = [observation_key]
        self.out_keys = [action_key]

    def set_keys(self, *, observation: tuple | None = None, action: tuple | None = None):
        """Rename the keys read and written (returns self)."""
        if observation is not None:
            self.in_keys = [observation]
        if action is not None:
            self.out_keys = [action]
        return self

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.in_keys[0])
        rel = obs[..., self._slice]
        turn = torch.atan2(rel[..., 0:1], rel[..., 1:2])
        tensordict.set(self.out_keys[0], (turn / self._max_turn).clamp(-1.0, 1.0))
        return tensordict
