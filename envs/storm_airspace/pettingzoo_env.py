"""The storm airspace as a PettingZoo :class:`~pettingzoo.ParallelEnv` (one scenario).

Every aircraft is an agent, ``"aircraft_0"`` .. ``"aircraft_{N-1}"``. All of them are in
``agents`` from the reset on, also those still waiting for their entry step (their actions are
ignored and their observation has ``active = 0``); an aircraft leaves ``agents`` in the step
after it ends (reached its exit, lost separation, left the airspace or timed out), as the
PettingZoo API asks. See docs/pettingzoo.md.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from .config import AirspaceConfig, preset_config
from .outcomes import Outcome
from .scenario import Scenario, as_scenario
from .sim import AirspaceSim

__all__ = ["StormAirspaceParallelEnv", "parallel_env", "observation_bounds"]

RENDER_MODES = ("human", "rgb_array")


def _make_config(
    config: AirspaceConfig | Mapping | None, preset: str | None, overrides: dict
) -> AirspaceConfig:
    base = preset_config(preset) if preset is not None else AirspaceConfig()
    if isinstance(config, AirspaceConfig):
        base = config
    elif isinstance(config, Mapping):
        base = base.replace(**dict(config))
    elif config is not None:
        raise ValueError(
            f"config={config!r} is invalid: expected an AirspaceConfig, a dict of its fields "
            "or None"
        )
    return base.replace(**overrides) if overrides else base


def observation_bounds(sim: AirspaceSim) -> tuple[np.ndarray, np.ndarray]:
    """Per-component (low, high) of the local observation vector of ``sim``.

    Components that the simulator clips or normalises get their exact range; storm speeds and
    sizes get the largest the config (and a replayed scenario) can produce. Position and exit
    vector are unbounded: an aircraft's last observation, after it left the box, lies outside
    it, by an amount the position noise does not cap.
    """
    cfg = sim.cfg
    ly = sim.layout
    low = np.full(sim.obs_dim, -np.inf, np.float64)
    high = np.full(sim.obs_dim, np.inf, np.float64)

    def put(name, lo, hi, sub=slice(None)):
        idx = np.arange(ly[name].start, ly[name].stop)[sub]
        low[idx], high[idx] = lo, hi

    put("heading", -1.0, 1.0)
    put("speed", 0.0, 1.0)
    put("exit_distance", 0.0, np.inf)
    put("exit_bearing_rel", -1.0, 1.0)
    put("probes", 0.0, 1.0)
    put("time", 0.0, 1.0)
    put("active", 0.0, 1.0)
    pr = cfg.probe_range_nm
    max_speed_kt = cfg.storm_speed_kt[1]
    max_a = cfg.storm_semi_major_nm[1]
    if sim.scenario is not None and sim.scenario.n_storms:
        sc = sim.scenario
        max_speed_kt = max(max_speed_kt, float(np.hypot(*sc.storm_velocity_kt.T).max()))
        max_a = max(max_a, float(sc.storm_semi_major_nm.max()))
    # storm features: rel (2), velocity (2), a, b, sin/cos of 2*angle, distance, present
    v_max = max_speed_kt / cfg.speed_kt * 4.0  # as normalised by observe()
    per = [(-3, 3), (-3, 3), (-v_max, v_max), (-v_max, v_max), (0, max_a / pr),
           (0, max_a / pr), (-1, 1), (-1, 1), (-1, 3), (0, 1)]  # fmt: skip
    for k in range(cfg.n_obs_storms):
        for f, (lo, hi) in enumerate(per):
            put("storms", lo, hi, slice(10 * k + f, 10 * k + f + 1))
    # aircraft features: rel (2), relative heading vector (2), distance, present
    per = [(-3, 3), (-3, 3), (-2, 2), (-2, 2), (0, 3), (0, 1)]
    for k in range(cfg.n_obs_aircraft):
        for f, (lo, hi) in enumerate(per):
            put("aircraft", lo, hi, slice(6 * k + f, 6 * k + f + 1))
    # float32 rounding of values at a bound must not fall outside the Box
    slack = 1e-5 * np.maximum(1.0, np.abs(np.where(np.isfinite(high), high, 0.0)))
    return (low - slack).astype(np.float32), (high + slack).astype(np.float32)


class StormAirspaceParallelEnv(ParallelEnv):
    """Aircraft rerouting around moving storm cells, as a PettingZoo ParallelEnv.

    One scenario (an :class:`~storm_airspace.AirspaceSim` with ``num_envs=1``), every aircraft
    an agent. Each step, every agent in ``agents`` may give a heading change in [-1, 1]
    (times ``max_turn_deg``, positive to the right); a missing action means fly straight.

    * ``observation_space(agent)``: a float32 ``Box`` of the local observation vector
      (layout: ``storm_airspace.obs_layout``).
    * ``action_space(agent)``: ``Box(-1, 1, (1,), float32)``.
    * ``infos[agent]``: ``heading_mask`` (float32 [n_probes]: 0 unsafe, 0.5 undesired, 1
      desired heading bin), ``outcome`` (a code of ``storm_airspace.OUTCOMES``), ``active``
      (entered and not yet finished) and ``cost`` (1.0 in a step with loss of separation).
    * ``terminations``: the aircraft reached its exit, lost separation or left the airspace;
      ``truncations``: the episode's step cap ended it.
    * ``state()``: the global state vector (``state_space``), for centralised critics.

    Args:
        preset: a named scenario family (``storm_airspace.PRESETS``) used as the base config.
        scenario: replay this scenario on every reset (a path to a YAML/JSON file, a dict in
            the file format, or a :class:`~storm_airspace.Scenario`).
        render_mode: ``None``, ``"rgb_array"`` (``render()`` returns an [H, W, 3] uint8 image)
            or ``"human"`` (draws into a matplotlib window; headless it just draws).
        seed: seed of scenario generation and position noise; ``reset(seed=...)`` re-seeds.
        config: an :class:`~storm_airspace.AirspaceConfig` or a dict of its fields.
        **overrides: AirspaceConfig fields, e.g. ``n_aircraft=4``.

    Example:
        >>> env = StormAirspaceParallelEnv(preset="paper-n4", seed=0)
        >>> obs, infos = env.reset(seed=1)
        >>> sorted(obs)[:2]
        ['aircraft_0', 'aircraft_1']
        >>> actions = {a: env.action_space(a).sample() for a in env.agents}
        >>> obs, rewards, terminations, truncations, infos = env.step(actions)
        >>> infos["aircraft_0"]["heading_mask"].shape
        (12,)
    """

    metadata = {
        "render_modes": list(RENDER_MODES),
        "name": "storm_airspace_v0",
        "render_fps": 10,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        *,
        preset: str | None = None,
        scenario: str | Path | Mapping | Scenario | None = None,
        render_mode: str | None = None,
        seed: int | None = None,
        config: AirspaceConfig | Mapping | None = None,
        **overrides: Any,
    ) -> None:
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(
                f"render_mode={render_mode!r} is invalid: expected None or one of "
                f"{list(RENDER_MODES)}"
            )
        cfg = _make_config(config, preset, overrides)
        self.sim = AirspaceSim(cfg, num_envs=1, scenario=as_scenario(scenario), seed=seed)
        self.config = self.sim.cfg
        self.render_mode = render_mode
        self.possible_agents = [f"aircraft_{i}" for i in range(self.sim.N)]
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        low, high = observation_bounds(self.sim)
        self._obs_space = {a: spaces.Box(low, high, dtype=np.float32) for a in self.possible_agents}
        self._act_space = {
            a: spaces.Box(-1.0, 1.0, (1,), dtype=np.float32) for a in self.possible_agents
        }
        self.observation_spaces = self._obs_space
        self.action_spaces = self._act_space
        self.state_space = spaces.Box(-np.inf, np.inf, (self.sim.state_dim,), dtype=np.float32)
        self._obs: dict[str, np.ndarray] | None = None
        self._recorder = None
        self._fig = None
        self._rgb_ax = None

    # ------------------------------------------------------------------ spaces
    def _check_agent(self, agent: str) -> None:
        if agent not in self._index:
            raise ValueError(
                f"agent={agent!r} is unknown: expected one of 'aircraft_0'..."
                f"'aircraft_{self.sim.N - 1}'"
            )

    def observation_space(self, agent: str) -> spaces.Box:
        self._check_agent(agent)
        return self._obs_space[agent]

    def action_space(self, agent: str) -> spaces.Box:
        self._check_agent(agent)
        return self._act_space[agent]

    # ------------------------------------------------------------------ API
    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        """Start a new scenario (a replayed one if the env was given a ``scenario``).

        Args:
            seed: re-seed scenario generation and position noise first.
            options: unused (accepted for the API).
        """
        if seed is not None:
            self.sim.seed(seed)
        self.sim.reset()
        self.agents = list(self.possible_agents)
        self._obs = self.sim.observe()
        if self.render_mode is not None:
            from .render import TrajectoryRecorder

            if self._recorder is None:
                self._recorder = TrajectoryRecorder(self.sim)
            self._recorder()
        live = range(self.sim.N)
        cost = np.zeros(self.sim.N)
        if self.render_mode == "human":
            self.render()
        return self._observations(live), self._infos(live, cost)

    def step(self, actions: Mapping[str, Any]):
        """Advance the scenario by one step.

        Args:
            actions: agent name -> heading change in [-1, 1] (a number or a shape-(1,) array);
                values outside are clipped, NaN or Inf raise ``ValueError``. Agents without an
                action fly straight; an action for an agent not in ``agents`` raises.

        Returns:
            ``(observations, rewards, terminations, truncations, infos)``, each a dict over
            the agents that were in ``agents`` before this step (those that ended in it
            included, with their last observation and reward).
        """
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        if not self.agents:
            raise RuntimeError("every aircraft has finished: call reset() to start a new episode")
        a = np.zeros((1, self.sim.N))
        live_set = set(self.agents)
        for agent, act in actions.items():
            if agent not in live_set:
                self._check_agent(agent)
                raise ValueError(
                    f"action for {agent!r}, which is not in agents (it has finished); "
                    f"agents: {self.agents}"
                )
            arr = np.asarray(act, dtype=np.float64).reshape(-1)
            if arr.size != 1:
                raise ValueError(
                    f"action for {agent!r} has shape {np.shape(act)}: expected a number or "
                    "shape (1,)"
                )
            if not np.isfinite(arr[0]):
                raise ValueError(
                    f"action for {agent!r} is {arr[0]}: actions must be finite numbers in [-1, 1]"
                )
            a[0, self._index[agent]] = arr[0]
        live = [self._index[ag] for ag in self.agents]
        reward, cost = self.sim.step(a)
        self._obs = self.sim.observe()
        if self._recorder is not None:
            self._recorder()
        oc = self.sim.outcome[0]
        obs = self._observations(live)
        rewards = {self.possible_agents[i]: float(reward[0, i]) for i in live}
        terms = {
            self.possible_agents[i]: bool(oc[i] not in (Outcome.FLYING, Outcome.TIMEOUT))
            for i in live
        }
        truncs = {self.possible_agents[i]: bool(oc[i] == Outcome.TIMEOUT) for i in live}
        infos = self._infos(live, cost[0])
        self.agents = [ag for ag in self.agents if oc[self._index[ag]] == Outcome.FLYING]
        if self.render_mode == "human":
            self.render()
        return obs, rewards, terms, truncs, infos

    def _observations(self, live) -> dict[str, np.ndarray]:
        o = self._obs["observation"][0]
        return {self.possible_agents[i]: o[i].copy() for i in live}

    def _infos(self, live, cost) -> dict[str, dict]:
        mask = self._obs["action_mask"][0]
        active = self._obs["active"][0]
        oc = self.sim.outcome[0]
        return {
            self.possible_agents[i]: {
                # not "action_mask": PettingZoo's AEC tools and TorchRL's wrapper read that
                # key as a mask over a discrete action space
                "heading_mask": mask[i].copy(),
                "outcome": int(oc[i]),
                "active": bool(active[i]),
                "cost": float(cost[i]),
            }
            for i in live
        }

    def state(self) -> np.ndarray:
        """The global state [state_dim] (every aircraft and storm, the time), float32."""
        if self._obs is None:
            raise RuntimeError("call reset() before state()")
        return self._obs["state"][0].copy()

    # ------------------------------------------------------------------ rendering
    def render(self) -> np.ndarray | None:
        """``"rgb_array"``: the current moment as an [H, W, 3] uint8 image; ``"human"``: draw
        it into a matplotlib window (nothing is shown on a non-interactive backend); without
        a render mode: warn and return None."""
        if self.render_mode is None:
            import warnings

            warnings.warn(
                "render() called without a render_mode; pass render_mode='rgb_array' or "
                "'human' to the constructor",
                stacklevel=2,
            )
            return None
        if self._recorder is None:
            raise RuntimeError("call reset() before render()")
        from . import render as R

        rec = self._recorder.recording
        if self.render_mode == "rgb_array":
            if self._rgb_ax is None:  # one off-screen figure, redrawn on every call
                self._rgb_ax = R._new_frame_axes(520)
            R.draw_frame(rec, -1, self._rgb_ax)
            canvas = self._rgb_ax.figure.canvas
            canvas.draw()
            return np.asarray(canvas.buffer_rgba())[..., :3].copy()
        import matplotlib.pyplot as plt

        if self._fig is None or not plt.fignum_exists(self._fig.number):
            self._fig = plt.figure("storm_airspace_v0", figsize=(6, 6))
            self._ax = self._fig.add_subplot(1, 1, 1)
        R.draw_frame(rec, -1, self._ax)
        self._fig.canvas.draw_idle()
        if _interactive_backend():
            plt.pause(1.0 / self.metadata["render_fps"])
        return None

    def close(self) -> None:
        self._rgb_ax = None
        if self._fig is not None:
            import matplotlib.pyplot as plt

            plt.close(self._fig)
            self._fig = None


def _interactive_backend() -> bool:
    import matplotlib

    try:  # matplotlib >= 3.9
        from matplotlib.backends import BackendFilter, backend_registry

        interactive = backend_registry.list_builtin(BackendFilter.INTERACTIVE)
    except ImportError:  # older matplotlib
        from matplotlib.rcsetup import interactive_bk as interactive
    return matplotlib.get_backend().lower() in {b.lower() for b in interactive}


def parallel_env(
    *,
    preset: str | None = None,
    scenario: str | Path | Mapping | Scenario | None = None,
    render_mode: str | None = None,
    seed: int | None = None,
    **config: Any,
) -> StormAirspaceParallelEnv:
    """Make the storm-airspace PettingZoo ParallelEnv (see :class:`StormAirspaceParallelEnv`).

    Example:
        >>> import storm_airspace
        >>> env = storm_airspace.parallel_env(preset="paper-n8", render_mode="rgb_array")
        >>> obs, infos = env.reset(seed=0)
        >>> env.render().shape[2]
        3
    """
    return StormAirspaceParallelEnv(
        preset=preset, scenario=scenario, render_mode=render_mode, seed=seed, **config
    )
