"""The evaluation protocol: score any policy the way the paper scores (per-aircraft outcomes).

``evaluate`` runs ``n_runs`` scenarios side by side in one :class:`StormAirspaceEnv`, steps
them without resets until every aircraft has an outcome, and reads the per-aircraft metrics
of the simulator. The outcome of an aircraft is exactly one of ``reached``,
``aircraft_los``, ``storm_los``, ``left_airspace``, ``timeout``: the five rates partition the
``n_runs * n_aircraft`` aircraft-runs, as the paper's triples (aircraft LOS / storm LOS / goal
reach) do.

Seeding: the scenarios of a seed are the ones ``StormAirspaceEnv(num_envs=n_runs,
seed=seed)`` draws on its first reset, whatever the method, ``sigma``, ``max_batch`` or
``workers`` (the scenario generator reads one stream that nothing else touches); position
noise comes from a second stream per chunk of runs, seeded from ``(seed, first run of the
chunk)``, so at ``sigma > 0`` the noise a run sees depends on the chunking.

Workers: ``workers > 1`` flies the chunks in a pool of processes and merges them in chunk
order; for the same seed and chunk size the result is the one of ``workers=1`` (only the
timing fields differ), as each chunk gets the scenario stream's state at its first run and
its own noise stream.
"""

from __future__ import annotations

import inspect
import json
import math
import multiprocessing
import pickle
import platform
import time
from collections.abc import Mapping
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from storm_airspace import FINAL_OUTCOMES, AirspaceConfig, Outcome, as_scenario
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.envs.utils import step_mdp

import torchrl_maf
from torchrl_maf import keys
from torchrl_maf._io import write_text_atomic
from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.envs.storm_airspace_env import make_config

__all__ = [
    "evaluate",
    "EvaluationResult",
    "wilson_interval",
    "episode_outcomes",
    "outcome_strings",
    "distance_ratios",
    "fly",
    "Flight",
    "OUTCOME_KEYS",
    "EPISODE_KEYS",
    "FORMAT",
]

#: outcome key -> simulator outcome code (``storm_airspace.Outcome``, every one but FLYING);
#: the keys partition the aircraft-runs and are the keys result files store
OUTCOME_KEYS: dict[str, int] = {o.key: int(o) for o in FINAL_OUTCOMES}
#: per-episode outcome key -> what a run must show; the paper never says whether its rates
#: count aircraft or episodes, so results carry both
EPISODE_KEYS: dict[str, str] = {
    "all_reached": "every aircraft of the run reached its exit",
    "any_aircraft_los": "at least one aircraft-aircraft loss of separation",
    "any_storm_los": "at least one aircraft-storm loss of separation",
    "any_los": "at least one loss of separation of either kind",
}
FORMAT = "torchrl-maf/evaluation"
FORMAT_VERSION = 1
_REQUIRED = (
    "method",
    "config",
    "seed",
    "n_runs",
    "n_aircraft",
    "sigma",
    "counts",
    "rates",
    "distance_ratio",
    "heading_changes",
    "timing",
    "version",
)


