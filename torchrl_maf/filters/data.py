"""States and raw actions for pre-training and measuring filters, drawn from the simulator.

A filter only reads the heading and the action mask of an aircraft, so a state here is the
pair ``(heading (sin, cos), mask)`` of one active aircraft; :func:`as_tensordict` turns a
batch of them (and raw actions) into the keys a filter reads.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from storm_airspace import AirspaceConfig, AirspaceSim, obs_layout
from tensordict import TensorDict

from .geometry import ACTION_KEY, MASK_KEY, OBSERVATION_KEY, bin_window, filter_targets

__all__ = [
    "StateSetting",
    "DEFAULT_SETTINGS",
    "sample_states",
    "sample_actions",
    "as_tensordict",
    "evaluate_filter",
]

MODES = ("straight", "random_walk", "random_heading")


@dataclass(frozen=True)
class StateSetting:
    """One family of states: a config (overrides of the base) and how aircraft fly.

    Attributes:
        mode: ``"straight"`` (every aircraft flies toward its exit), ``"random_walk"``
            (uniform random heading changes each step) or ``"random_heading"`` (straight
            flight, but every aircraft is given a uniform random heading before its mask is
            read).
        overrides: AirspaceConfig fields changed from the base config.
        weight: share of the states drawn from this setting.
    """

    mode: str
    overrides: Mapping = None
    weight: float = 1.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"StateSetting.mode={self.mode!r} is invalid: expected one of {MODES}")
        if not self.weight > 0:
            raise ValueError(f"StateSetting.weight={self.weight!r} is invalid: expected > 0")


#: random, straight and dense-conflict traffic over three airspace sizes
DEFAULT_SETTINGS: tuple[StateSetting, ...] = (
    StateSetting("straight", {}),
    StateSetting("random_heading", {}),
    StateSetting("random_walk", {}),
    StateSetting("straight", dict(n_aircraft=20, n_storms=6, conflict_fraction=0.8)),
    StateSetting("random_heading", dict(n_aircraft=20, n_storms=6, conflict_fraction=0.8)),
    StateSetting(
        "straight", dict(size_nm=(300.0, 300.0), n_aircraft=12, n_storms=7, entry_spread_steps=60)
    ),
    StateSetting(
        "random_walk",
        dict(size_nm=(400.0, 400.0), n_aircraft=20, n_storms=12, entry_spread_steps=80),
    ),
)


def _setting_states(
    cfg: AirspaceConfig, mode: str, n: int, rng: np.random.Generator, num_envs: int, every: int
) -> tuple[np.ndarray, np.ndarray]:
    sim = AirspaceSim(cfg, num_envs=num_envs, seed=int(rng.integers(2**31)))
    sim.reset()
    heads, masks, got = [], [], 0
    while got < n:
        if mode == "random_walk":
            a = rng.uniform(-1.0, 1.0, (sim.E, sim.N))
        else:  # fly toward the exit, turning at most max_turn_deg
            to_exit = sim.exit - sim.pos
            rel = np.rad2deg(np.arctan2(to_exit[..., 0], to_exit[..., 1]) - sim.hdg)
            rel = (rel + 180.0) % 360.0 - 180.0
            a = np.clip(rel / cfg.max_turn_deg, -1.0, 1.0)
        sim.step(a)
        if sim.done.any():
            sim.reset(sim.done)
        if int(sim.t.max()) % every:
            continue
        act = sim.active
        if not act.any():
            continue
        if mode == "random_heading":
            keep = sim.hdg.copy()
            sim.hdg = rng.uniform(0.0, 2 * np.pi, sim.hdg.shape)
            m = sim.action_mask()
            h = sim.hdg
            sim.hdg = keep
        else:
            m = sim.action_mask()
            h = sim.hdg
        heads.append(np.stack([np.sin(h[act]), np.cos(h[act])], -1).astype(np.float32))
        masks.append(m[act])
        got += int(act.sum())
    return np.concatenate(heads)[:n], np.concatenate(masks)[:n]


def sample_states(
    n_states: int,
    *,
    config: AirspaceConfig | None = None,
    settings: Sequence[StateSetting] = DEFAULT_SETTINGS,
    seed: int = 0,
    num_envs: int = 32,
    every: int = 3,
) -> dict[str, torch.Tensor]:
    """Draw ``n_states`` aircraft states (heading and mask) from the simulator.

    Args:
        n_states: how many states in total (split over ``settings`` by weight).
        config: the base config (its mask layout is the one trained for).
        settings: the families of states.
        seed: seed of everything drawn.
        num_envs: scenarios simulated side by side per setting.
        every: read the masks every this many steps (consecutive steps are alike).

    Returns:
        ``{"heading": [n, 2] (sin h, cos h), "mask": [n, n_bins]}``, shuffled.
    """
    if not (isinstance(n_states, int) and n_states > 0):
        raise ValueError(f"n_states={n_states!r} is invalid: expected a positive integer")
    base = config or AirspaceConfig()
    rng = np.random.default_rng(seed)
    wsum = sum(s.weight for s in settings)
    heads, masks = [], []
    for i, s in enumerate(settings):
        n = (
            n_states - sum(len(h) for h in heads)
            if i == len(settings) - 1
            else int(round(n_states * s.weight / wsum))
        )
        if n <= 0:
            continue
        cfg = base.replace(**dict(s.overrides or {}))
        if (cfg.n_probes, cfg.max_turn_deg) != (base.n_probes, base.max_turn_deg):
            raise ValueError(f"setting {s} changes the mask layout of the base config")
        h, m = _setting_states(cfg, s.mode, n, rng, num_envs, every)
        heads.append(h)
        masks.append(m)
    h = np.concatenate(heads)
    m = np.concatenate(masks)
    perm = rng.permutation(len(h))
    return {"heading": torch.from_numpy(h[perm]), "mask": torch.from_numpy(m[perm])}


def sample_actions(
    heading: torch.Tensor,
    mask: torch.Tensor,
    *,
    max_turn_deg: float,
    boundary_fraction: float = 0.0,
    boundary_std: float = 0.02,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """``[n, 1]`` raw actions, uniform in ``[-1, 1]``; a ``boundary_fraction`` of them are
    instead drawn near a bin edge reachable from the state (normal, ``boundary_std``), where
    the filter's decision changes."""
    n = heading.shape[0]
    a = torch.rand(n, 1, generator=generator) * 2.0 - 1.0
    if boundary_fraction > 0:
        h = torch.rad2deg(torch.atan2(heading[:, 0], heading[:, 1])) % 360.0
        w = bin_window(h, mask, max_turn_deg)
        K = w.lo.shape[-1]
        j = torch.randint(0, K, (n, 1), generator=generator)
        edge = w.lo.gather(-1, j) + torch.randn(n, 1, generator=generator) * boundary_std
        pick = torch.rand(n, 1, generator=generator) < boundary_fraction
        a = torch.where(pick, edge.clamp(-1.0, 1.0), a)
    return a


