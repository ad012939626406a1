"""The safe-bin rule: steer at the safe heading bin of the full mask nearest the exit bearing.

A parameter-free reference for learned policies. The time-dependent mask covers all 12
heading bins, but a filter only judges the three bins one turn reaches; this rule reads the
whole mask and so can choose "the long way round", which a turn-limited policy behind a
filter cannot ask for. On paper-n8 it beats straight flight behind MAF-Net by about 2.5
points of goal reach (docs/results/learning.md).
"""

from __future__ import annotations

import math

import torch
from storm_airspace import AirspaceConfig, obs_layout
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_maf import keys

__all__ = ["SafeBinPolicy", "safe_bin_target"]

#: mask values are exactly 0 (unsafe), 0.5 (undesired) and 1 (desired)
_SAFE_ABOVE = 0.25


def _wrap_deg(a: torch.Tensor) -> torch.Tensor:
    """Angles folded into [-180, 180)."""
    return (a + 180.0) % 360.0 - 180.0


def safe_bin_target(
    mask: torch.Tensor, heading_deg: torch.Tensor, exit_bearing_deg: torch.Tensor
) -> torch.Tensor:
    """The target heading of the rule, in degrees.

    The exit bearing itself where its bin is safe; else the centre of the safe bin whose
    centre is nearest the exit bearing (ties: the smaller turn from the current heading,
    then the lower bin); the exit bearing where no bin is safe (the filter then decides).

    Args:
        mask: ``[..., n_bins]`` with 0 unsafe, 0.5 undesired, 1 desired; bin ``k`` covers
            absolute headings ``[k, k + 1) * 360 / n_bins``.
        heading_deg: ``[...]`` current compass headings.
        exit_bearing_deg: ``[...]`` compass bearings of the exits.

    Returns:
        ``[...]`` target headings in ``[0, 360)``.

    Example:
        >>> mask = torch.tensor([[0.0] * 11 + [0.5]])  # only bin 11 (330-360 deg) is safe
        >>> safe_bin_target(mask, torch.tensor([0.0]), torch.tensor([10.0]))
        tensor([345.])
    """
    n = mask.shape[-1]
    width = 360.0 / n
    dt = torch.float64 if mask.device.type != "mps" else torch.float32
    h, b = heading_deg.to(dt), exit_bearing_deg.to(dt) % 360.0
    safe = mask > _SAFE_ABOVE
    centres = (torch.arange(n, device=mask.device, dtype=dt) + 0.5) * width
    off_exit = _wrap_deg(centres - b.unsqueeze(-1)).abs()
    turn = _wrap_deg(centres - h.unsqueeze(-1)).abs()
    # lexicographic (distance to the exit bearing, turn, index; argmin takes the first) as
    # one exact float64 score; angles rounded to 1e-3 deg so that float error breaks no tie
    score = torch.round(off_exit * 1e3) * 1e6 + torch.round(turn * 1e3)
    score = torch.where(safe, score, torch.full_like(score, math.inf))
    best = score.argmin(-1)
    target = centres[best]
    exit_bin = torch.floor(b / width).long() % n
    exit_safe = safe.gather(-1, exit_bin.unsqueeze(-1)).squeeze(-1)
    any_safe = safe.any(-1)
    out = torch.where(exit_safe | ~any_safe, b, target)
    return out.to(heading_deg.dtype)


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
        turn = _wrap_deg(target - h) / self.config.max_turn_deg
        tensordict.set(self.out_keys[0], turn.clamp(-1.0, 1.0).unsqueeze(-1).to(obs.dtype))
        return tensordict
