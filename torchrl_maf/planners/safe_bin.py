"""The safe-bin rule: steer at the safe heading bin of the full mask nearest the exit bearing.

A parameter-free reference for learned policies. The time-dependent mask covers all 12
heading bins, but a filter only judges the three bins one turn reaches; this rule reads the
whole mask and so can choose "the long way round", which a turn-limited policy behind a
filter cannot ask for. On paper-n8 it beats straight flight behind MAF-Net by about 2.5
points of goal reach (docs/results/learning.md).
"""

from __future__ import annotations

import torch
from storm_airspace import AirspaceConfig, obs_layout
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_maf import keys
from torchrl_maf.filters.geometry import safe_bin_target, wrap_deg

__all__ = ["SafeBinPolicy", "safe_bin_target"]


class SafeBinPolicy(TensorDictModuleBase):
    """Turn toward :func:`safe_bin_target`, at most ``max_turn_deg`` per step.

    Reads the local observation (heading and exit bearing) and the action mask, as a learned
    actor would; fly it behind a filter (``safe-bin+maf``) for the reference rows.

    Args:
        config: the env's config (``max_turn_deg``, the observation layout); default config
            if None.
        observation_key, mask_key: where the observation and the mask are read.
        action_key: where the action in [-1, 1] is written.

    Example:
        >>> from torchrl_maf.envs import StormAirspaceEnv
        >>> env = StormAirspaceEnv(num_envs=2, n_aircraft=3, seed=0)
        >>> td = SafeBinPolicy(config=env.config)(env.reset())
        >>> td["agents", "action"].shape
        torch.Size([2, 3, 1])
    """

    def __init__(
        self,
        *,
        config: AirspaceConfig | None = None,
        observation_key: tuple = keys.OBSERVATION,
        mask_key: tuple = keys.ACTION_MASK,
        action_key: tuple = keys.ACTION,
    ) -> None:
        super().__init__()
        if config is not None and not isinstance(config, AirspaceConfig):
            raise ValueError(
                f"config={config!r} is invalid: expected a storm_airspace.AirspaceConfig or None"
            )
        self.config = config or AirspaceConfig()
        layout = obs_layout(self.config)
        self._heading, self._rel = layout["heading"], layout["exit_bearing_rel"]
        self.in_keys = [observation_key, mask_key]
        self.out_keys = [action_key]

    def set_keys(
        self,
        *,
        observation: tuple | None = None,
        mask: tuple | None = None,
        action: tuple | None = None,
    ):
        """Rename the keys read and written (returns self)."""
        if observation is not None:
            self.in_keys[0] = observation
        if mask is not None:
            self.in_keys[1] = mask
        if action is not None:
            self.out_keys = [action]
        return self

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs, mask = tensordict.get(self.in_keys[0]), tensordict.get(self.in_keys[1])
        hs, rs = self._heading.start, self._rel.start
        h = torch.rad2deg(torch.atan2(obs[..., hs], obs[..., hs + 1])) % 360.0
        rel = torch.rad2deg(torch.atan2(obs[..., rs], obs[..., rs + 1]))
        target = safe_bin_target(mask, h, h + rel)
        turn = wrap_deg(target - h) / self.config.max_turn_deg
        tensordict.set(self.out_keys[0], turn.clamp(-1.0, 1.0).unsqueeze(-1).to(obs.dtype))
        return tensordict
