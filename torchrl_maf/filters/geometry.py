"""Heading-bin geometry shared by every filter: candidate bins, reachable windows, targets.

All functions are plain torch and work for any leading batch shape and on any device.
Conventions (those of :mod:`storm_airspace`): compass headings in degrees (0 north,
clockwise), the observation carries ``(sin h, cos h)`` at ``obs_layout(cfg)["heading"]``, an
action ``a`` in ``[-1, 1]`` turns by ``a * max_turn_deg``, and mask bin ``k`` covers absolute
headings ``[k, k + 1) * 360 / n_bins``.

A raw action can only reach the bins around the current heading. :func:`bin_window` lists them
as a small window of ``K = 2 * ceil(max_turn_deg / bin_width) + 1`` bins, each with its
interval of actions ``[lo, hi)``; the filters and the MAF-Net features are built on it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from torchrl_maf import keys

__all__ = [
    "ACTION_KEY",
    "MASK_KEY",
    "OBSERVATION_KEY",
    "RAW_ACTION_KEY",
    "HEADING_SLICE",
    "heading_deg",
    "candidate_bin",
    "BinWindow",
    "bin_window",
    "FilterTargets",
    "filter_targets",
    "escape_turn",
    "safe_bin_target",
    "wrap_deg",
]

# the filters' names for the keys of torchrl_maf.keys (public, kept for existing code)
ACTION_KEY = keys.ACTION
MASK_KEY = keys.ACTION_MASK
OBSERVATION_KEY = keys.OBSERVATION
RAW_ACTION_KEY = keys.ACTION_RAW

#: where (sin h, cos h) sits in the observation: obs_layout(cfg)["heading"] for every config
#: (position comes first and always has 2 entries).
HEADING_SLICE = slice(2, 4)

#: a bin whose reachable part is narrower than this (action units) counts as unreachable: it
#: is a sliver at the end of the turn range that float error could misplace.
REACH_EPS = 1e-3

#: mask values are exactly 0, 0.5 and 1; the thresholds sit halfway between them.
_UNSAFE_BELOW, _DESIRED_ABOVE = 0.25, 0.75


def _wide_dtype(t: torch.Tensor) -> torch.dtype:
    # float64 where the device has it: the simulator computes bins in float64
    return torch.float32 if t.device.type == "mps" else torch.float64


def heading_deg(
    observation: torch.Tensor,
    heading_slice: slice = HEADING_SLICE,
    dtype: torch.dtype | None = None,
) -> torch.Tensor:
    """Compass heading in degrees, in ``[0, 360)``, from the observation's ``(sin h, cos h)``.

    Args:
        observation: ``[..., obs_dim]`` local observations.
        heading_slice: the two entries holding ``(sin h, cos h)``.
        dtype: compute dtype (default: the observation's).

    Returns:
        ``[...]`` headings.
    """
    s = observation[..., heading_slice.start]
    c = observation[..., heading_slice.start + 1]
    if dtype is not None:
        s, c = s.to(dtype), c.to(dtype)
    return torch.rad2deg(torch.atan2(s, c)) % 360.0


def _check_turn(max_turn_deg: float) -> float:
    if not (isinstance(max_turn_deg, (int, float)) and 0 < max_turn_deg <= 180):
        raise ValueError(
            f"max_turn_deg={max_turn_deg!r} is invalid: expected 0 < max_turn_deg <= 180"
        )
    return float(max_turn_deg)


def candidate_bin(
    td: TensorDictBase,
    action: torch.Tensor | None = None,
    *,
    max_turn_deg: float = 30.0,
    observation_key=OBSERVATION_KEY,
    mask_key=MASK_KEY,
    heading_slice: slice = HEADING_SLICE,
) -> torch.Tensor:
    """The mask bin each action leads to from the current heading.

    The candidate heading is ``h + clip(a, -1, 1) * max_turn_deg`` (mod 360), and bin ``k``
    covers ``[k, k + 1) * 360 / n_bins`` with ``n_bins`` the mask's last dimension. It agrees
    with :meth:`storm_airspace.AirspaceSim.candidate_bin` (computed in float64 where the
    device allows, like the simulator).

    Args:
        td: a tensordict holding the observation and the action mask.
        action: ``[..., 1]`` actions; default ``td[("agents", "action")]``.
        max_turn_deg: the turn of action 1 (``AirspaceConfig.max_turn_deg``).
        observation_key, mask_key: where the observation and the mask are.
        heading_slice: where ``(sin h, cos h)`` sits in the observation.

    Returns:
        A long tensor shaped like ``action``, values in ``0 .. n_bins - 1``.

    Example:
        >>> from torchrl_maf.envs import StormAirspaceEnv
        >>> env = StormAirspaceEnv(num_envs=2, seed=0)
        >>> td = env.reset()
        >>> candidate_bin(td, torch.zeros(2, 8, 1)).shape
        torch.Size([2, 8, 1])
    """
    T = _check_turn(max_turn_deg)
    if action is None:
        action = td.get(ACTION_KEY)
    n_bins = td.get(mask_key).shape[-1]
    obs = td.get(observation_key)
    dt = _wide_dtype(action)
    h = heading_deg(obs, heading_slice, dtype=dt)
    if action.shape[-1:] != (1,) or action.shape[:-1] != h.shape:
        raise ValueError(
            f"action has shape {tuple(action.shape)}; expected {tuple(h.shape) + (1,)} "
            "(the observation's batch shape plus a trailing 1)"
        )
    c = h.unsqueeze(-1) + action.to(dt).clamp(-1.0, 1.0) * T
    width = 360.0 / n_bins
    return torch.floor((c % 360.0) / width).long() % n_bins


@dataclass
class BinWindow:
    """The bins around the current heading that an action in ``[-1, 1]`` can reach.

    Attributes:
        index: ``[..., K]`` long, absolute bin index of each window slot.
        lo, hi: ``[..., K]`` action interval ``[lo, hi)`` of each slot (unclipped).
        reach: ``[..., K]`` bool, the slot's interval meets ``[-1, 1]`` (wider than REACH_EPS).
        rlo, rhi: ``[..., K]`` the reachable part, ``[max(lo, -1), min(hi, 1)]``.
        unsafe, undesired, desired: ``[..., K]`` float 0/1 classes from the mask.
        phase: ``[...]`` position of the heading inside its bin, in ``[0, 1)``.
    """

    index: torch.Tensor
    lo: torch.Tensor
    hi: torch.Tensor
    reach: torch.Tensor
    rlo: torch.Tensor
    rhi: torch.Tensor
    unsafe: torch.Tensor
    undesired: torch.Tensor
    desired: torch.Tensor
    phase: torch.Tensor

    def anchors(self, action: torch.Tensor, margin: float) -> torch.Tensor:
        """``[..., K]`` the action of each slot nearest to ``action`` [..., 1], kept
        ``margin`` (action units, or half the reachable width if that is less) inside it."""
        d = torch.minimum(
            (self.rhi - self.rlo).clamp(min=0.0) * 0.5, torch.full_like(self.rlo, margin)
        )
        return torch.minimum(torch.maximum(action, self.rlo + d), self.rhi - d)

    def membership(self, action: torch.Tensor) -> torch.Tensor:
        """``[..., K]`` one-hot slot of the candidate heading of ``action`` [..., 1]."""
        return ((action >= self.lo) & (action < self.hi)).to(action.dtype)


def window_size(n_bins: int, max_turn_deg: float) -> int:
    """Number of window slots K for a mask of ``n_bins`` and a turn range ``max_turn_deg``."""
    return 2 * math.ceil(max_turn_deg / (360.0 / n_bins) - 1e-9) + 1


def bin_window(heading: torch.Tensor, mask: torch.Tensor, max_turn_deg: float) -> BinWindow:
    """The reachable window of bins around ``heading`` [...] (deg), classes read from ``mask``.

    Args:
        heading: ``[...]`` compass headings in degrees, in ``[0, 360)``.
        mask: ``[..., n_bins]`` the action mask (0 unsafe, 0.5 undesired, 1 desired).
        max_turn_deg: turn of action 1.
    """
    T = _check_turn(max_turn_deg)
    n_bins = mask.shape[-1]
    W = 360.0 / n_bins
    R = (window_size(n_bins, T) - 1) // 2
    offs = torch.arange(-R, R + 1, device=heading.device, dtype=heading.dtype)
    pos = heading / W
    b0 = torch.floor(pos)
    phase = pos - b0
    lo = (offs - phase.unsqueeze(-1)) * (W / T)
    hi = lo + W / T
    index = (b0.long().unsqueeze(-1) + offs.long()) % n_bins
    val = mask.gather(-1, index)
    rlo, rhi = lo.clamp(min=-1.0), hi.clamp(max=1.0)
    reach = (rhi - rlo) > REACH_EPS
    unsafe = (val < _UNSAFE_BELOW).to(heading.dtype)
    desired = (val > _DESIRED_ABOVE).to(heading.dtype)
    undesired = 1.0 - unsafe - desired
    return BinWindow(index, lo, hi, reach, rlo, rhi, unsafe, undesired, desired, phase)


@dataclass
class FilterTargets:
    """What each filter should do with a batch of raw actions (the pre-training labels).

    Attributes:
        action: ``[..., 1]`` raw actions clipped to ``[-1, 1]``.
        cls: ``[..., 1]`` long class of the candidate bin: 0 unsafe, 1 undesired, 2 desired.
        has_safe: ``[..., 1]`` bool, some reachable bin is safe.
        safe: ``[..., 1]`` projection target: for an unsafe candidate with a safe reachable
            bin, the nearest action of a reachable desired bin (else of an undesired one), kept
            ``margin`` inside it; otherwise the action itself (Head 1, ProjectionFilter).
        has_desired: ``[..., 1]`` bool, a desired bin is reachable without crossing an unsafe
            bin (undesired candidates only).
        desired: ``[..., 1]`` Head 3's ``a_desired``: for an undesired candidate the nearest
            such desired action, for an unsafe one ``safe``, else the action itself.
        safe_choice, desired_choice: ``[..., 1]`` long, which choice (0 = keep the action,
            ``1 + j`` = window slot j) gives ``safe`` and ``desired``.
    """

    action: torch.Tensor
    cls: torch.Tensor
    has_safe: torch.Tensor
    safe: torch.Tensor
    has_desired: torch.Tensor
    desired: torch.Tensor
    safe_choice: torch.Tensor
    desired_choice: torch.Tensor


def filter_targets(
    action: torch.Tensor, window: BinWindow, *, margin: float, prefer_desired: bool = True
) -> FilterTargets:
    """Targets of the projection and of the three MAF-Net heads (see :class:`FilterTargets`).

    Args:
        action: ``[..., 1]`` raw actions (clipped here to ``[-1, 1]``).
        window: :func:`bin_window` of the same states.
        margin: how far inside a safe bin to aim (action units).
        prefer_desired: project onto a desired bin whenever one is reachable, even if an
            undesired one is nearer (ProjectionFilter and Head 1 do).
    """
    a = action.clamp(-1.0, 1.0)
    w = window
    member = w.membership(a)  # [..., K]
    cur = member.argmax(-1, keepdim=True)
    u_cur = w.unsafe.gather(-1, cur)
    d_cur = w.desired.gather(-1, cur)
    cls = torch.where(u_cur > 0.5, 0, torch.where(d_cur > 0.5, 2, 1)).long()
    anchors = w.anchors(a, margin)
    dist = (anchors - a).abs()
    big = torch.full_like(dist, 1e3)
    safe_ok = w.reach & (w.unsafe < 0.5)
    # desired bins first: a distance penalty of 10 beats any distance inside [-1, 1]
    penalty = 10.0 * (1.0 - w.desired) if prefer_desired else torch.zeros_like(dist)
    score = torch.where(safe_ok, dist + penalty, big)
    j_safe = score.argmin(-1, keepdim=True)
    has_safe = safe_ok.any(-1, keepdim=True)
    project = (cls == 0) & has_safe
    safe = torch.where(project, anchors.gather(-1, j_safe), a)
    safe_choice = torch.where(project, j_safe + 1, torch.zeros_like(j_safe))

    # desired bins reachable from an undesired candidate without crossing an unsafe bin
    bad = (~safe_ok).long()
    cs = bad.cumsum(-1)
    cs_cur = cs.gather(-1, cur)
    K = dist.shape[-1]
    slot = torch.arange(K, device=a.device).expand_as(cs)
    right = (slot >= cur) & (cs == cs_cur)
    left = (slot < cur) & ((cs_cur - cs + bad) == 0)
    run_ok = (right | left) & safe_ok & (w.desired > 0.5)
    score_d = torch.where(run_ok, dist, big)
    j_des = score_d.argmin(-1, keepdim=True)
    has_desired = run_ok.any(-1, keepdim=True) & (cls == 1)
    desired = torch.where(has_desired, anchors.gather(-1, j_des), safe)
    desired_choice = torch.where(has_desired, j_des + 1, safe_choice)
    return FilterTargets(a, cls, has_safe, safe, has_desired, desired, safe_choice, desired_choice)


def escape_turn(
    action: torch.Tensor, heading: torch.Tensor, mask: torch.Tensor, max_turn_deg: float
) -> torch.Tensor:
    """Full turn towards the nearest safe bin when no reachable bin is safe.

    A filter sees only the bins its turn range reaches; when all of them are unsafe it can do
    nothing useful, yet safe headings often exist further round (the mask diagnosis in
    docs/filters.md found aircraft flying on for ten steps like this). This sends such an
    aircraft into the full turn (``-1`` left, ``+1`` right) towards the safe bin whose centre is
    the smallest turn away (ties: to the right), and leaves every other action as it is. With
    no safe bin at all the action is kept. The replaced entries carry no gradient.

    Args:
        action: ``[..., 1]`` actions (already filtered).
        heading: ``[...]`` compass headings in degrees.
        mask: ``[..., n_bins]`` the action mask.
        max_turn_deg: turn of action 1.

    Returns:
        ``[..., 1]`` actions.
    """
    T = _check_turn(max_turn_deg)
    h = heading.to(mask.dtype)
    n_bins = mask.shape[-1]
    width = 360.0 / n_bins
    # only an action whose own bin is unsafe, or that sits at the end of the turn range, can
    # be without a safe reachable bin: the window is built for those rows alone
    a = action.detach().to(mask.dtype).clamp(-1.0, 1.0)
    own = torch.floor(((h.unsqueeze(-1) + a * T) % 360.0) / width).long() % n_bins
    clear = (mask.gather(-1, own) >= _UNSAFE_BELOW) & (a.abs() < 1.0 - REACH_EPS)
    rows = ~clear[..., 0]
    if not bool(rows.any()):
        return action
    h, m = h[rows], mask[rows]
    w = bin_window(h, m, T)
    trapped = ~(w.reach & (w.unsafe < 0.5)).any(-1, keepdim=True)
    centre = (torch.arange(n_bins, device=m.device, dtype=m.dtype) + 0.5) * width
    off = (centre - h.unsqueeze(-1) + 180.0) % 360.0 - 180.0
    # a right turn of exactly 180 wins the tie with the left one (off = -180 -> +180)
    off = torch.where(off <= -180.0 + 1e-9, off + 360.0, off)
    safe = m >= _UNSAFE_BELOW
    cost = torch.where(safe, off.abs() - 1e-6 * (off > 0), torch.full_like(off, 1e9))
    j = cost.argmin(-1, keepdim=True)
    turn = torch.where(off.gather(-1, j) > 0, 1.0, -1.0).to(action.dtype)
    go = trapped & safe.any(-1, keepdim=True)
    out = action.clone()
    out[rows] = torch.where(go, turn, action[rows])
    return out


def wrap_deg(a: torch.Tensor) -> torch.Tensor:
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
    safe = mask > _UNSAFE_BELOW
    centres = (torch.arange(n, device=mask.device, dtype=dt) + 0.5) * width
    off_exit = wrap_deg(centres - b.unsqueeze(-1)).abs()
    turn = wrap_deg(centres - h.unsqueeze(-1)).abs()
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
