"""The filter contract, and the two filters without parameters: identity and projection.

A filter is a :class:`tensordict.nn.TensorDictModule` placed between the actor (plus
exploration noise) and the env. It reads ``("agents", "action")``,
``("agents", "action_mask")`` and ``("agents", "observation")``, writes the incoming action
to ``("agents", "action_raw")`` and the filtered one to ``("agents", "action")``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from storm_airspace import AirspaceConfig, obs_layout
from tensordict.nn import TensorDictModule
from tensordict.utils import unravel_key
from torch import nn
from torchrl.envs.utils import ExplorationType, exploration_type

from .geometry import (
    ACTION_KEY,
    MASK_KEY,
    OBSERVATION_KEY,
    RAW_ACTION_KEY,
    bin_window,
    escape_turn,
    filter_targets,
    heading_deg,
)

__all__ = ["ActionFilter", "IdentityFilter", "ProjectionFilter", "FilterCore"]


class FilterCore(nn.Module):
    """The tensor part of a filter: ``(action, mask, observation) -> (raw, filtered)``.

    It checks shapes and knows the mask layout of its config; subclasses implement
    :meth:`filter`. With ``escape`` on (the attribute, default True except for the identity
    filter) an aircraft with no safe reachable bin is sent into the full turn towards the
    nearest safe bin (:func:`~torchrl_maf.filters.geometry.escape_turn`).
    """

    escape: bool = True
    #: whether the escape turn also applies while exploring (``ExplorationType.RANDOM``:
    #: TorchRL's collectors, the training updates); off, it applies in deterministic
    #: rollouts (evaluation) only
    explore_escape: bool = True

    def __init__(self, *, config: AirspaceConfig) -> None:
        super().__init__()
        self.n_bins = int(config.n_probes)
        self.max_turn_deg = float(config.max_turn_deg)
        self.heading_slice = obs_layout(config)["heading"]
        self.obs_dim = obs_layout(config)["active"].stop

    def check(self, action: torch.Tensor, mask: torch.Tensor, observation: torch.Tensor) -> None:
        if mask.shape[-1] != self.n_bins:
            raise ValueError(
                f"action_mask has shape {tuple(mask.shape)}: its last dimension {mask.shape[-1]} "
                f"must be n_bins={self.n_bins} (AirspaceConfig.n_probes of this filter)"
            )
        if action.shape[-1:] != (1,) or action.shape[:-1] != mask.shape[:-1]:
            raise ValueError(
                f"action has shape {tuple(action.shape)}; expected {tuple(mask.shape[:-1]) + (1,)} "
                "(the mask's batch shape plus a trailing 1)"
            )
        if (
            observation.shape[:-1] != mask.shape[:-1]
            or observation.shape[-1] < self.heading_slice.stop
        ):
            raise ValueError(
                f"observation has shape {tuple(observation.shape)}; expected "
                f"{tuple(mask.shape[:-1])} + (obs_dim,) with obs_dim >= {self.heading_slice.stop}"
            )

    def heading(self, observation: torch.Tensor) -> torch.Tensor:
        return heading_deg(observation, self.heading_slice)

    def forward(
        self, action: torch.Tensor, mask: torch.Tensor, observation: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        self.check(action, mask, observation)
        out = self.filter(action, mask, observation)
        if self.escape and (self.explore_escape or exploration_type() != ExplorationType.RANDOM):
            out = escape_turn(out, self.heading(observation), mask, self.max_turn_deg)
        return action, out

    def filter(self, action, mask, observation) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError


def _keys(in_keys, out_keys) -> tuple[list, list]:
    in_keys = [ACTION_KEY, MASK_KEY, OBSERVATION_KEY] if in_keys is None else list(in_keys)
    out_keys = [RAW_ACTION_KEY, ACTION_KEY] if out_keys is None else list(out_keys)
    if len(in_keys) != 3:
        raise ValueError(f"in_keys={in_keys!r}: expected 3 keys (action, action_mask, observation)")
    if len(out_keys) != 2:
        raise ValueError(f"out_keys={out_keys!r}: expected 2 keys (raw action, filtered action)")
    return in_keys, out_keys


class ActionFilter(TensorDictModule):
    """Base class of the filters: a TensorDictModule around a :class:`FilterCore`.

    Args:
        core: the tensor module.
        in_keys: (action, action_mask, observation) keys; default the env's.
        out_keys: (raw action, filtered action) keys; default
            ``[("agents", "action_raw"), ("agents", "action")]``.

    Attributes:
        differentiable: whether gradients flow from the filtered to the raw action.

    Example:
        >>> f = IdentityFilter().set_keys(action=("group", "act"), action_raw=("group", "raw"))
        >>> f.in_keys[0], f.out_keys
        (('group', 'act'), [('group', 'raw'), ('group', 'act')])
    """

    differentiable: bool = True

    def __init__(
        self,
        core: FilterCore,
        *,
        in_keys: Sequence | None = None,
        out_keys: Sequence | None = None,
        escape: bool | None = None,
    ) -> None:
        in_keys, out_keys = _keys(in_keys, out_keys)
        super().__init__(core, in_keys=in_keys, out_keys=out_keys)
        if escape is not None:
            self.escape = escape

    @property
    def escape(self) -> bool:
        """Whether an aircraft with no safe reachable bin is sent into the full turn towards
        the nearest safe bin (:func:`~torchrl_maf.filters.geometry.escape_turn`)."""
        return bool(self.module.escape)

    @escape.setter
    def escape(self, value: bool) -> None:
        if not isinstance(value, bool):
            raise ValueError(f"escape={value!r} is invalid: expected True or False")
        self.module.escape = value

    @property
    def explore_escape(self) -> bool:
        """Whether the escape turn (with ``escape`` on) also applies while exploring
        (``ExplorationType.RANDOM``); off, only deterministic rollouts fly it.

        Example:
            >>> f = ProjectionFilter()
            >>> f.explore_escape = False  # the recipe's train_escape=false
            >>> f.escape, f.explore_escape
            (True, False)
        """
        return bool(self.module.explore_escape)

    @explore_escape.setter
    def explore_escape(self, value: bool) -> None:
        if not isinstance(value, bool):
            raise ValueError(f"explore_escape={value!r} is invalid: expected True or False")
        self.module.explore_escape = value

    def set_keys(
        self, *, action=None, action_mask=None, observation=None, action_raw=None
    ) -> ActionFilter:
        """Rename the keys read and written (returns self); ``action`` is both the key read
        and the key the filtered action is written to."""
        ins, outs = list(self.in_keys), list(self.out_keys)
        if action is not None:
            ins[0] = outs[1] = unravel_key(action)
        if action_mask is not None:
            ins[1] = unravel_key(action_mask)
        if observation is not None:
            ins[2] = unravel_key(observation)
        if action_raw is not None:
            outs[0] = unravel_key(action_raw)
        self.in_keys, self.out_keys = ins, outs
        return self

    @property
    def config_layout(self) -> dict:
        """The mask layout this filter expects: n_bins and max_turn_deg."""
        return {"n_bins": self.module.n_bins, "max_turn_deg": self.module.max_turn_deg}


class _IdentityCore(FilterCore):
    escape = False

    def filter(self, action, mask, observation):
        return action


class IdentityFilter(ActionFilter):
    """The control: passes the action through unchanged (still records the raw action).

    Args:
        config: the airspace config (mask layout); default ``AirspaceConfig()``.
        escape: also apply the escape turn (off: the identity is the no-filter control).
        in_keys, out_keys: see :class:`ActionFilter`.

    Example:
        >>> from torchrl_maf.envs import StormAirspaceEnv
        >>> env = StormAirspaceEnv(num_envs=2, seed=0)
        >>> td = env.reset()
        >>> td["agents", "action"] = torch.zeros(2, 8, 1)
        >>> td = IdentityFilter()(td)
        >>> bool((td["agents", "action"] == td["agents", "action_raw"]).all())
        True
    """

    differentiable = True

    def __init__(
        self,
        *,
        config: AirspaceConfig | None = None,
        escape: bool = False,
        in_keys=None,
        out_keys=None,
    ) -> None:
        super().__init__(
            _IdentityCore(config=config or AirspaceConfig()),
            in_keys=in_keys,
            out_keys=out_keys,
            escape=escape,
        )


class _ProjectionCore(FilterCore):
    def __init__(self, *, config: AirspaceConfig, margin_deg: float) -> None:
        super().__init__(config=config)
        half = 0.5 * config.bin_width_deg
        if not (0.0 <= margin_deg < half):
            raise ValueError(
                f"margin_deg={margin_deg!r} is invalid: expected 0 <= margin_deg < {half} "
                "(half a mask bin)"
            )
        self.margin = float(margin_deg) / self.max_turn_deg

    def filter(self, action, mask, observation):
        # a hard rule: no gradient reaches the raw action (that is the paper's point)
        with torch.no_grad():
            w = bin_window(self.heading(observation), mask, self.max_turn_deg)
            tg = filter_targets(action, w, margin=self.margin, prefer_desired=True)
            return tg.safe.to(action.dtype)


class ProjectionFilter(ActionFilter):
    """The rule-based hard filter: unsafe candidate headings go to the nearest safe one.

    An action whose candidate heading falls in an unsafe bin is replaced by the nearest
    reachable action (within ``[-1, 1]``) of a safe bin, a desired bin preferred over an
    undesired one, aimed ``margin_deg`` inside that bin. With no safe reachable bin the
    aircraft turns fully towards the nearest safe bin (``escape``; off: the action is kept).
    Every output is clipped to ``[-1, 1]``. Not differentiable: the output is
    detached from the raw action.

    Args:
        config: the airspace config (mask layout); default ``AirspaceConfig()``.
        margin_deg: how far inside the safe bin to aim (deg of heading).
        escape: full turn towards the nearest safe bin when none is reachable.
        in_keys, out_keys: see :class:`ActionFilter`.

    Example:
        >>> from torchrl_maf.envs import StormAirspaceEnv
        >>> from torchrl_maf.filters import candidate_bin
        >>> env = StormAirspaceEnv(num_envs=4, seed=0)
        >>> td = env.reset()
        >>> td["agents", "action"] = torch.rand(4, 8, 1) * 2 - 1
        >>> td = ProjectionFilter()(td)
        >>> td["agents", "action"].shape
        torch.Size([4, 8, 1])
    """

    differentiable = False

    def __init__(
        self,
        *,
        config: AirspaceConfig | None = None,
        margin_deg: float = 3.0,
        escape: bool = True,
        in_keys=None,
        out_keys=None,
    ) -> None:
        core = _ProjectionCore(config=config or AirspaceConfig(), margin_deg=margin_deg)
        super().__init__(core, in_keys=in_keys, out_keys=out_keys, escape=escape)
