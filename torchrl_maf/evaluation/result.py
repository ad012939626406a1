"""The evaluation result: its schema, its validation, and its file (save, load, size).

:class:`EvaluationResult` is what :func:`~.protocol.evaluate` returns and what result files
hold; :meth:`EvaluationResult.from_dict` refuses a dict whose numbers disagree with each
other (rates and intervals with their counts, the config with the setting), so a table is
never printed from a damaged file.
"""

from __future__ import annotations

import json
import math
import uuid
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from storm_airspace import FINAL_OUTCOMES, METRICS, AirspaceConfig, Metric
from storm_airspace._limits import json_loads_limited, read_text_limited

from torchrl_maf._io import write_text_atomic

from .stats import wilson_interval

__all__ = [
    "EPISODE_KEYS",
    "FORMAT",
    "MAX_RESULT_BYTES",
    "OUTCOME_KEYS",
    "RATE_TOLERANCE",
    "EvaluationResult",
    "result_file_bytes",
]

#: outcome key -> simulator outcome code (``storm_airspace.Outcome``, every one but FLYING);
#: the keys partition the aircraft-runs and are the keys result files store
OUTCOME_KEYS: dict[str, int] = {o.key: int(o) for o in FINAL_OUTCOMES}
#: per-episode outcome key -> what a run must show (``storm_airspace.METRICS``' episode keys);
#: the paper never says whether its rates count aircraft or episodes, so results carry both
EPISODE_KEYS: dict[str, str] = {m.episode_key: m.episode_doc for m in METRICS if m.episode_key}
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
#: largest result file :meth:`EvaluationResult.load` reads: about 4.47 million runs of 8
#: aircraft (the per-run outcomes take ``n_aircraft + 7`` bytes a run, :func:`result_file_bytes`);
#: parsing takes about seven times the file's size in memory (423 MB for 63 MiB)
MAX_RESULT_BYTES = 64 * 2**20
#: a result file's size without its per-run outcomes and trajectories (bytes, rounded up)
_RESULT_BASE_BYTES = 8 * 2**10
#: a recorded run's trajectory in a result file, per aircraft and step (bytes, rounded up)
_TRAJECTORY_BYTES = 64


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
        d = self.distance_ratio
        ratio = (
            f"{d['mean']:.2f} +- {d['sd']:.2f}"
            if d.get("n") and d.get("mean") is not None
            else "n/a"
        )
        rates = "  ".join(
            f"{m.label} {100 * self.rates[m.result_key]['rate']:5.1f} %" for m in _SUMMARY_RATES
        )
        counts = ", ".join(f"{m.count_title.lower()} {self.counts[m.key]}" for m in _SUMMARY_COUNTS)
        return (
            f"{self.method:<20} N={self.n_aircraft:<3} sigma={self.sigma:<4g} {rates}  "
            f"({counts}; distance ratio {ratio})" + self._episode_part()
        )

    def _episode_part(self) -> str:
        if not self.episode_rates:
            return ""
        e = self.episode_rates
        return "  episodes: " + ", ".join(
            f"{m.episode_label} {100 * e[m.episode_key]['rate']:.1f} %" for m in _SUMMARY_EPISODES
        )


#: the metrics of :meth:`EvaluationResult.summary`: the paper's three rates in its order
#: (aircraft LOS, storm LOS, goal reach), the counts of the other outcomes, and the
#: per-episode rates
_SUMMARY_RATES = tuple(Metric.from_key(k) for k in ("aircraft_los", "storm_los", "reached"))
_SUMMARY_COUNTS = tuple(Metric.from_key(k) for k in ("left_airspace", "timeout"))
_SUMMARY_EPISODES = tuple(Metric.from_key(k) for k in ("reached", "aircraft_los", "storm_los"))


#: how far a stored rate or interval end may be from the one its counts give: rounding to
#: 0.1 % passes, a changed number does not
RATE_TOLERANCE = 5e-4
#: result rate key of a metric of several outcomes -> how its count is made
#: (``"total_los"`` -> ``"aircraft_los + storm_los"``)
_COUNT_OF = {
    m.result_key: " + ".join(o.key for o in m.outcomes) for m in METRICS if len(m.outcomes) > 1
}


def _episode_parts() -> tuple[tuple[Metric, tuple[str, ...]], ...]:
    """The per-episode "any" metrics of several outcomes, each with its parts' episode keys
    (``any_los``: ``any_aircraft_los``, ``any_storm_los``): a run with any of the whole has
    any of some part, and a run with any of a part has any of the whole."""
    out = []
    for m in METRICS:
        if not m.episode_key or m.episode_all or len(m.outcomes) == 1:
            continue
        parts = tuple(
            p.episode_key for p in METRICS if len(p.outcomes) == 1 and p.outcomes[0] in m.outcomes
        )
        if len(parts) == len(m.outcomes) and all(parts):
            out.append((m, parts))
    return tuple(out)


_EPISODE_PARTS = _episode_parts()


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
    for m, parts in _EPISODE_PARTS:
        whole, got = ec[m.episode_key], [ec[k] for k in parts]
        if whole > sum(got) or whole < max(got):
            raise ValueError(
                f"{where}: episode_counts[{m.episode_key!r}] is inconsistent with its parts"
            )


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
    expected = {m.result_key: m.count(counts) for m in METRICS}
    for k, r in rates.items():
        if k not in expected:
            raise ValueError(
                f"{where}: rates has an unknown key {k!r}; allowed: {sorted(expected)}"
            )
        c = expected[k]
        want = c / total
        if abs(r["rate"] - want) > RATE_TOLERANCE:
            count = f"counts[{k!r}]" if k in counts else _COUNT_OF[k]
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