def as_tensordict(
    heading: torch.Tensor, mask: torch.Tensor, action: torch.Tensor, config: AirspaceConfig
) -> TensorDict:
    """A tensordict [n] with the keys a filter reads; the observation holds the heading and
    zeros elsewhere (a filter reads nothing else of it)."""
    n = heading.shape[0]
    ly = obs_layout(config)
    obs = torch.zeros(n, ly["active"].stop, dtype=torch.float32)
    obs[:, ly["heading"]] = heading
    return TensorDict(
        {OBSERVATION_KEY: obs, MASK_KEY: mask.float(), ACTION_KEY: action}, batch_size=[n]
    )


def _grad(out: torch.Tensor, raw: torch.Tensor) -> torch.Tensor | None:
    if not out.requires_grad:
        return None
    (g,) = torch.autograd.grad(out.sum(), raw, allow_unused=True)
    return g


def evaluate_filter(
    filt,
    states: Mapping[str, torch.Tensor],
    *,
    config: AirspaceConfig | None = None,
    actions: torch.Tensor | None = None,
    seed: int = 0,
    batch_size: int = 65536,
) -> dict[str, float]:
    """Safety, preservation and gradient figures of a filter on held-out states.

    For one uniform random raw action per state:

    * ``unsafe_with_safe``: raw actions whose candidate bin is unsafe while a reachable bin
      is safe; ``left_unsafe``: the share of those still unsafe after the filter.
    * ``desired_mean_abs_change``: mean ``|filtered - raw|`` over desired raw actions (and
      the same for undesired ones).
    * ``grad_*``: ``d filtered / d raw`` on desired and undesired actions: the share that is
      finite, the share that is non-zero (``|g| > 1e-6``), and the mean (NaN when the filter
      passes no gradient).
    """
    config = config or AirspaceConfig()
    T = config.max_turn_deg
    heading, mask = states["heading"], states["mask"]
    if actions is None:
        gen = torch.Generator().manual_seed(seed)
        actions = torch.rand(heading.shape[0], 1, generator=gen) * 2.0 - 1.0
    acc: dict[str, float] = {}

    def add(k, v):
        acc[k] = acc.get(k, 0.0) + float(v)

    for i in range(0, heading.shape[0], batch_size):
        h, m = heading[i : i + batch_size], mask[i : i + batch_size]
        raw = actions[i : i + batch_size].clone().requires_grad_(True)
        td = as_tensordict(h, m, raw, config)
        out = filt(td).get(ACTION_KEY)
        g = _grad(out, raw)
        out = out.detach()
        hd = torch.rad2deg(torch.atan2(h[:, 0].double(), h[:, 1].double())) % 360.0
        w = bin_window(hd, m.double(), T)
        tg = filter_targets(raw.detach().double(), w, margin=0.0)
        after = filter_targets(out.double(), w, margin=0.0)
        hard = (tg.cls == 0) & tg.has_safe
        add("n", raw.shape[0])
        add("unsafe_with_safe", hard.sum())
        add("unsafe_left", (hard & (after.cls == 0)).sum())
        add("unsafe_no_safe", ((tg.cls == 0) & ~tg.has_safe).sum())
        change = (out - raw.detach().clamp(-1, 1)).abs()
        for name, c in (("desired", 2), ("undesired", 1)):
            sel = tg.cls == c
            add(f"n_{name}", sel.sum())
            add(f"{name}_abs_change_sum", change[sel].sum())
            add(f"{name}_became_unsafe", (sel & (after.cls == 0)).sum())
            if g is not None:
                gs = g[sel]
                add(f"grad_{name}_finite", torch.isfinite(gs).sum())
                add(f"grad_{name}_nonzero", (gs.abs() > 1e-6).sum())
                add(f"grad_{name}_sum", gs[torch.isfinite(gs)].sum())
    res = {
        "n_states": int(acc["n"]),
        "unsafe_with_safe": int(acc["unsafe_with_safe"]),
        "left_unsafe": acc["unsafe_left"] / max(acc["unsafe_with_safe"], 1),
        "unsafe_no_safe": int(acc["unsafe_no_safe"]),
    }
    for name in ("desired", "undesired"):
        n = max(acc[f"n_{name}"], 1)
        res[f"n_{name}"] = int(acc[f"n_{name}"])
        res[f"{name}_mean_abs_change"] = acc[f"{name}_abs_change_sum"] / n
        res[f"{name}_became_unsafe"] = acc[f"{name}_became_unsafe"] / n
        if f"grad_{name}_finite" in acc:
            res[f"grad_{name}_finite"] = acc[f"grad_{name}_finite"] / n
            res[f"grad_{name}_nonzero"] = acc[f"grad_{name}_nonzero"] / n
            res[f"grad_{name}_mean"] = acc[f"grad_{name}_sum"] / n
        else:
            res[f"grad_{name}_finite"] = float("nan")
            res[f"grad_{name}_nonzero"] = 0.0
            res[f"grad_{name}_mean"] = float("nan")
    return res


def iter_batches(
    states: Mapping[str, torch.Tensor], batch_size: int, generator: torch.Generator
) -> Iterable[tuple[torch.Tensor, torch.Tensor]]:
    """Endless random mini-batches of (heading, mask)."""
    n = states["heading"].shape[0]
    while True:
        idx = torch.randint(0, n, (batch_size,), generator=generator)
        yield states["heading"][idx], states["mask"][idx]