def wilson_interval(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion ``k / n`` (95 % by default).

    Example:
        >>> lo, hi = wilson_interval(5, 100)
        >>> round(lo, 4), round(hi, 4)
        (0.0215, 0.1118)
    """
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"wilson_interval n={n!r} is invalid: expected an integer >= 1")
    if not (0 <= k <= n):
        raise ValueError(f"wilson_interval k={k!r} is invalid: expected 0 <= k <= n={n}")
    p = k / n
    z2 = z * z
    den = 1 + z2 / n
    centre = (p + z2 / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / den
    # exact ends at k = 0 and k = n (the formula gives them up to rounding)
    lo = 0.0 if k == 0 else max(0.0, centre - half)
    hi = 1.0 if k == n else min(1.0, centre + half)
    return lo, hi


# ---------------------------------------------------------------------------- result
@dataclass
class EvaluationResult:
    """The scores of one method on one setting (preset or scenario, sigma, seed).

    Attributes:
        method: the method's name (``"straight"``, ``"policy:iddpg_maf"``, ...).
        preset: the preset name, if the config came from one.
        scenario: the replayed scenario (file-format dict) or None for random scenarios.
        config: the AirspaceConfig as a dict (sigma included).
        seed, n_runs, n_aircraft, sigma: the setting.
        counts: aircraft-runs per outcome key (they sum to ``n_runs * n_aircraft``).
        rates: per outcome key (and ``total_los``) ``{"rate", "ci_low", "ci_high"}``, 95 %
            Wilson intervals.
        episode_counts: runs per :data:`EPISODE_KEYS` key (all reached, any aircraft LOS,
            any storm LOS, any LOS), out of ``n_runs``; empty in files written before
            2026-12-15.
        episode_rates: the same as fractions of ``n_runs``, with 95 % Wilson intervals.
        distance_ratio: flown distance / (straight entry-to-exit distance minus the exit
            radius, i.e. what a straight flight needs) over the reached aircraft,
            ``{"mean", "sd", "n"}``.
        heading_changes: heading changes of at least 1 deg per aircraft, ``{"mean", "sd"}``.
        reward: the return of a run (the per-step reward averaged over its aircraft, summed
            over the steps), ``{"mean", "sd"}`` over the runs; empty in older files.
        steps: steps until every scenario was done.
        timing: decision time per aircraft and step (``decision_ms_mean``,
            ``decision_ms_p95``), wall time, torch threads, ``workers`` (the processes that
            flew the chunks; absent in older files, read as 1), and the policy's own
            statistics (e.g. FMT*'s planning time); the only fields that differ between
            identical runs.
        version: package version; ``extra`` free-form additions (e.g. trajectories).
    """

    method: str
    config: dict
    seed: int
    n_runs: int
    n_aircraft: int
    sigma: float
    counts: dict
    rates: dict
    distance_ratio: dict
    heading_changes: dict
    timing: dict
    version: str
    preset: str | None = None
    scenario: dict | None = None
    steps: int = 0
    episode_counts: dict = field(default_factory=dict)
    episode_rates: dict = field(default_factory=dict)
    reward: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)

    @property
    def n_aircraft_runs(self) -> int:
        return self.n_runs * self.n_aircraft

    def rate(self, key: str) -> float:
        """The rate (fraction) of an outcome key or ``"total_los"``."""
        if key not in self.rates:
            raise ValueError(f"unknown rate {key!r}; allowed: {sorted(self.rates)}")
        return float(self.rates[key]["rate"])

    def to_dict(self, *, timing: bool = True) -> dict:
        """A JSON-ready dict; ``timing=False`` drops the fields that vary between runs."""
        d = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "method": self.method,
            "preset": self.preset,
            "scenario": self.scenario,
            "config": _jsonable(self.config),
            "seed": self.seed,
            "n_runs": self.n_runs,
            "n_aircraft": self.n_aircraft,
            "sigma": self.sigma,
            "steps": self.steps,
            "counts": dict(self.counts),
            "rates": _jsonable(self.rates),
            "episode_counts": dict(self.episode_counts),
            "episode_rates": _jsonable(self.episode_rates),
            "distance_ratio": _jsonable(self.distance_ratio),
            "heading_changes": _jsonable(self.heading_changes),
            "reward": _jsonable(self.reward),
            "timing": _jsonable(self.timing),
            "version": self.version,
            "extra": _jsonable(self.extra),
        }
        if not timing:
            d.pop("timing")
        return d

    def save(self, path: str | Path) -> Path:
        """Write the result as JSON atomically (parents created); returns the path."""
        return write_text_atomic(path, json.dumps(self.to_dict(), indent=1) + "\n")

    @classmethod
    def from_dict(cls, d: Any, *, where: str = "result") -> EvaluationResult:
        """Validate and rebuild a result; a bad dict raises ValueError naming the problem."""
        if not isinstance(d, Mapping):
            raise ValueError(f"{where}: expected a JSON object, got {type(d).__name__}")
        if d.get("format") != FORMAT:
            raise ValueError(
                f"{where}: 'format' is {d.get('format')!r}; expected {FORMAT!r} "
                "(not an evaluation result file)"
            )
        if d.get("format_version") != FORMAT_VERSION:
            raise ValueError(
                f"{where}: format_version {d.get('format_version')!r} is not "
                f"supported; expected {FORMAT_VERSION}"
            )
        missing = [k for k in _REQUIRED if k not in d]
        if missing:
            raise ValueError(f"{where}: missing field(s) {missing}")
        counts = d["counts"]
        if not isinstance(counts, Mapping) or set(counts) != set(OUTCOME_KEYS):
            raise ValueError(
                f"{where}: 'counts' must have exactly the keys "
                f"{sorted(OUTCOME_KEYS)}, got {counts!r}"
            )
        for k, v in counts.items():
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{where}: counts[{k!r}]={v!r} is not an integer >= 0")
        for k in ("n_runs", "n_aircraft"):
            if isinstance(d[k], bool) or not isinstance(d[k], int) or d[k] < 1:
                raise ValueError(f"{where}: {k}={d[k]!r} is not an integer >= 1")
        total = d["n_runs"] * d["n_aircraft"]
        if sum(counts.values()) != total:
            raise ValueError(
                f"{where}: the outcome counts sum to {sum(counts.values())}, not "
                f"to n_runs * n_aircraft = {total}"
            )
        rates = d["rates"]
        if not isinstance(rates, Mapping) or not set(OUTCOME_KEYS) <= set(rates):
            raise ValueError(f"{where}: 'rates' must hold {sorted(OUTCOME_KEYS)}")
        for k, r in rates.items():
            if not isinstance(r, Mapping) or not all(
                isinstance(r.get(f), (int, float)) and 0 <= r.get(f) <= 1
                for f in ("rate", "ci_low", "ci_high")
            ):
                raise ValueError(
                    f"{where}: rates[{k!r}] must have rate, ci_low, ci_high in [0, 1], got {r!r}"
                )
        try:
            cfg = AirspaceConfig.from_dict(d["config"])
        except (TypeError, ValueError) as err:
            raise ValueError(f"{where}: bad 'config': {err}") from None
        _check_consistent(d, cfg, total, where)
        timing = d["timing"]
        if not isinstance(timing, Mapping):
            raise ValueError(f"{where}: 'timing' must be a JSON object, got {timing!r}")
        w = timing.get("workers", 1)  # absent in files written before workers existed
        if isinstance(w, bool) or not isinstance(w, int) or w < 1:
            raise ValueError(f"{where}: timing['workers']={w!r} is not an integer >= 1")
        _check_episodes(d, where)
        return cls(
            method=str(d["method"]),
            preset=d.get("preset"),
            scenario=d.get("scenario"),
            config=dict(d["config"]),
            seed=int(d["seed"]),
            n_runs=int(d["n_runs"]),
            n_aircraft=int(d["n_aircraft"]),
            sigma=float(d["sigma"]),
            steps=int(d.get("steps", 0)),
            counts=dict(counts),
            rates=dict(rates),
            episode_counts=dict(d.get("episode_counts") or {}),
            episode_rates=dict(d.get("episode_rates") or {}),
            distance_ratio=dict(d["distance_ratio"]),
            heading_changes=dict(d["heading_changes"]),
            reward=dict(d.get("reward") or {}),
            timing=dict(timing),
            version=str(d["version"]),
            extra=dict(d.get("extra") or {}),
        )

    @classmethod
    def load(cls, path: str | Path) -> EvaluationResult:
        """Read a result JSON; a missing, unparsable or malformed file raises ValueError."""
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"result file {str(path)!r} does not exist")
        try:
            d = json.loads(path.read_text())  # NaN is read too, for files of other writers
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ValueError(f"result file {str(path)!r} is not valid JSON: {err}") from None
        return cls.from_dict(d, where=f"result file {str(path)!r}")

    def summary(self) -> str:
        """One line: aircraft LOS / storm LOS / goal reach in % of aircraft-runs, then the
        per-episode rates (when the result has them)."""
        r = self.rates
        d = self.distance_ratio
        ratio = (
            f"{d['mean']:.2f} +- {d['sd']:.2f}"
            if d.get("n") and d.get("mean") is not None
            else "n/a"
        )
        return (
            f"{self.method:<20} N={self.n_aircraft:<3} sigma={self.sigma:<4g} "
            f"aircraft LOS {100 * r['aircraft_los']['rate']:5.1f} %  storm LOS "
            f"{100 * r['storm_los']['rate']:5.1f} %  goal reach "
            f"{100 * r['reached']['rate']:5.1f} %  (left {self.counts['left_airspace']}, "
            f"timeout {self.counts['timeout']}; distance ratio {ratio})" + self._episode_part()
        )

    def _episode_part(self) -> str:
        if not self.episode_rates:
            return ""
        e = self.episode_rates
        return (
            f"  episodes: all reached {100 * e['all_reached']['rate']:.1f} %, any aircraft "
            f"LOS {100 * e['any_aircraft_los']['rate']:.1f} %, any storm LOS "
            f"{100 * e['any_storm_los']['rate']:.1f} %"
        )


#: how far a stored rate or interval end may be from the one its counts give: rounding to
#: 0.1 % passes, a changed number does not
RATE_TOLERANCE = 5e-4


def _check_episodes(d: Mapping, where: str) -> None:
    """Per-episode counts within ``n_runs``, their rates and intervals matching them (both
    absent in files written before per-episode rates existed)."""
    ec, er = d.get("episode_counts") or {}, d.get("episode_rates") or {}
    if not ec and not er:
        return
    n = d["n_runs"]
    if not isinstance(ec, Mapping) or set(ec) != set(EPISODE_KEYS):
        raise ValueError(f"{where}: 'episode_counts' must have exactly {sorted(EPISODE_KEYS)}")
    if not isinstance(er, Mapping) or set(er) != set(EPISODE_KEYS):
        raise ValueError(f"{where}: 'episode_rates' must have exactly {sorted(EPISODE_KEYS)}")
    for k, c in ec.items():
        if isinstance(c, bool) or not isinstance(c, int) or not 0 <= c <= n:
            raise ValueError(f"{where}: episode_counts[{k!r}]={c!r} is not an integer in [0, {n}]")
        r = er[k]
        lo, hi = wilson_interval(c, n)
        for f, v in (("rate", c / n), ("ci_low", lo), ("ci_high", hi)):
            got = r.get(f) if isinstance(r, Mapping) else None
            if not isinstance(got, (int, float)) or abs(got - v) > RATE_TOLERANCE:
                raise ValueError(
                    f"{where}: episode_rates[{k!r}][{f!r}]={got!r} does not match "
                    f"episode_counts[{k!r}] = {c} of {n} runs ({v:.4f})"
                )
    if ec["any_los"] > ec["any_aircraft_los"] + ec["any_storm_los"] or ec["any_los"] < max(
        ec["any_aircraft_los"], ec["any_storm_los"]
    ):
        raise ValueError(f"{where}: episode_counts['any_los'] is inconsistent with its parts")


def _check_consistent(d: Mapping, cfg: AirspaceConfig, total: int, where: str) -> None:
    """The numbers of a result must agree with each other: the rates and their Wilson
    intervals with the counts, the aircraft count and sigma with the config, the distance
    ratio's sample size with the reached count. A table printed from a tampered or damaged
    file would otherwise show a rate its own counts contradict."""
    counts, rates = d["counts"], d["rates"]
    if d["n_aircraft"] != cfg.n_aircraft:
        raise ValueError(
            f"{where}: n_aircraft={d['n_aircraft']!r} but config.n_aircraft={cfg.n_aircraft}"
        )
    sigma = d["sigma"]
    if isinstance(sigma, bool) or not isinstance(sigma, (int, float)) or sigma != cfg.sigma:
        raise ValueError(f"{where}: sigma={sigma!r} but config.sigma={cfg.sigma!r}")
    expected = dict(counts)
    expected["total_los"] = counts["aircraft_los"] + counts["storm_los"]
    for k, r in rates.items():
        if k not in expected:
            raise ValueError(
                f"{where}: rates has an unknown key {k!r}; allowed: {sorted(expected)}"
            )
        c = expected[k]
        want = c / total
        if abs(r["rate"] - want) > RATE_TOLERANCE:
            count = f"counts[{k!r}]" if k in counts else "aircraft_los + storm_los"
            raise ValueError(
                f"{where}: rates[{k!r}]['rate']={r['rate']!r} does not match {count} = {c} of "
                f"{total} aircraft-runs ({want:.4f})"
            )
        lo, hi = wilson_interval(c, total)
        for f, v in (("ci_low", lo), ("ci_high", hi)):
            if abs(r[f] - v) > RATE_TOLERANCE:
                raise ValueError(
                    f"{where}: rates[{k!r}][{f!r}]={r[f]!r} is not the 95 % Wilson interval "
                    f"of {c} of {total} ({v:.4f})"
                )
    dr = d["distance_ratio"]
    n = dr.get("n") if isinstance(dr, Mapping) else None
    if n is not None and n != counts["reached"]:
        raise ValueError(
            f"{where}: distance_ratio['n']={n!r} but counts['reached']={counts['reached']} "
            "(the ratio is over the reached aircraft)"
        )
    steps = d.get("steps", 0)
    if (
        isinstance(steps, bool)
        or not isinstance(steps, int)
        or not 0 <= steps <= (cfg.episode_steps + 1)
    ):
        raise ValueError(
            f"{where}: steps={steps!r} is not an integer in [0, {cfg.episode_steps + 1}] "
            "(the episode cap)"
        )


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, (float, np.floating)):
        # strict JSON has no NaN (e.g. the distance ratio when no aircraft reached)
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


# ---------------------------------------------------------------------------- protocol
def _is_factory(policy: Any) -> bool:
    """A policy factory is a callable (not a module) whose first parameter is named ``env``."""
    if isinstance(policy, torch.nn.Module) or not callable(policy):
        return False
    try:
        params = list(inspect.signature(policy).parameters)
    except (TypeError, ValueError):
        return False
    return bool(params) and params[0] == "env"


def _check_positive_int(name: str, v: Any, allow_none: bool = False) -> None:
    if v is None and allow_none:
        return
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ValueError(
            f"evaluate {name}={v!r} is invalid: expected an integer >= 1"
            + (" or None" if allow_none else "")
        )


def evaluate(
    policy: Any,
    *,
    scenario: Any = None,
    preset: str | None = None,
    config: AirspaceConfig | Mapping | None = None,
    n_runs: int = 100,
    seed: int = 0,
    sigma: float | None = None,
    max_batch: int | None = None,
    method: str | None = None,
    record_runs: tuple[int, ...] = (0,),
    device: str | torch.device = "cpu",
    env: StormAirspaceEnv | None = None,
    workers: int = 1,
) -> EvaluationResult:
    """Score a policy over ``n_runs`` scenarios with the paper's per-aircraft protocol.

    Args:
        policy: anything that maps a TensorDict of the env to one with
            ``("agents", "action")``: a TensorDictModule, a TensorDictSequential with a
            filter on it, a planner. Or a factory ``policy(env)`` (a callable whose first
            parameter is named ``env``), called once per chunk with the env it will drive.
        scenario: replay this scenario in every run (path, file-format dict or Scenario);
            with ``sigma = 0`` all runs are then identical.
        preset: a scenario family of ``storm_airspace.PRESETS`` (``"paper-n8"``, ...).
        config: an AirspaceConfig or a dict of its fields (applied on top of ``preset``).
        n_runs: scenarios (runs).
        seed: fixes the scenarios (the same for every method) and the position noise.
        sigma: position noise (overrides the config's).
        max_batch: at most this many runs side by side, the chunk size (None: all at once,
            or ``ceil(n_runs / workers)`` with ``workers > 1``, so each worker gets a chunk).
        method: name stored in the result (default: the policy's class name).
        record_runs: runs whose trajectories are stored in ``result.extra["trajectories"]``
            (for the report's trajectory plots); ``()`` for none.
        device: torch device of the env's tensors.
        env: fly the scenarios of this env instead, as its own random stream draws them on
            its next reset (its ``num_envs`` runs; ``n_runs``, ``seed``, ``sigma``,
            ``max_batch`` and ``device`` are not used, ``scenario``, ``preset`` and
            ``config`` must be None). Training's periodic evaluation uses it.
        workers: fly the chunks in this many processes (``fork`` where the platform has it,
            else ``spawn``; one torch thread each; CPU only; not with ``env``). The policy
            reaches them as it is with ``fork``; ``spawn`` pickles it, so a lambda or closure
            then raises ValueError (pass a module-level factory or an nn.Module). The chunks
            are merged in chunk order: for the same seed and chunk size the result (counts,
            rates, episode counts, distance ratio, heading changes, reward, steps,
            trajectories) is the one of ``workers=1``; only ``timing`` differs (it records
            ``workers``, the processes that flew). A policy object (not a factory) must not
            carry state from one chunk to the next, as each worker has its own copy.

    Identity across chunk sizes: the scenarios of a seed never depend on the chunking; at
    ``sigma = 0`` nothing else is random, so the outcomes agree across chunk sizes as far as
    the policy's own arithmetic does not depend on the batch size (the planners and the
    shipped policies agree in the tests); at ``sigma > 0`` the noise stream of a chunk
    starts at its first run, so another chunk size flies other noise and other numbers.

    Returns:
        The :class:`EvaluationResult`.

    Example:
        >>> from torchrl_maf.planners import StraightLinePolicy
        >>> res = evaluate(lambda env: StraightLinePolicy(config=env.config),
        ...                preset="paper-n4", n_runs=4, seed=0)
        >>> sum(res.counts.values()) == 4 * 4
        True
    """
    _check_positive_int("n_runs", n_runs)
    _check_positive_int("max_batch", max_batch, allow_none=True)
    _check_positive_int("workers", workers)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"evaluate seed={seed!r} is invalid: expected an integer >= 0")
    if sigma is not None and not (
        isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma >= 0
    ):
        raise ValueError(f"evaluate sigma={sigma!r} is invalid: expected a number >= 0 or None")
    if not (isinstance(policy, torch.nn.Module) or callable(policy)):
        raise ValueError(
            f"evaluate policy={policy!r} is invalid: expected a TensorDictModule, "
            "a callable on a TensorDict, or a factory policy(env)"
        )
    if env is not None:
        if not isinstance(env, StormAirspaceEnv):
            raise ValueError(f"evaluate env={env!r} is invalid: expected a StormAirspaceEnv")
        given = {"scenario": scenario, "preset": preset, "config": config}
        clash = [k for k, v in given.items() if v is not None]
        if clash:
            raise ValueError(f"evaluate: env= flies the env's own scenarios; drop {clash}")
        if workers > 1:
            raise ValueError(
                f"evaluate workers={workers}: env= flies one env in this process; "
                "drop env or use workers=1"
            )
        sc, cfg, n_runs = None, env.config, env.num_envs
    else:
        sc = as_scenario(scenario)
        overrides = {} if sigma is None else {"sigma": float(sigma)}
        cfg = make_config(config, preset=preset, **overrides)
        if sc is not None:
            cfg = sc.config(cfg)
    if workers > 1 and torch.device(device).type != "cpu":
        raise ValueError(
            f"evaluate workers={workers} with device={str(device)!r}: worker processes fly "
            "on the CPU only; use device='cpu' or workers=1"
        )
    record = sorted({int(r) for r in record_runs if 0 <= int(r) < n_runs})
    factory = _is_factory(policy)
    if env is not None:
        chunk = n_runs
    elif max_batch is not None:
        chunk = min(max_batch, n_runs)
    else:  # all at once, or an equal share per worker
        chunk = -(-n_runs // workers)
    starts = list(range(0, n_runs, chunk))
    n_proc = 1 if env is not None else min(workers, len(starts))
    scen_rng = np.random.default_rng(int(seed))
    chunks: list[dict] = []
    tic = time.perf_counter()
    if env is not None:
        td = env.reset()
        chunks.append(_fly_chunk(policy, factory, env, td, 0, record))
    elif n_proc == 1:
        for start in starts:
            b = min(chunk, n_runs - start)
            e, td = _chunk_env(cfg, sc, device, b, scen_rng, seed, start)
            chunks.append(_fly_chunk(policy, factory, e, td, start, record))
    else:
        name = method or _method_name(policy)
        name = repr(name) if name != "policy" else repr(policy)
        chunks = _fly_in_pool(
            policy, name, factory, cfg, sc, seed, n_runs, chunk, starts, record, n_proc, scen_rng
        )
    wall = time.perf_counter() - tic
    m = {k: np.concatenate([c["metrics"][k] for c in chunks]) for k in chunks[0]["metrics"]}
    ret = torch.from_numpy(np.concatenate([c["returns"] for c in chunks]))
    m["reward"] = {
        "mean": float(ret.mean()),
        "sd": float(ret.std()) if ret.numel() > 1 else 0.0,
    }
    stats = None
    trajectories: dict[str, dict] = {}
    for c in chunks:  # in chunk order, whichever process flew them
        trajectories.update(c["trajectories"])
        if c["stats"] is not None:
            stats = _merge_stats(stats, c["stats"])
    return _result(
        m,
        cfg=cfg,
        method=method or _method_name(policy),
        preset=preset,
        scenario=None if sc is None else sc.to_dict(),
        seed=int(seed),
        n_runs=n_runs,
        steps=max(c["steps"] for c in chunks),
        decision_ms=np.asarray([x for c in chunks for x in c["decision_ms"]]),
        wall=wall,
        stats=stats,
        trajectories=trajectories,
        workers=n_proc,
        torch_threads=1 if n_proc > 1 else torch.get_num_threads(),
    )


def _chunk_env(cfg, sc, device, b: int, scen_rng: np.random.Generator, seed, start: int):
    """The env of the ``b`` runs from ``start``: its scenarios drawn from ``scen_rng`` (the one
    stream of the seed, advanced past them), its noise from the stream ``(seed, start)``."""
    e = StormAirspaceEnv(cfg, num_envs=b, scenario=sc, device=device)
    e.rng = scen_rng
    td = e.reset()
    e.rng = np.random.default_rng([int(seed), start])
    return e, td


def _fly_chunk(policy, factory: bool, e: StormAirspaceEnv, td, start: int, record) -> dict:
    """Fly one chunk (runs ``start`` .. ``start + e.num_envs - 1``); a picklable dict back."""
    pol = policy(e) if factory else policy
    if hasattr(pol, "reset_stats"):
        pol.reset_stats()
    b = e.num_envs
    recorders = {r: e.recorder(r - start) for r in record if start <= r < start + b}
    decision_ms: list[float] = []
    flight = fly(pol, e, td, recorders=list(recorders.values()), decision_ms=decision_ms)
    return {
        "metrics": e.metrics(),
        "returns": flight.returns.numpy(),  # numpy: tensors would travel by shared memory
        "steps": flight.steps,
        "decision_ms": decision_ms,
        "trajectories": {str(r): rec.recording.to_dict() for r, rec in recorders.items()},
        "stats": pol.evaluation_stats() if hasattr(pol, "evaluation_stats") else None,
    }


#: start method of the worker pool; None: ``fork`` where the platform has it, else ``spawn``
_START_METHOD: str | None = None
#: what a worker process flies with (set by :func:`_init_worker`)
_WORKER: dict = {}


def _start_method() -> str:
    if _START_METHOD is not None:
        return _START_METHOD
    return "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"


def _init_worker(policy, factory, cfg, sc, seed, record) -> None:
    torch.set_num_threads(1)
    _WORKER.update(policy=policy, factory=factory, cfg=cfg, sc=sc, seed=seed, record=record)


def _worker_chunk(start: int, b: int, scen_state: dict) -> dict:
    w = _WORKER
    scen_rng = _generator(scen_state)
    e, td = _chunk_env(w["cfg"], w["sc"], "cpu", b, scen_rng, w["seed"], start)
    return _fly_chunk(w["policy"], w["factory"], e, td, start, w["record"])


def _generator(state: dict) -> np.random.Generator:
    bit_generator = getattr(np.random, state["bit_generator"])()
    bit_generator.state = state
    return np.random.Generator(bit_generator)


def _fly_in_pool(
    policy, name, factory, cfg, sc, seed, n_runs, chunk, starts, record, n_proc, scen_rng
):
    """The chunks flown by ``n_proc`` processes, in chunk order.

    The scenario stream is shared by the chunks in turn, so this process draws the scenarios
    of each chunk first (as the one-process loop does) and hands each worker the stream's
    state at its chunk's first run; the worker draws the same scenarios again.
    """
    method = _start_method()
    if method != "fork":  # fork hands the policy over as it is; spawn pickles it
        try:
            pickle.dumps(policy)
        except Exception as err:  # noqa: BLE001 - any pickling failure means the same
            why = " ".join(str(err).split())
            raise ValueError(
                f"evaluate policy {name} cannot be sent to worker processes "
                f"(start method {method!r} pickles it: {why}); pass a module-level factory "
                "or an nn.Module, or workers=1"
            ) from None
    jobs = []
    for start in starts:
        b = min(chunk, n_runs - start)
        state = scen_rng.bit_generator.state
        _chunk_env(cfg, sc, "cpu", b, scen_rng, seed, start)  # advance past its scenarios
        jobs.append((start, b, state))
    with ProcessPoolExecutor(
        max_workers=n_proc,
        mp_context=multiprocessing.get_context(method),
        initializer=_init_worker,
        initargs=(policy, factory, cfg, sc, int(seed), tuple(record)),
    ) as pool:
        futures = [pool.submit(_worker_chunk, *job) for job in jobs]
        try:
            return [f.result() for f in futures]
        except BaseException:
            for f in futures:
                f.cancel()
            raise


def _method_name(policy: Any) -> str:
    """The default method label: a factory's or function's name, else the class name.

    Anonymous callables (lambdas, partials) get ``"policy"``, as ``<lambda>`` in a table says
    nothing; pass ``method=`` to name them.
    """
    if _is_factory(policy) or inspect.isfunction(policy) or inspect.ismethod(policy):
        name = getattr(policy, "__name__", None)
    elif isinstance(policy, torch.nn.Module) or not callable(policy):
        name = type(policy).__name__
    else:
        name = getattr(policy, "__name__", None) or type(policy).__name__
    if not name or name.startswith("<") or name == "partial":
        return "policy"
    return name


def _merge_stats(old: dict | None, new: dict) -> dict:
    if old is None:
        return dict(new)
    # chunks: counts add up, means are weighted by the plan counts, maxima take the max
    out = dict(new)
    n0, n1 = old.get("plans", 0), new.get("plans", 0)
    for k, v in new.items():
        if k not in old or not isinstance(v, (int, float)):
            continue
        if k.endswith("_mean") and n0 + n1:
            out[k] = (old[k] * n0 + v * n1) / (n0 + n1)
        elif k.endswith(("_max", "_p95")):
            out[k] = max(old[k], v)
        elif isinstance(v, int) and k not in ("n_samples",):
            out[k] = old[k] + v
    if isinstance(new.get("plans_by_reason"), dict):
        out["plans_by_reason"] = {
            k: old.get("plans_by_reason", {}).get(k, 0) + v
            for k, v in new["plans_by_reason"].items()
        }
    return out


@dataclass
class Flight:
    """What :func:`fly` saw: steps taken and the return of each run ([E], float32: the
    per-step reward averaged over the run's aircraft, summed over the steps)."""

    steps: int
    returns: torch.Tensor


def fly(
    policy: Any,
    env: StormAirspaceEnv,
    td: TensorDictBase | None = None,
    *,
    max_steps: int | None = None,
    recorders: list | tuple = (),
    decision_ms: list[float] | None = None,
) -> Flight:
    """The one rollout loop: step every scenario of ``env`` with ``policy`` until every
    aircraft has an outcome (or ``max_steps``), deterministically and without gradients.

    No reset in between, so a finished scenario waits for the others (TorchRL's
    ``env.rollout`` would reset it). ``td`` is the reset TensorDict (``env.reset()`` if
    None); each recorder (``env.recorder(i)``) is called after the reset and every step;
    ``decision_ms`` collects the policy's time per deciding aircraft of each step.

    Example:
        >>> from torchrl_maf.envs import StormAirspaceEnv
        >>> from torchrl_maf.planners import StraightLinePolicy
        >>> env = StormAirspaceEnv(num_envs=2, n_aircraft=3, seed=0)
        >>> flight = fly(StraightLinePolicy(config=env.config), env)
        >>> env.all_done, flight.returns.shape
        (True, torch.Size([2]))
    """
    if td is None:
        td = env.reset()
    cap = env.config.episode_steps + 1 if max_steps is None else max_steps
    ret = torch.zeros(env.num_envs)
    steps = 0
    with torch.no_grad(), set_interaction_type(InteractionType.DETERMINISTIC):
        while True:
            for rec in recorders:
                rec()
            if bool(td[keys.DONE].all()) or steps >= cap:
                break
            n_dec = int(td[keys.ACTIVE].sum())
            t0 = time.perf_counter()
            out = policy(td)
            dt = time.perf_counter() - t0
            if isinstance(out, TensorDictBase):
                td = out
            if n_dec and decision_ms is not None:
                decision_ms.append(1e3 * dt / n_dec)
            td = env.step(td)
            ret += td.get(("next", *keys.REWARD)).squeeze(-1).mean(-1).cpu()
            td = step_mdp(td)
            steps += 1
    if max_steps is None and not env.all_done:  # pragma: no cover - the sim caps episodes
        raise RuntimeError("evaluation did not terminate within the step cap")
    return Flight(steps=steps, returns=ret)


def distance_ratios(metrics: Mapping[str, np.ndarray], config: AirspaceConfig) -> np.ndarray:
    """Flown / needed distance of every aircraft that reached its exit (the paper's distance
    ratio; 1 is a straight flight), from per-aircraft ``metrics`` (``env.metrics()``).

    The simulator takes an aircraft out within ``exit_radius_nm`` of its exit, so the
    distance a straight flight needs is the straight entry-to-exit distance minus that
    radius. The published tables use this definition.

    Example:
        >>> from storm_airspace import AirspaceConfig
        >>> m = {"outcome": np.array([[1, 2]]), "flown_nm": np.array([[95.0, 10.0]]),
        ...      "straight_nm": np.array([[100.0, 100.0]])}
        >>> distance_ratios(m, AirspaceConfig(exit_radius_nm=5.0)).tolist()
        [1.0]
    """
    reached = np.asarray(metrics["outcome"]).reshape(-1) == Outcome.REACHED
    need = np.maximum(np.asarray(metrics["straight_nm"]).reshape(-1) - config.exit_radius_nm, 1e-9)
    return (np.asarray(metrics["flown_nm"]).reshape(-1) / need)[reached]


def outcome_strings(outcome: np.ndarray) -> list[str]:
    """Per-aircraft outcome codes [runs, aircraft] as one digit string per run (compact in
    JSON; ``result.extra["outcomes"]``, what paired comparisons between methods read).

    Example:
        >>> outcome_strings(np.array([[1, 1, 5], [2, 1, 1]]))
        ['115', '211']
    """
    o = np.asarray(outcome).reshape(np.shape(outcome)[0], -1)
    return ["".join(str(int(c)) for c in row) for row in o]


def episode_outcomes(outcome: np.ndarray) -> dict[str, int]:
    """Runs per :data:`EPISODE_KEYS` key, from per-aircraft outcome codes [runs, aircraft].

    Example:
        >>> episode_outcomes(np.array([[1, 1, 1], [1, 2, 2], [3, 1, 5], [1, 1, 1]]))
        {'all_reached': 2, 'any_aircraft_los': 1, 'any_storm_los': 1, 'any_los': 2}
    """
    o = np.asarray(outcome)
    if o.ndim != 2:
        raise ValueError(f"outcome of shape {o.shape} is invalid: expected [runs, aircraft]")
    ac = (o == Outcome.AIRCRAFT_LOS).any(-1)
    st = (o == Outcome.STORM_LOS).any(-1)
    return {
        "all_reached": int((o == Outcome.REACHED).all(-1).sum()),
        "any_aircraft_los": int(ac.sum()),
        "any_storm_los": int(st.sum()),
        "any_los": int((ac | st).sum()),
    }


def _result(
    m,
    *,
    cfg,
    method,
    preset,
    scenario,
    seed,
    n_runs,
    steps,
    decision_ms,
    wall,
    stats,
    trajectories,
    workers=1,
    torch_threads=None,
) -> EvaluationResult:
    outcome = m["outcome"].reshape(-1)
    if (outcome == Outcome.FLYING).any():  # pragma: no cover - the step cap ends every aircraft
        raise RuntimeError("some aircraft have no outcome at the end of the evaluation")
    n = int(outcome.size)
    counts = {k: int((outcome == code).sum()) for k, code in OUTCOME_KEYS.items()}
    rates = {}
    for k, c in counts.items():
        lo, hi = wilson_interval(c, n)
        rates[k] = {"rate": c / n, "ci_low": lo, "ci_high": hi}
    los = counts["aircraft_los"] + counts["storm_los"]
    lo, hi = wilson_interval(los, n)
    rates["total_los"] = {"rate": los / n, "ci_low": lo, "ci_high": hi}
    episode_counts = episode_outcomes(m["outcome"])
    episode_rates = {}
    for k, c in episode_counts.items():
        lo, hi = wilson_interval(c, n_runs)
        episode_rates[k] = {"rate": c / n_runs, "ci_low": lo, "ci_high": hi}
    ratio = distance_ratios(m, cfg)
    hc = m["heading_changes"].reshape(-1).astype(np.float64)
    timing = {
        "decision_ms_mean": float(decision_ms.mean()) if decision_ms.size else 0.0,
        "decision_ms_p95": float(np.percentile(decision_ms, 95)) if decision_ms.size else 0.0,
        "wall_s": float(wall),
        "machine": platform.machine(),
        "torch_threads": torch.get_num_threads() if torch_threads is None else torch_threads,
        "workers": int(workers),
    }
    if stats is not None:
        timing["policy"] = stats
    return EvaluationResult(
        method=method,
        preset=preset,
        scenario=scenario,
        config=cfg.to_dict(),
        seed=seed,
        n_runs=n_runs,
        n_aircraft=cfg.n_aircraft,
        sigma=float(cfg.sigma),
        steps=int(steps),
        counts=counts,
        rates=rates,
        episode_counts=episode_counts,
        episode_rates=episode_rates,
        distance_ratio={
            "mean": float(ratio.mean()) if ratio.size else float("nan"),
            "sd": float(ratio.std(ddof=1)) if ratio.size > 1 else 0.0,
            "n": int(ratio.size),
        },
        heading_changes={"mean": float(hc.mean()), "sd": float(hc.std(ddof=1)) if n > 1 else 0.0},
        reward=m.get("reward", {}),
        timing=timing,
        version=torchrl_maf.__version__,
        extra=({"trajectories": trajectories} if trajectories else {})
        | {"outcomes": outcome_strings(m["outcome"])},
    )
