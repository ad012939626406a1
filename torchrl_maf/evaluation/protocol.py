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

Size: runs are flown in chunks of at most :func:`default_max_batch` runs unless ``max_batch``
says otherwise (a chunk's estimated memory, :func:`run_bytes`, within
:data:`DEFAULT_CHUNK_BYTES`: 4596 runs of paper-n8, 476 of scale-600), so memory does not
grow with ``n_runs`` but by the few bytes per run the result keeps (:func:`kept_bytes`);
an evaluation of at most one default chunk is flown in one batch, as before chunking became
the default. A request whose estimate exceeds the memory available (:func:`available_memory`)
is refused before any run (:func:`plan_evaluation`).
"""

from __future__ import annotations

import contextlib
import gc
import inspect
import json
import math
import multiprocessing
import os
import pickle
import platform
import sys
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from storm_airspace import FINAL_OUTCOMES, AirspaceConfig, Outcome, as_scenario
from storm_airspace._limits import json_loads_limited, read_text_limited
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
    "DEFAULT_CHUNK_BYTES",
    "MAX_RESULT_BYTES",
    "EvaluationPlan",
    "plan_evaluation",
    "default_max_batch",
    "run_bytes",
    "kept_bytes",
    "result_file_bytes",
    "available_memory",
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
        return write_text_atomic(path, _dumps(self.to_dict()) + "\n")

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
        """Read a result JSON; a missing, unparsable or malformed file raises ValueError.

        The file is read only if it is a regular file of at most :data:`MAX_RESULT_BYTES`
        (checked on its size before reading: parsing JSON takes about seven times the file's
        size in memory), and parsed only if its ``[ ]`` and ``{ }`` nest at most 64 deep
        (``storm_airspace._limits``); either refusal is one line naming the file.
        """
        label = f"result file {str(path)!r}"
        try:
            text = read_text_limited(path, what="result file", max_bytes=MAX_RESULT_BYTES)
        except FileNotFoundError as err:
            raise ValueError(str(err)) from None
        try:
            d = json_loads_limited(text, where=label)  # NaN is read too, for other writers
        except ValueError as err:
            why = str(err).removeprefix(f"{label} could not be parsed: ")
            raise ValueError(f"{label} is not valid JSON: {why}") from None
        return cls.from_dict(d, where=label)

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


def _dumps(d: dict) -> str:
    """``json.dumps(d, indent=1)``, byte for byte, at a fraction of the memory and time for
    the per-run outcomes (``d["extra"]["outcomes"]``, one string a run).

    With ``indent`` set, ``json`` encodes in Python and holds a few objects per list item
    before joining them (about 150 bytes a run); the outcome list is encoded instead by the
    C encoder (no ``indent``, separators that write the same line breaks) and put in place of
    a unique placeholder.
    """
    extra = d.get("extra")
    runs = extra.get("outcomes") if isinstance(extra, Mapping) else None
    if not isinstance(runs, list) or not runs or not all(isinstance(r, str) for r in runs):
        return json.dumps(d, indent=1)
    token = f"outcomes-{uuid.uuid4().hex}"
    text = json.dumps({**d, "extra": {**extra, "outcomes": token}}, indent=1)
    # "extra" sits at level 1 and its "outcomes" at level 2: items are indented by 3 spaces
    items = json.dumps(runs, separators=(",\n   ", ": "))
    return text.replace(json.dumps(token), "[\n   " + items[1:-1] + "\n  ]", 1)


def _jsonable(x: Any) -> Any:
    if isinstance(x, str):  # first: the per-run outcomes are millions of them
        return x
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


# ---------------------------------------------------------------------------- size
#: bytes one run takes while it flies, per aircraft, aircraft pair and aircraft-storm pair:
#: an envelope (about 20 % over) of the peak memory per run measured for the shipped methods
#: (straight 2.7 KB per aircraft, learned policies 7 to 10 KB, MVP's pairwise terms 0.2 KB
#: per pair, 0.16 KB per aircraft-storm pair; docs/benchmarks.md, "Evaluation at any size")
_BYTES_PER_AIRCRAFT = 12_000
_BYTES_PER_PAIR = 250
_BYTES_PER_AIRCRAFT_STORM = 200
#: the estimated memory of one chunk of runs when ``max_batch`` is not given: 4596 runs of
#: paper-n8, 476 of scale-600, so every published evaluation (at most 300 runs) is one batch
DEFAULT_CHUNK_BYTES = 512 * 2**20
#: largest result file :meth:`EvaluationResult.load` reads: about 4.47 million runs of 8
#: aircraft (the per-run outcomes take ``n_aircraft + 7`` bytes a run, :func:`result_file_bytes`);
#: parsing takes about seven times the file's size in memory (423 MB for 63 MiB)
MAX_RESULT_BYTES = 64 * 2**20
#: a result file's size without its per-run outcomes and trajectories (bytes, rounded up)
_RESULT_BASE_BYTES = 8 * 2**10
#: a recorded run's trajectory in a result file, per aircraft and step (bytes, rounded up)
_TRAJECTORY_BYTES = 64


def run_bytes(n_aircraft: int, n_storms: int) -> int:
    """The estimated peak memory (bytes) of one run while it flies: the simulator's state,
    the TensorDicts of a step and the policy's work, for any shipped method.

    Example:
        >>> run_bytes(8, 3)  # paper-n8
        116800
    """
    n, s = int(n_aircraft), int(n_storms)
    return _BYTES_PER_AIRCRAFT * n + _BYTES_PER_PAIR * n * n + _BYTES_PER_AIRCRAFT_STORM * n * s


def kept_bytes(n_aircraft: int) -> int:
    """The memory (bytes, at most) the result keeps of each run until it is built and saved.

    A run's outcome string (``n_aircraft`` digits, 49 + N bytes where no other run shares it)
    and its list slot, its return (4 bytes), its heading changes (1 or 2 bytes per aircraft)
    and distance ratios (8 bytes per reached aircraft), the float64 copies the means and SDs
    of both take at the end, and the outcome list's JSON text when it is saved.

    Example:
        >>> kept_bytes(8)
        352
    """
    return 96 + 32 * int(n_aircraft)


def result_file_bytes(n_runs: int, n_aircraft: int, *, recorded: int = 0, steps: int = 0) -> int:
    """The estimated size (bytes, rounded up) of the result file of an evaluation: a few KB,
    ``n_aircraft + 7`` bytes per run for the per-run outcomes (one JSON line each), and the
    trajectories of ``recorded`` runs of at most ``steps`` steps.

    Example:
        >>> result_file_bytes(100, 8)
        9692
    """
    n = int(n_aircraft)
    return (
        _RESULT_BASE_BYTES
        + int(n_runs) * (n + 7)
        + int(recorded) * int(steps) * n * _TRAJECTORY_BYTES
    )


def default_max_batch(config: AirspaceConfig) -> int:
    """The chunk size when ``max_batch`` is not given: the most runs whose estimated memory
    (:func:`run_bytes`) fits :data:`DEFAULT_CHUNK_BYTES`, at least 1.

    A function of the config alone, never of the machine, so that a seed gives the same
    numbers everywhere (at ``sigma > 0`` the chunk size decides the noise).

    Example:
        >>> from storm_airspace import preset_config
        >>> default_max_batch(preset_config("paper-n8")), default_max_batch(preset_config("scale-600"))
        (4596, 476)
    """
    return max(1, DEFAULT_CHUNK_BYTES // run_bytes(config.n_aircraft, config.n_storms))


def _read_int(path: str) -> int | None:
    try:
        with open(path) as f:
            text = f.read(64).strip()
    except (OSError, ValueError):
        return None
    return int(text) if text.isdigit() else None


def available_memory() -> int | None:
    """The memory (bytes) this process may still take: ``MemAvailable`` of /proc/meminfo,
    lowered to what a cgroup limit leaves (v2 ``memory.max``, v1 ``memory.limit_in_bytes``);
    where there is no /proc, the physical memory (``os.sysconf``); None where neither is known.
    """
    avail = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        avail = None
    if avail is None:
        try:
            avail = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (AttributeError, ValueError, OSError):
            return None
    for limit, used in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        (
            "/sys/fs/cgroup/memory/memory.limit_in_bytes",
            "/sys/fs/cgroup/memory/memory.usage_in_bytes",
        ),
    ):
        lim, cur = _read_int(limit), _read_int(used)
        if lim is not None and cur is not None and lim < 2**60:  # v1 writes 2**63 for none
            avail = min(avail, max(lim - cur, 0))
    return avail


def _magnitude(n: int) -> str:
    """``1eK`` for a huge integer: ``float()`` overflows past 1e308 and ``str()`` refuses more
    than 4300 digits, but a message needs only the order of magnitude."""
    return f"1e{int(n.bit_length() * math.log10(2))}"


def _size(n: int) -> str:
    if n >= 10**18:
        return f"{_magnitude(n)} bytes"
    for unit, scale in (("TB", 10**12), ("GB", 10**9), ("MB", 10**6), ("KB", 10**3)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{n} bytes"


def _count_text(n: int, noun: str = "") -> str:
    """``n`` for a message, an order of magnitude where it is huge (``--runs 1e300``)."""
    text = str(n) if n < 10**15 else _magnitude(n)
    if not noun:
        return text
    return f"{text} {noun}" if n == 1 else f"{text} {noun}s"


@dataclass(frozen=True)
class EvaluationPlan:
    """How an evaluation will fly, and what it is estimated to take (:func:`plan_evaluation`).

    Attributes:
        config: the AirspaceConfig flown (preset, overrides, scenario and sigma applied).
        n_runs: runs; chunk: runs side by side at most; chunks: their number.
        workers: processes that fly the chunks (at most ``chunks``).
        run_bytes: estimated peak memory of one run while it flies (:func:`run_bytes`).
        memory_bytes: the estimate of the whole evaluation: the chunks in memory at once
            (one, or ``workers`` plus the one this process draws scenarios in) and what the
            result keeps of every run (:func:`kept_bytes`).
        available_bytes: :func:`available_memory` when planned (None: not known).
    """

    config: AirspaceConfig
    n_runs: int
    chunk: int
    chunks: int
    workers: int
    run_bytes: int
    memory_bytes: int
    available_bytes: int | None


def plan_evaluation(
    *,
    scenario: Any = None,
    preset: str | None = None,
    config: AirspaceConfig | Mapping | None = None,
    n_runs: int = 100,
    sigma: float | None = None,
    max_batch: int | None = None,
    workers: int = 1,
    check_memory: bool = True,
) -> EvaluationPlan:
    """The chunking of an evaluation and its memory estimate; refuses one the machine cannot
    hold, before anything is built (the arguments are those of :func:`evaluate`).

    Raises:
        ValueError: (one line, the estimate and the limit) the estimated memory exceeds
            :func:`available_memory` (with ``check_memory``), or a bad argument.

    Example:
        >>> plan = plan_evaluation(preset="paper-n8", n_runs=10_000)
        >>> plan.chunk, plan.chunks
        (4596, 3)
    """
    _check_positive_int("n_runs", n_runs)
    _check_positive_int("max_batch", max_batch, allow_none=True)
    _check_positive_int("workers", workers)
    sc = as_scenario(scenario)
    overrides = {} if sigma is None else {"sigma": float(sigma)}
    cfg = make_config(config, preset=preset, **overrides)
    if sc is not None:
        cfg = sc.config(cfg)
    return _plan(cfg, n_runs, max_batch, workers, check_memory=check_memory)


def _plan(
    cfg: AirspaceConfig,
    n_runs: int,
    max_batch: int | None,
    workers: int,
    *,
    check_memory: bool = True,
    env: bool = False,
) -> EvaluationPlan:
    if env:  # the env's own runs, in one batch that already exists
        chunk = n_runs
    elif max_batch is not None:
        chunk = min(max_batch, n_runs)
    else:  # the default chunk, or an equal share per worker where that is smaller
        chunk = min(default_max_batch(cfg), -(-n_runs // workers))
    chunks = -(-n_runs // chunk)
    n_proc = 1 if env else min(workers, chunks)
    per_run = run_bytes(cfg.n_aircraft, cfg.n_storms)
    in_memory = 1 if n_proc == 1 else n_proc + 1  # the pool's, and the scenarios drawn here
    flying = in_memory * chunk * per_run
    kept = n_runs * kept_bytes(cfg.n_aircraft)
    plan = EvaluationPlan(
        config=cfg,
        n_runs=n_runs,
        chunk=chunk,
        chunks=chunks,
        workers=n_proc,
        run_bytes=per_run,
        memory_bytes=flying + kept,
        available_bytes=available_memory() if check_memory and not env else None,
    )
    avail = plan.available_bytes
    if avail is not None and plan.memory_bytes > avail:
        n, s = cfg.n_aircraft, cfg.n_storms
        if per_run > avail:
            fix = "fly fewer aircraft or storms"
        elif flying >= kept and chunk > 1:
            most = max(1, (avail - kept) // (in_memory * per_run))
            fix = f"pass a smaller max_batch (at most {most})"
        else:
            fix = f"fly fewer runs (at most about {max(avail - flying, 0) // kept_bytes(n)})"
        at_once = f"{in_memory} chunks" if in_memory > 1 else "a chunk"
        raise ValueError(
            f"evaluate: {_count_text(n_runs)} runs of {n} aircraft and {s} storms need about "
            f"{_size(plan.memory_bytes)} of memory by the estimate ({_size(flying)} for "
            f"{at_once} of {_count_text(chunk, 'run')} at {_size(per_run)} a run, "
            f"{_size(kept)} for the {kept_bytes(n)} bytes a run the result keeps), more than "
            f"the {_size(avail)} available on this machine; {fix}"
        )
    return plan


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
    progress: bool = False,
    check_memory: bool = True,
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
        max_batch: at most this many runs side by side, the chunk size (None:
            :func:`default_max_batch`, the runs whose estimated memory fits
            :data:`DEFAULT_CHUNK_BYTES`, e.g. 4596 of paper-n8; with ``workers > 1`` at most
            ``ceil(n_runs / workers)``, so each worker gets a chunk).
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
        progress: show a progress bar of the runs done on stderr (tqdm).
        check_memory: refuse, before any run, an evaluation whose estimated memory exceeds
            what the machine has available (:func:`plan_evaluation`); False flies it anyway.

    Identity across chunk sizes: the scenarios of a seed never depend on the chunking; at
    ``sigma = 0`` nothing else is random, so the outcomes agree across chunk sizes as far as
    the policy's own arithmetic does not depend on the batch size (the planners and the
    shipped policies agree in the tests); at ``sigma > 0`` the noise stream of a chunk
    starts at its first run, so another chunk size flies other noise and other numbers.
    Memory: what the result keeps of a run is compact (:func:`kept_bytes`: its outcome
    string, its return, its aircraft's heading changes and distance ratios), so an
    evaluation takes one chunk's memory and a few hundred bytes a run, whatever ``n_runs``.

    Returns:
        The :class:`EvaluationResult`.

    Raises:
        ValueError: a bad argument, or (one line, before any run) an evaluation whose
            estimated memory exceeds what is available.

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
    # before anything is built: a request the machine cannot hold is one line, not a crash
    plan = _plan(cfg, n_runs, max_batch, workers, check_memory=check_memory, env=env is not None)
    chunk, n_proc = plan.chunk, plan.workers
    record = sorted({int(r) for r in record_runs if 0 <= int(r) < n_runs})
    factory = _is_factory(policy)
    starts = range(0, n_runs, chunk)
    scen_rng = np.random.default_rng(int(seed))
    tally = _Tally(cfg)
    name = method or _method_name(policy)
    bar = _progress_bar(progress, n_runs, name)
    tic = time.perf_counter()
    try:
        if env is not None:
            td = env.reset()
            tally.add(_fly_chunk(policy, factory, env, td, 0, record, cfg, bar.at(0)))
        elif n_proc == 1:
            with _garbage_collector(plan) as collect:
                for start in starts:
                    b = min(chunk, n_runs - start)
                    e, td = _chunk_env(cfg, sc, device, b, scen_rng, seed, start)
                    c = _fly_chunk(policy, factory, e, td, start, record, cfg, bar.at(start))
                    tally.add(c)
                    del e, td, c  # before the next chunk's env: one chunk in memory at a time
                    collect()
        else:
            label = repr(name) if name != "policy" else repr(policy)
            pool = _fly_in_pool(
                policy, label, factory, cfg, sc, seed, n_runs, chunk, starts, record, n_proc,
                scen_rng,
            )  # fmt: skip
            with _garbage_collector(plan) as collect:  # this process builds envs too
                for start, c in pool:
                    tally.add(c)
                    bar.reach(start + min(chunk, n_runs - start))
                    collect()
    finally:
        bar.close()
    wall = time.perf_counter() - tic
    return tally.result(
        method=name,
        preset=preset,
        scenario=None if sc is None else sc.to_dict(),
        seed=int(seed),
        n_runs=n_runs,
        wall=wall,
        workers=n_proc,
        torch_threads=1 if n_proc > 1 else torch.get_num_threads(),
    )


@contextlib.contextmanager
def _garbage_collector(plan: EvaluationPlan) -> Iterator[Callable[[], None]]:
    """A callback to call after each chunk: it frees the garbage the chunk left.

    The env of a chunk sits in reference cycles (TorchRL's specs and bound methods), so
    part of it is freed only by a full collection, which the interpreter runs rarely among
    the ~450,000 long-lived objects torch brings (about 170 ms each): without one, the RSS
    of 30 chunks of 1000 runs of paper-n8 grew by 2.5 MB a chunk. With several chunks the
    objects alive at the start are frozen (``gc.freeze``) for the evaluation, so that each
    collection looks only at what the chunks made (0.1 ms). Where something else has frozen
    objects already (``unfreeze`` would thaw them too), a full collection runs instead once
    the chunks flown since the last one reach :data:`DEFAULT_CHUNK_BYTES` by the estimate.
    """
    if plan.chunks == 1:
        yield lambda: None
        return
    if gc.get_freeze_count() == 0:
        gc.freeze()
        try:
            yield gc.collect
        finally:
            gc.unfreeze()
        return
    flown = [0]

    def collect() -> None:
        flown[0] += plan.chunk * plan.run_bytes
        if flown[0] >= DEFAULT_CHUNK_BYTES:
            flown[0] = 0
            gc.collect()

    yield collect


class _Bar:
    """A tqdm bar of the runs done (or nothing): ``at(start)`` is the callback of the chunk
    from run ``start``, called with the runs of that chunk done so far."""

    def __init__(self, bar: Any = None) -> None:
        self._bar = bar

    def at(self, start: int) -> Callable[[int], None] | None:
        if self._bar is None:
            return None
        return lambda k: self.reach(start + k)

    def reach(self, n: int) -> None:
        """Show ``n`` runs done (chunks are merged in order, so ``n`` only grows)."""
        if self._bar is not None and n > self._bar.n:
            self._bar.update(n - self._bar.n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def _progress_bar(progress: bool, n_runs: int, name: str) -> _Bar:
    if not progress:
        return _Bar()
    from tqdm import tqdm

    bar = tqdm(total=n_runs, desc=str(name), unit="run", file=sys.stderr, mininterval=0.5)
    return _Bar(bar)


def _chunk_env(cfg, sc, device, b: int, scen_rng: np.random.Generator, seed, start: int):
    """The env of the ``b`` runs from ``start``: its scenarios drawn from ``scen_rng`` (the one
    stream of the seed, advanced past them), its noise from the stream ``(seed, start)``."""
    e = StormAirspaceEnv(cfg, num_envs=b, scenario=sc, device=device)
    e.rng = scen_rng
    td = e.reset()
    e.rng = np.random.default_rng([int(seed), start])
    return e, td


def _small_counts(a: np.ndarray) -> np.ndarray:
    """Non-negative integer counts in the smallest unsigned dtype that holds them (the
    heading changes of an aircraft fit a byte or two; float64 copies give the same means)."""
    a = np.asarray(a).reshape(-1)
    if a.size == 0 or a.min() < 0:
        return a
    top = int(a.max())
    for dt in (np.uint8, np.uint16, np.uint32):
        if top <= np.iinfo(dt).max:
            return a.astype(dt)
    return a


def _fly_chunk(
    policy,
    factory: bool,
    e: StormAirspaceEnv,
    td,
    start: int,
    record,
    cfg: AirspaceConfig,
    progress: Callable[[int], None] | None = None,
) -> dict:
    """Fly one chunk (runs ``start`` .. ``start + e.num_envs - 1``); a picklable dict back of
    what the result keeps, compact: outcome codes (int8), distance ratios of the reached
    aircraft, heading changes (:func:`_small_counts`), returns (float32)."""
    pol = policy(e) if factory else policy
    if hasattr(pol, "reset_stats"):
        pol.reset_stats()
    b = e.num_envs
    recorders = {r: e.recorder(r - start) for r in record if start <= r < start + b}
    decision_ms: list[float] = []
    flight = fly(
        pol,
        e,
        td,
        recorders=list(recorders.values()),
        decision_ms=decision_ms,
        progress=progress,
    )
    m = e.metrics()
    outcome = np.asarray(m["outcome"])
    if (outcome == Outcome.FLYING).any():  # pragma: no cover - the step cap ends every aircraft
        raise RuntimeError("some aircraft have no outcome at the end of the evaluation")
    return {
        "outcome": outcome.reshape(b, -1).astype(np.int8),  # codes 0 to 5
        "ratio": distance_ratios(m, cfg),
        "heading_changes": _small_counts(m["heading_changes"]),
        "returns": flight.returns.numpy(),  # numpy: tensors would travel by shared memory
        "steps": flight.steps,
        "decision_ms": np.asarray(decision_ms, dtype=np.float64),
        "trajectories": {str(r): rec.recording.to_dict() for r, rec in recorders.items()},
        "stats": pol.evaluation_stats() if hasattr(pol, "evaluation_stats") else None,
    }


class _Tally:
    """What the result keeps of the chunks, merged in chunk order as they come.

    Counts and per-episode counts are summed. The distance ratios, heading changes and
    returns are kept (compactly) and concatenated at the end rather than summed by chunk:
    their means and SDs are then numpy's over the whole array, the numbers of one batch.
    Each run's outcome string is made as its chunk arrives; runs with the same outcomes
    share one string object (1107 of 2000 runs of straight on paper-n8 did), so such a run
    costs a list slot.
    """

    #: most distinct outcome strings remembered for sharing (a bound on the cache alone)
    _CACHE = 1 << 16

    def __init__(self, cfg: AirspaceConfig) -> None:
        self.cfg = cfg
        self.counts = dict.fromkeys(OUTCOME_KEYS, 0)
        self.episodes = dict.fromkeys(EPISODE_KEYS, 0)
        self.outcomes: list[str] = []
        self._strings: dict[bytes, str] = {}
        self.ratios: list[np.ndarray] = []
        self.headings: list[np.ndarray] = []
        self.returns: list[np.ndarray] = []
        self.decision_ms: list[np.ndarray] = []
        self.steps = 0
        self.stats: dict | None = None
        self.trajectories: dict[str, dict] = {}

    def add(self, c: dict) -> None:
        o = c["outcome"]
        codes, n = np.unique(o, return_counts=True)
        by_code = dict(zip(codes.tolist(), n.tolist(), strict=True))
        for k, code in OUTCOME_KEYS.items():
            self.counts[k] += by_code.get(code, 0)
        for k, v in episode_outcomes(o).items():
            self.episodes[k] += v
        self._add_strings(o)
        self.ratios.append(c["ratio"])
        self.headings.append(c["heading_changes"])
        self.returns.append(c["returns"])
        self.decision_ms.append(c["decision_ms"])
        self.steps = max(self.steps, int(c["steps"]))
        self.trajectories.update(c["trajectories"])
        if c["stats"] is not None:
            self.stats = _merge_stats(self.stats, c["stats"])

    def _add_strings(self, o: np.ndarray) -> None:
        # the digit string of a row, as outcome_strings writes it: codes are 0 to 5
        if o.shape[1] == 0:
            self.outcomes += [""] * o.shape[0]
            return
        rows = np.ascontiguousarray(o.astype(np.uint8) + ord("0")).view(f"S{o.shape[1]}")
        uniq, inverse = np.unique(rows.reshape(-1), return_inverse=True)
        if len(self._strings) > self._CACHE:
            self._strings.clear()
        objs = []
        for u in uniq.tolist():
            got = self._strings.get(u)
            if got is None:
                got = self._strings[u] = u.decode("ascii")
            objs.append(got)
        self.outcomes += [objs[i] for i in inverse.reshape(-1).tolist()]

    def result(
        self, *, method, preset, scenario, seed, n_runs, wall, workers, torch_threads
    ) -> EvaluationResult:
        cfg = self.cfg
        n = n_runs * cfg.n_aircraft
        counts = dict(self.counts)
        rates = {}
        for k, c in counts.items():
            lo, hi = wilson_interval(c, n)
            rates[k] = {"rate": c / n, "ci_low": lo, "ci_high": hi}
        los = counts["aircraft_los"] + counts["storm_los"]
        lo, hi = wilson_interval(los, n)
        rates["total_los"] = {"rate": los / n, "ci_low": lo, "ci_high": hi}
        episode_rates = {}
        for k, c in self.episodes.items():
            lo, hi = wilson_interval(c, n_runs)
            episode_rates[k] = {"rate": c / n_runs, "ci_low": lo, "ci_high": hi}
        # one at a time, each part list freed once joined: the float64 copies stay small
        hc = np.concatenate(self.headings).astype(np.float64)
        self.headings = []
        headings = {"mean": float(hc.mean()), "sd": float(hc.std(ddof=1)) if n > 1 else 0.0}
        del hc
        ratio = np.concatenate(self.ratios)
        self.ratios = []
        distance = {
            "mean": float(ratio.mean()) if ratio.size else float("nan"),
            "sd": float(ratio.std(ddof=1)) if ratio.size > 1 else 0.0,
            "n": int(ratio.size),
        }
        del ratio
        ret = torch.from_numpy(np.concatenate(self.returns))
        self.returns = []
        reward = {"mean": float(ret.mean()), "sd": float(ret.std()) if ret.numel() > 1 else 0.0}
        decision_ms = np.concatenate(self.decision_ms)
        timing = {
            "decision_ms_mean": float(decision_ms.mean()) if decision_ms.size else 0.0,
            "decision_ms_p95": float(np.percentile(decision_ms, 95)) if decision_ms.size else 0.0,
            "wall_s": float(wall),
            "machine": platform.machine(),
            "torch_threads": torch_threads,
            "workers": int(workers),
        }
        if self.stats is not None:
            timing["policy"] = self.stats
        return EvaluationResult(
            method=method,
            preset=preset,
            scenario=scenario,
            config=cfg.to_dict(),
            seed=seed,
            n_runs=n_runs,
            n_aircraft=cfg.n_aircraft,
            sigma=float(cfg.sigma),
            steps=int(self.steps),
            counts=counts,
            rates=rates,
            episode_counts=dict(self.episodes),
            episode_rates=episode_rates,
            distance_ratio=distance,
            heading_changes=headings,
            reward=reward,
            timing=timing,
            version=torchrl_maf.__version__,
            extra=({"trajectories": self.trajectories} if self.trajectories else {})
            | {"outcomes": self.outcomes},
        )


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
    gc.freeze()  # a worker's own process: its collections after each chunk stay cheap


def _worker_chunk(start: int, b: int, scen_state: dict) -> dict:
    w = _WORKER
    scen_rng = _generator(scen_state)
    e, td = _chunk_env(w["cfg"], w["sc"], "cpu", b, scen_rng, w["seed"], start)
    out = _fly_chunk(w["policy"], w["factory"], e, td, start, w["record"], w["cfg"])
    del e, td
    gc.collect()  # the chunk's env cycles (see _garbage_collector), before the next chunk
    return out


def _generator(state: dict) -> np.random.Generator:
    bit_generator = getattr(np.random, state["bit_generator"])()
    bit_generator.state = state
    return np.random.Generator(bit_generator)


def _fly_in_pool(
    policy, name, factory, cfg, sc, seed, n_runs, chunk, starts, record, n_proc, scen_rng
) -> Iterator[tuple[int, dict]]:
    """The chunks flown by ``n_proc`` processes, ``(start, chunk)`` in chunk order.

    The scenario stream is shared by the chunks in turn, so this process draws the scenarios
    of each chunk first (as the one-process loop does) and hands each worker the stream's
    state at its chunk's first run; the worker draws the same scenarios again. At most
    ``2 * n_proc`` chunks are handed out ahead of the one merged next, so the chunks waiting
    in memory do not grow with the runs.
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

    def jobs() -> Iterator[tuple[int, int, dict]]:
        for start in starts:
            b = min(chunk, n_runs - start)
            state = scen_rng.bit_generator.state
            _chunk_env(cfg, sc, "cpu", b, scen_rng, seed, start)  # advance past its scenarios
            yield start, b, state

    with ProcessPoolExecutor(
        max_workers=n_proc,
        mp_context=multiprocessing.get_context(method),
        initializer=_init_worker,
        initargs=(policy, factory, cfg, sc, int(seed), tuple(record)),
    ) as pool:
        pending: deque = deque()
        try:
            for job in jobs():
                pending.append((job[0], pool.submit(_worker_chunk, *job)))
                if len(pending) >= 2 * n_proc:
                    start, f = pending.popleft()
                    yield start, f.result()
            while pending:
                start, f = pending.popleft()
                yield start, f.result()
        except BaseException:
            for _, f in pending:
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
    progress: Callable[[int], None] | None = None,
) -> Flight:
    """The one rollout loop: step every scenario of ``env`` with ``policy`` until every
    aircraft has an outcome (or ``max_steps``), deterministically and without gradients.

    No reset in between, so a finished scenario waits for the others (TorchRL's
    ``env.rollout`` would reset it). ``td`` is the reset TensorDict (``env.reset()`` if
    None); each recorder (``env.recorder(i)``) is called after the reset and every step;
    ``decision_ms`` collects the policy's time per deciding aircraft of each step;
    ``progress`` is called after the reset and every step with the number of scenarios done.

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
            done = td[keys.DONE]
            if progress is not None:
                progress(int(done.reshape(env.num_envs, -1).all(-1).sum()))
            if bool(done.all()) or steps >= cap:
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
