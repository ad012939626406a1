"""StormAirspaceEnv: the TorchRL EnvBase over the numpy storm-airspace simulator."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from storm_airspace import (
    AirspaceConfig,
    AirspaceSim,
    Outcome,
    Scenario,
    as_scenario,
    make_config,  # re-exported: its home is storm_airspace.config
)
from storm_airspace.render import TrajectoryRecorder
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_maf import keys

__all__ = ["StormAirspaceEnv", "make_config"]

#: the multi-agent group (kept here for existing imports; the table is torchrl_maf.keys)
GROUP = keys.GROUP


#: outcome codes as plain ints (an enum member's lookup costs more than the comparison)
_FLYING, _TIMEOUT = int(Outcome.FLYING), int(Outcome.TIMEOUT)
#: TensorDict's constructor without its per-entry checks (tensordict's own internal fast
#: path), where this tensordict version has it
_NEW_UNSAFE = getattr(TensorDict, "_new_unsafe", None)


def _tensordict(source: dict, batch_size: torch.Size, device: torch.device) -> TensorDict:
    """A TensorDict of ``source`` (tensors of the right shapes and device, or TensorDicts)."""
    if _NEW_UNSAFE is not None:
        return _NEW_UNSAFE(source, batch_size=batch_size, device=device)
    return TensorDict(source, batch_size=batch_size, device=device)


class StormAirspaceEnv(EnvBase):
    """Many aircraft rerouting around moving storm cells, as a batched multi-agent EnvBase.

    The batch is ``[num_envs]`` independent scenarios; the aircraft form the group
    ``"agents"`` with batch ``[num_envs, n_aircraft]``. Keys:

    * ``("agents", "observation")`` [E, N, obs]: local observation (docs/environment.md).
    * ``("agents", "action")`` [E, N, 1]: heading change in [-1, 1] (times ``max_turn_deg``,
      positive to the right). Values outside are clipped; NaN or Inf raise ``ValueError``.
    * ``("agents", "action_mask")`` [E, N, 12]: 0 unsafe, 0.5 undesired, 1 desired heading bin.
    * ``("agents", "active")`` [E, N, 1] bool: the aircraft has entered and not finished.
    * ``("agents", "reward")``, ``("agents", "cost")`` [E, N, 1]: Eq. 12 reward; 1 in a step
      with loss of separation.
    * ``("agents", "outcome")`` [E, N, 1] int64: a :class:`storm_airspace.Outcome` code (0
      flying or waiting, 1 reached, 2 aircraft LOS, 3 storm LOS, 4 left airspace, 5 timeout).
    * ``("agents", "done" | "terminated" | "truncated")`` [E, N, 1]: per-aircraft flags, kept
      True once the aircraft has finished. They are observations, not done keys, so that a
      finished aircraft does not trigger a reset of the scenario it belongs to.
    * ``"state"`` [E, state]: global state for centralised critics.
    * ``"done" | "terminated" | "truncated"`` [E, 1]: the whole scenario finished (truncated
      when the step cap ended it).

    Every key is a constant of :mod:`torchrl_maf.keys`. What callers need of the simulator
    (the observation layout, the random stream, per-aircraft outcomes and metrics, a trajectory
    recorder) is exposed here; ``env.sim`` stays for the code that still reads it directly.

    Args:
        config: an :class:`storm_airspace.AirspaceConfig` or a dict of its fields.
        num_envs: scenarios run side by side (the batch size).
        scenario: replay this scenario on every reset (a path to a YAML/JSON file, a dict in
            the file format, or a :class:`storm_airspace.Scenario`).
        preset: a named scenario family (``storm_airspace.PRESETS``) used as the base config.
        device: torch device of the produced tensors (the simulator runs on the CPU).
        seed: seed of scenario generation and position noise.
        sim_threads: threads of the simulator's compiled kernels, each on a chunk of the
            scenarios, with the same results (None: ``STORM_AIRSPACE_THREADS``, else 1; see
            docs/environment.md). Worth it at large ``num_envs * n_aircraft`` on free cores.
        **config_overrides: AirspaceConfig fields, e.g. ``n_aircraft=4``.

    Example:
        >>> env = StormAirspaceEnv(num_envs=4, n_aircraft=3, seed=0)
        >>> td = env.rollout(5)
        >>> td["agents", "observation"].shape[:3]
        torch.Size([4, 5, 3])
    """

    def __init__(
        self,
        config: AirspaceConfig | dict | None = None,
        *,
        num_envs: int = 1,
        scenario: str | Path | dict | Scenario | None = None,
        preset: str | None = None,
        device: str | torch.device = "cpu",
        seed: int | None = None,
        sim_threads: int | None = None,
        **config_overrides: Any,
    ) -> None:
        if not isinstance(num_envs, int) or isinstance(num_envs, bool) or num_envs < 1:
            raise ValueError(f"num_envs={num_envs!r} is invalid: expected an integer >= 1")
        cfg = make_config(config, preset=preset, **config_overrides)
        if scenario is not None and not isinstance(scenario, (str, Path, dict, Scenario)):
            raise TypeError(
                f"scenario={scenario!r}: expected a path, a dict or a storm_airspace.Scenario"
            )
        scenario = as_scenario(scenario)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.sim = AirspaceSim(
            cfg, num_envs=num_envs, scenario=scenario, seed=seed, threads=sim_threads
        )
        self.config = self.sim.cfg
        self.n_agents = self.sim.N
        self.num_envs = num_envs
        self._shapes: tuple[torch.Size, torch.Size] | None = None  # (E,), (E, N)
        self._make_specs()
        if seed is not None:
            self.set_seed(seed)

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        E, N, B = self.num_envs, self.sim.N, self.sim.B
        dev = self.device
        flag = lambda shape: Categorical(2, shape=shape, dtype=torch.bool, device=dev)  # noqa: E731
        agents_obs = Composite(
            observation=Unbounded((E, N, self.sim.obs_dim), dtype=torch.float32, device=dev),
            action_mask=Bounded(0.0, 1.0, (E, N, B), dtype=torch.float32, device=dev),
            active=flag((E, N, 1)),
            cost=Bounded(0.0, 1.0, (E, N, 1), dtype=torch.float32, device=dev),
            outcome=Categorical(len(Outcome), shape=(E, N, 1), dtype=torch.int64, device=dev),
            done=flag((E, N, 1)),
            terminated=flag((E, N, 1)),
            truncated=flag((E, N, 1)),
            shape=(E, N),
            device=dev,
        )
        self.observation_spec = Composite(
            {
                keys.GROUP: agents_obs,
                keys.STATE: Unbounded((E, self.sim.state_dim), dtype=torch.float32, device=dev),
            },
            shape=(E,),
            device=dev,
        )
        self.action_spec = Composite(
            {
                keys.GROUP: Composite(
                    action=Bounded(-1.0, 1.0, (E, N, 1), dtype=torch.float32, device=dev),
                    shape=(E, N),
                    device=dev,
                )
            },
            shape=(E,),
            device=dev,
        )
        self.reward_spec = Composite(
            {
                keys.GROUP: Composite(
                    reward=Unbounded((E, N, 1), dtype=torch.float32, device=dev),
                    shape=(E, N),
                    device=dev,
                )
            },
            shape=(E,),
            device=dev,
        )
        self.done_spec = Composite(
            done=flag((E, 1)),
            terminated=flag((E, 1)),
            truncated=flag((E, 1)),
            shape=(E,),
            device=dev,
        )

    # ------------------------------------------------------------------ core
    def _output(
        self,
        reward: np.ndarray | None = None,
        cost: np.ndarray | None = None,
        envs: np.ndarray | None = None,
    ) -> TensorDict:
        """The observation (and reward) TensorDict of the simulator's state now.

        Every array handed to torch here is fresh (``observe`` allocates its outputs and
        copies ``active``; the flags and casts below are new arrays), so the zero-copy
        tensors never share memory with the simulator's arrays, which it updates in place:
        TorchRL collectors keep references to past outputs. The TensorDicts are built
        without TensorDict's per-entry checks: the shapes are the specs' by construction
        (tests/test_torchrl_env.py runs ``check_env_specs``).
        """
        sim = self.sim
        E, N = self.num_envs, sim.N
        if envs is None or envs.all():
            o = sim.observe()
        else:
            # a partial reset: TorchRL keeps only the reset rows, so observe just those
            rows = np.flatnonzero(envs)
            sub = sim.observe(envs=rows)
            o = {}
            for k, v in sub.items():
                full = np.zeros((E,) + v.shape[1:], v.dtype)
                full[rows] = v
                o[k] = full
        oc = sim.outcome.copy()  # never share memory with the simulator's arrays
        a_done = oc != _FLYING
        a_trunc = oc == _TIMEOUT
        cost = (
            np.zeros((E, N, 1), np.float32)
            if cost is None
            else cost.astype(np.float32)[..., None]  # a new array, whatever the dtype
        )
        dev = self.device
        if dev.type == "cpu":
            t = torch.from_numpy  # every array below is fresh
        else:
            t = lambda x: torch.from_numpy(x).to(dev)  # noqa: E731
        c = np.ascontiguousarray  # a no-op on the compiled observe's arrays
        agents = {
            "observation": t(c(o["observation"])),
            "action_mask": t(c(o["action_mask"])),
            "active": t(c(o["active"][..., None])),
            "cost": t(cost),
            "outcome": t(oc[..., None]),
            "done": t(a_done[..., None]),
            "terminated": t((a_done & ~a_trunc)[..., None]),
            "truncated": t(a_trunc[..., None]),
        }
        if reward is not None:
            agents["reward"] = t(reward.astype(np.float32)[..., None])
        done = a_done.all(-1)
        trunc = done & (sim.t >= sim.cfg.episode_steps)
        shapes = getattr(self, "_shapes", None)
        if shapes is None or shapes[0][0] != E:
            shapes = self._shapes = (torch.Size((E,)), torch.Size((E, N)))
        return _tensordict(
            {
                keys.GROUP: _tensordict(agents, shapes[1], dev),
                keys.STATE: t(c(o["state"])),
                keys.DONE: t(done[:, None]),
                keys.TERMINATED: t((done & ~trunc)[:, None]),
                keys.TRUNCATED: t(trunc[:, None]),
            },
            shapes[0],
            dev,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None:
            r = tensordict.get("_reset", None)
            if r is not None:
                mask = r.reshape(self.num_envs, -1).any(-1).cpu().numpy()
        self.sim.reset(mask)
        return self._output(envs=mask)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(keys.ACTION)
        expected = (self.num_envs, self.sim.N, 1)
        if tuple(action.shape) != expected:
            raise ValueError(
                f"('agents', 'action') has shape {tuple(action.shape)}; expected {expected}"
            )
        a = action.detach().to("cpu", torch.float64).numpy()[..., 0]
        if not np.all(np.isfinite(a)):
            bad = np.argwhere(~np.isfinite(a))[0]
            raise ValueError(
                f"('agents', 'action') contains {a[tuple(bad)]} at (env, aircraft) "
                f"{tuple(int(x) for x in bad)}; actions must be finite numbers in [-1, 1]"
            )
        reward, cost = self.sim.step(a)
        return self._output(reward, cost)

    def _set_seed(self, seed: int | None) -> None:
        self.sim.seed(seed)

    # ------------------------------------------------------------------ the simulator
    # What code outside the env reads of the simulator, so that it need not reach into
    # ``env.sim``. Arrays are copies: the simulator updates its own in place.
    @property
    def obs_layout(self) -> dict[str, slice]:
        """Named slices of ``("agents", "observation")`` (``storm_airspace.obs_layout``)."""
        return dict(self.sim.layout)

    @property
    def obs_dim(self) -> int:
        """Length of ``("agents", "observation")``."""
        return int(self.sim.obs_dim)

    @property
    def state_dim(self) -> int:
        """Length of ``"state"``."""
        return int(self.sim.state_dim)

    @property
    def rng(self) -> np.random.Generator:
        """The numpy stream the simulator draws scenarios (on reset) and position noise from.

        Set it to draw the next resets from a stream of your own, e.g. the same scenarios for
        every method of an evaluation (``env.rng = np.random.default_rng(seed)``).
        """
        return self.sim.rng

    @rng.setter
    def rng(self, rng: np.random.Generator) -> None:
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng={rng!r}: expected a numpy.random.Generator")
        self.sim.rng = rng

    def rng_state(self) -> dict:
        """The state of :attr:`rng` (a picklable dict), for checkpoints."""
        return self.sim.rng.bit_generator.state

    def set_rng_state(self, state: dict) -> None:
        """Restore what :meth:`rng_state` returned."""
        self.sim.rng.bit_generator.state = state

    def outcomes(self) -> np.ndarray:
        """[E, N] int64 :class:`storm_airspace.Outcome` codes of every aircraft now."""
        return self.sim.outcome.copy()

    def metrics(self) -> dict[str, np.ndarray]:
        """Per-aircraft metrics [E, N] of the current episodes (``AirspaceSim.metrics``):
        ``outcome``, ``flown_nm``, ``straight_nm``, ``heading_changes``, ``first_violation``."""
        return self.sim.metrics()

    @property
    def all_done(self) -> bool:
        """Whether every aircraft of every scenario has an outcome."""
        return bool(self.sim.done.all())

    @property
    def positions(self) -> np.ndarray:
        """[E, N, 2] float64 aircraft positions (NM, x east, y north) now; a waiting
        aircraft sits at its entry point, a finished one where it ended."""
        return self.sim.pos.copy()

    @property
    def headings_rad(self) -> np.ndarray:
        """[E, N] float64 compass headings (rad, 0 north, clockwise) now."""
        return self.sim.hdg.copy()

    @property
    def exits(self) -> np.ndarray:
        """[E, N, 2] float64 exit points (NM) of the current scenarios."""
        return self.sim.exit.copy()

    @property
    def entry_steps(self) -> np.ndarray:
        """[E, N] int64 step at which each aircraft of the current scenarios enters."""
        return self.sim.entry_step.copy()

    @property
    def time_steps(self) -> np.ndarray:
        """[E] int64 steps elapsed in each scenario's current episode."""
        return self.sim.t.copy()

    def storm_distance_nm(self, points: np.ndarray | None = None) -> np.ndarray:
        """[E, N, S] distance (NM) of every aircraft, or of ``points`` [E, N, 2] (e.g.
        :attr:`exits`), to every storm ellipse of its scenario now (0 inside; no buffer)."""
        if points is None:
            return self.sim._storm_dist()
        pts = np.asarray(points, dtype=np.float64)
        if pts.shape != self.sim.pos.shape:
            raise ValueError(f"points has shape {pts.shape}; expected {self.sim.pos.shape}")
        return self.sim._storm_dist(pts)

    def recorder(self, env_index: int = 0) -> TrajectoryRecorder:
        """A :class:`storm_airspace.render.TrajectoryRecorder` of scenario ``env_index``: call
        it after every reset and step; its ``recording`` is the episode so far."""
        return TrajectoryRecorder(self.sim, env_index=env_index)
