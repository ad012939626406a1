"""``torchrl-maf bench env``: StormAirspaceEnv throughput and its ratio to TorchRL's floor.

For each ``num_envs`` E and aircraft count N it times, in one process and interleaved:

* ``step``: ``env.step(td)`` on a fixed action,
* ``step_and_maybe_reset``: the loop a collector runs (finished scenarios restart),
* the same two loops on a *floor* env: an EnvBase with the same batch, specs and key layout
  whose ``_step`` returns zeros, i.e. what TorchRL itself costs per step,
* the simulator alone (``sim.step`` + ``sim.observe``) and, inside ``observe``, the
  action mask and the probes, so the report can say where the time goes.

Each point runs with the simulator implementations of ``--kernels`` (``numba``: the compiled
kernels, ``numpy``: the reference code; default: what ``STORM_AIRSPACE_KERNELS`` selects),
one after the other in the same process. Every scenario is first flown for ``--warmup``
steps so that the aircraft are in the air. Numbers are medians over ``--repeats`` blocks of
``--steps`` steps (the fastest block is kept too, as a steadier estimate on a shared
machine); agent-steps per second is ``E * N`` divided by the median time of one step, and
microseconds per aircraft-step its inverse. N = 8 uses the ``paper-n8`` preset, N = 45 the
``scale-600`` preset (600 NM box); other N use the default 200 NM box.

    torchrl-maf bench env                                   # the default points (--points)
    torchrl-maf bench env --kernels numba,numpy             # both implementations
    torchrl-maf bench env --num-envs 256 --n-aircraft 8     # the target point only
    torchrl-maf bench env --profile                         # cProfile of one step, E=256 N=8

The kernels run on ``STORM_AIRSPACE_THREADS`` threads (unset: 1); the kernels column then
reads e.g. ``numba x2``. The floor is TorchRL's own code, one thread either way.
"""

from __future__ import annotations

import argparse
import contextlib
import cProfile
import io
import json
import os
import pstats
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from storm_airspace.sim import KERNELS_ENV
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase

from torchrl_maf._text import ArgumentParser, plain
from torchrl_maf.envs.storm_airspace_env import GROUP, StormAirspaceEnv

__all__ = ["FloorEnv", "make_env", "bench_point", "main", "DEFAULT_POINTS"]

#: aircraft count -> preset used for it
PRESET_FOR_N = {4: "paper-n4", 6: "paper-n6", 8: "paper-n8", 45: "scale-600"}
#: the default (E, N) points: the target point (E = 256, N = 8) and its growth series
#: in N at E = 64
DEFAULT_POINTS = ((256, 8), (64, 8), (64, 45), (64, 100), (64, 200))
#: the simulator's implementations (storm_airspace.sim.KERNELS)
KERNEL_NAMES = ("numba", "numpy")


class FloorEnv(EnvBase):
    """An EnvBase with the batch, specs and key layout of ``ref`` that returns zeros.

    Its ``_step`` and ``_reset`` build the same nested TensorDict as
    :class:`StormAirspaceEnv` (fresh tensors each call), with no simulation behind them:
    the time of one of its steps is what TorchRL itself costs, the floor of any env.

    Args:
        ref: the env whose specs and layout to copy.

    Example:
        >>> env = StormAirspaceEnv(num_envs=2, n_aircraft=3)
        >>> floor = FloorEnv(ref=env)
        >>> td = floor.rand_step(floor.reset())
        >>> float(td["next", "agents", "reward"].abs().sum())
        0.0
    """

    def __init__(self, *, ref: StormAirspaceEnv) -> None:
        super().__init__(device=ref.device, batch_size=ref.batch_size)
        self.observation_spec = ref.observation_spec.clone()
        self.action_spec = ref.action_spec.clone()
        self.reward_spec = ref.reward_spec.clone()
        self.done_spec = ref.done_spec.clone()
        E = ref.batch_size[0]
        self._shape_agents = (E, ref.n_agents)
        obs = self.observation_spec
        self._agent_keys = [
            (k, obs[GROUP, k].shape, obs[GROUP, k].dtype) for k in obs[GROUP].keys()
        ]
        self._state = (obs["state"].shape, obs["state"].dtype)
        self._reward = self.reward_spec[GROUP, "reward"].shape

    def _zeros(self, reward: bool) -> TensorDict:
        dev = self.device
        agents = {k: torch.zeros(s, dtype=d, device=dev) for k, s, d in self._agent_keys}
        if reward:
            agents["reward"] = torch.zeros(self._reward, device=dev)
        E = self.batch_size[0]
        return TensorDict(
            {
                GROUP: TensorDict(agents, batch_size=self._shape_agents, device=dev),
                "state": torch.zeros(self._state[0], dtype=self._state[1], device=dev),
                "done": torch.zeros(E, 1, dtype=torch.bool, device=dev),
                "terminated": torch.zeros(E, 1, dtype=torch.bool, device=dev),
                "truncated": torch.zeros(E, 1, dtype=torch.bool, device=dev),
            },
            batch_size=self.batch_size,
            device=dev,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        return self._zeros(reward=False)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._zeros(reward=True)

    def _set_seed(self, seed: int | None) -> None:
        pass


@contextlib.contextmanager
def _kernels_env(kernels: str | None):
    """``STORM_AIRSPACE_KERNELS`` set to ``kernels`` (None: left as it is) while inside."""
    old = os.environ.get(KERNELS_ENV)
    if kernels is not None:
        os.environ[KERNELS_ENV] = kernels
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(KERNELS_ENV, None)
        else:
            os.environ[KERNELS_ENV] = old


def make_env(
    num_envs: int, n_aircraft: int, seed: int = 0, kernels: str | None = None
) -> StormAirspaceEnv:
    """The benchmarked env: the preset of ``PRESET_FOR_N`` or the default box with N aircraft,
    its simulator on ``kernels`` (``"numba"``, ``"numpy"``; None: the default choice)."""
    with _kernels_env(kernels):
        if n_aircraft in PRESET_FOR_N:
            return StormAirspaceEnv(preset=PRESET_FOR_N[n_aircraft], num_envs=num_envs, seed=seed)
        return StormAirspaceEnv(num_envs=num_envs, n_aircraft=n_aircraft, seed=seed)


def _median_step_s(fn: Callable[[], None], steps: int) -> float:
    t0 = time.perf_counter()
    for _ in range(steps):
        fn()
    return (time.perf_counter() - t0) / steps


def bench_point(
    num_envs: int,
    n_aircraft: int,
    *,
    steps: int = 20,
    repeats: int = 5,
    warmup: int = 30,
    seed: int = 0,
    kernels: str | None = None,
) -> dict:
    """Time one (E, N) point on one simulator implementation; returns milliseconds per step
    of every loop, the ratios to the floor and microseconds per aircraft-step."""
    env = make_env(num_envs, n_aircraft, seed, kernels)
    floor = FloorEnv(ref=env)
    actions = _ActionBank(env.action_spec[GROUP, "action"].shape, seed)
    state = _warm_up(env, floor, actions, warmup)
    sim = env.sim
    times = _time_loops(_loops(env, floor, sim, actions, state), sim, steps, repeats)
    kernels_used = sim.kernels if sim.threads == 1 else f"{sim.kernels} x{sim.threads}"
    return _point_result(num_envs, n_aircraft, kernels_used, times, steps, repeats)


class _ActionBank:
    """A bank of gentle random turns, cycled: headings wander a little, and scenarios end at
    different times by reaching exits, LOS or the cap (a fixed action would fly circles and
    time every scenario out at once)."""

    def __init__(self, shape: torch.Size, seed: int) -> None:
        gen = torch.Generator().manual_seed(seed)
        self.bank = [(torch.rand(shape, generator=gen) * 0.6 - 0.3).float() for _ in range(16)]
        self.bank_np = [a[..., 0].double().numpy() for a in self.bank]
        self.tick = 0

    def next(self) -> torch.Tensor:
        """The next action of the bank."""
        self.tick += 1
        return self.bank[self.tick % len(self.bank)]

    def current_np(self) -> np.ndarray:
        """The action :meth:`next` gave last, as the simulator takes it (no tick)."""
        return self.bank_np[self.tick % len(self.bank)]


def _warm_up(
    env: StormAirspaceEnv, floor: FloorEnv, actions: _ActionBank, warmup: int
) -> dict[str, TensorDictBase]:
    """Fly ``env`` ``warmup`` steps; the tensordicts the timed loops start from, ``"env"``
    and ``"floor"``, each with an action."""
    td = env.reset()
    td[GROUP, "action"] = actions.next()
    for _ in range(warmup):  # aircraft in the air, conflicts and storms around them
        _, td = env.step_and_maybe_reset(td)
        td[GROUP, "action"] = actions.next()
    state = {"env": td, "floor": floor.reset()}
    state["floor"][GROUP, "action"] = actions.next().clone()
    return state


def _loops(
    env: StormAirspaceEnv, floor: FloorEnv, sim, actions: _ActionBank, state: dict
) -> dict[str, Callable[[], None]]:
    """The timed loops by name, each one step of its own: the env's and the floor's ``step``
    and ``step_and_maybe_reset`` (on the tensordicts of ``state``), and the simulator's."""

    def step(e, key):
        def f():
            state[key][GROUP, "action"] = actions.next()
            e.step(state[key])

        return f

    def step_reset(e, key):
        def f():
            _, nxt = e.step_and_maybe_reset(state[key])
            nxt[GROUP, "action"] = actions.next()
            state[key] = nxt

        return f

    return {
        "env_step": step(env, "env"),
        "env_step_and_maybe_reset": step_reset(env, "env"),
        "floor_step": step(floor, "floor"),
        "floor_step_and_maybe_reset": step_reset(floor, "floor"),
        "sim_step": lambda: sim.step(actions.current_np()),
        "sim_observe": sim.observe,
        "sim_action_mask": sim.action_mask,
        "sim_probes": sim.probes,
    }


def _time_loops(
    loops: dict[str, Callable[[], None]], sim, steps: int, repeats: int
) -> dict[str, list[float]]:
    """Seconds per step of every loop, one per block of ``steps`` steps, ``repeats`` blocks."""
    times: dict[str, list[float]] = {k: [] for k in loops}
    for _ in range(repeats):  # interleaved, so load changes hit every loop alike
        for name, fn in loops.items():
            times[name].append(_median_step_s(fn, steps))
        if sim.done.all():  # the bare sim loops ran every scenario out: start again
            sim.reset()
    return times


def _point_result(
    num_envs: int, n_aircraft: int, kernels: str, times: dict, steps: int, repeats: int
) -> dict:
    """The dict of :func:`bench_point` from the block times of its loops."""
    med = {k: statistics.median(v) for k, v in times.items()}
    # the fastest block: on a shared machine the least disturbed, so the steadiest estimate
    best = {k: min(v) for k, v in times.items()}
    agents = num_envs * n_aircraft
    return {
        "num_envs": num_envs,
        "n_aircraft": n_aircraft,
        "kernels": kernels,
        "preset": PRESET_FOR_N.get(n_aircraft),
        "ms": {k: 1e3 * v for k, v in med.items()},
        "ms_best": {k: 1e3 * v for k, v in best.items()},
        "agent_steps_per_s": {
            "env_step": agents / med["env_step"],
            "env_step_and_maybe_reset": agents / med["env_step_and_maybe_reset"],
        },
        "us_per_aircraft_step": {
            "env_step": 1e6 * med["env_step"] / agents,
            "env_step_and_maybe_reset": 1e6 * med["env_step_and_maybe_reset"] / agents,
            "sim_step_observe": 1e6 * (med["sim_step"] + med["sim_observe"]) / agents,
        },
        "ratio_to_floor": {
            "step": med["env_step"] / med["floor_step"],
            "step_and_maybe_reset": med["env_step_and_maybe_reset"]
            / med["floor_step_and_maybe_reset"],
        },
        "ratio_to_floor_best": {
            "step": best["env_step"] / best["floor_step"],
            "step_and_maybe_reset": best["env_step_and_maybe_reset"]
            / best["floor_step_and_maybe_reset"],
        },
        "steps": steps,
        "repeats": repeats,
    }


def profile_step(
    num_envs: int = 256,
    n_aircraft: int = 8,
    steps: int = 30,
    top: int = 25,
    kernels: str | None = None,
) -> str:
    """cProfile of ``steps`` ``env.step`` calls, sorted by internal time."""
    env = make_env(num_envs, n_aircraft, kernels=kernels)
    td = env.reset()
    td[GROUP, "action"] = torch.zeros(env.action_spec[GROUP, "action"].shape)
    for _ in range(30):
        env.step(td)
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(steps):
        env.step(td)
    prof.disable()
    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(top)
    return out.getvalue()


def _table(results: Sequence[dict]) -> str:
    head = (
        "| E | N | kernels | env.step ms | floor ms | ratio | ratio (best blocks) | "
        "step+reset ratio | us per aircraft-step | sim.step ms | observe ms (mask, probes) | "
        "agent-steps/s (step) | agent-steps/s (step+reset) |"
    )
    rows = [head, "|" + "---|" * 13]
    for r in results:
        ms = r["ms"]
        rows.append(
            f"| {r['num_envs']} | {r['n_aircraft']} | {r['kernels']} | {ms['env_step']:.2f} | "
            f"{ms['floor_step']:.2f} | {r['ratio_to_floor']['step']:.1f} | "
            f"{r['ratio_to_floor_best']['step']:.1f} | "
            f"{r['ratio_to_floor']['step_and_maybe_reset']:.1f} | "
            f"{r['us_per_aircraft_step']['env_step']:.2f} | {ms['sim_step']:.2f} | "
            f"{ms['sim_observe']:.2f} ({ms['sim_action_mask']:.2f}, {ms['sim_probes']:.2f}) | "
            f"{r['agent_steps_per_s']['env_step']:,.0f} | "
            f"{r['agent_steps_per_s']['env_step_and_maybe_reset']:,.0f} |"
        )
    return "\n".join(rows)


def _positive_ints(text: str) -> list[int]:
    try:
        vals = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated integers") from None
    if any(v < 1 for v in vals):
        raise argparse.ArgumentTypeError(f"{text!r}: expected integers >= 1")
    return vals


def _points(text: str) -> list[tuple[int, int]]:
    out = []
    for item in text.split(","):
        e, sep, n = item.partition(":")
        try:
            pt = (int(e), int(n))
        except ValueError:
            pt = None
        if not sep or pt is None or min(pt) < 1:
            raise argparse.ArgumentTypeError(
                f"{text!r}: expected comma-separated E:N pairs of integers >= 1, e.g. 256:8,64:45"
            )
        out.append(pt)
    return out


def _kernel_names(text: str) -> list[str]:
    names = [v.strip().lower() for v in text.split(",")]
    bad = [v for v in names if v not in KERNEL_NAMES]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected comma-separated names among {', '.join(KERNEL_NAMES)}"
        )
    return names


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="torchrl-maf bench env", description=plain(__doc__, first_line=True))
    p.add_argument(
        "--points",
        type=_points,
        default=list(DEFAULT_POINTS),
        help="comma-separated E:N points (default "
        + ",".join(f"{e}:{n}" for e, n in DEFAULT_POINTS)
        + "); --num-envs / --n-aircraft replace them by their grid",
    )
    p.add_argument(
        "--num-envs",
        type=_positive_ints,
        default=None,
        help="comma-separated batch sizes, crossed with --n-aircraft (default 64)",
    )
    p.add_argument(
        "--n-aircraft",
        type=_positive_ints,
        default=None,
        help="comma-separated aircraft counts, crossed with --num-envs (default 8)",
    )
    p.add_argument(
        "--kernels",
        type=_kernel_names,
        default=None,
        help="comma-separated simulator implementations to time, among numba, numpy "
        "(default: the one STORM_AIRSPACE_KERNELS selects, numba where it imports)",
    )
    p.add_argument("--steps", type=int, default=20, help="steps per timed block")
    p.add_argument("--repeats", type=int, default=5, help="timed blocks; medians are quoted")
    p.add_argument("--warmup", type=int, default=30, help="steps flown before timing")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    p.add_argument(
        "--profile",
        action="store_true",
        help="print a cProfile of env.step at the first E and N instead",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    p = _parser()
    args = p.parse_args(argv)
    for name in ("steps", "repeats", "threads"):
        if getattr(args, name) < 1:
            p.error(f"--{name}={getattr(args, name)}: expected an integer >= 1")
    if args.warmup < 0:
        p.error(f"--warmup={args.warmup}: expected an integer >= 0")
    torch.set_num_threads(args.threads)
    np.random.seed(args.seed)
    if args.num_envs is None and args.n_aircraft is None:
        points = args.points
    else:
        points = [(e, n) for n in args.n_aircraft or [8] for e in args.num_envs or [64]]
    kernels = args.kernels or [None]
    if args.profile:
        e, n = points[0]
        print(profile_step(e, n, kernels=kernels[0]))
        return 0
    results = _bench_points(points, kernels, args)
    print(_table(results))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        with open(args.json, "w") as f:
            json.dump({"argv": sys.argv, "results": results}, f, indent=2)
    return 0


def _bench_points(
    points: Sequence[tuple[int, int]], kernels: Sequence[str | None], args: argparse.Namespace
) -> list[dict]:
    """:func:`bench_point` of every point on every implementation, each one line on stderr."""
    results = []
    for e, n in points:
        for k in kernels:
            r = bench_point(
                e,
                n,
                steps=args.steps,
                repeats=args.repeats,
                warmup=args.warmup,
                seed=args.seed,
                kernels=k,
            )
            results.append(r)
            print(
                f"E={e:5d} N={n:3d} {r['kernels']}: env.step {r['ms']['env_step']:8.2f} ms, "
                f"floor {r['ms']['floor_step']:.2f} ms, ratio {r['ratio_to_floor']['step']:.1f}, "
                f"{r['us_per_aircraft_step']['env_step']:.2f} us per aircraft-step",
                file=sys.stderr,
                flush=True,
            )
    return results


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
