"""The outcome metrics: one table, :data:`METRICS`, that every reader of a rate takes its
keys, labels and outcomes from (imports neither numpy nor torch).

A metric is a set of :class:`~.outcomes.Outcome` codes (goal reach is ``REACHED``, LOS is
``AIRCRAFT_LOS`` or ``STORM_LOS``) with the spellings each reader uses for it: its key in the
training log and its rates dicts (``progress.csv``), its key in evaluation result files
(``rates``, ``episode_counts``), and its labels in summaries and report tables. The readers are
``torchrl_maf.evaluation.result`` (the schema and its checks), ``torchrl_maf.evaluation.report``
(the table columns), ``torchrl_maf.training.metrics`` (the rates of ``EpisodeTracker`` and the
evaluations) and ``torchrl_maf.training.state`` (the logged columns); docs/architecture.md,
"Adding a metric".
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from .outcomes import FINAL_OUTCOMES, Outcome

__all__ = ["Metric", "METRICS"]


@dataclass(frozen=True)
class Metric:
    """One outcome metric: the fraction of aircraft-runs whose outcome is one of ``outcomes``.

    Attributes:
        key: its key in the training log (``progress.csv``) and in the rates dicts of
            ``torchrl_maf.training`` (``"reached"``, ``"los"``, ...).
        label: its short human label in summaries and table headings (``"goal reach"``).
        outcomes: the outcome codes it counts.
        result_key: its key in a result file's ``rates`` (default: ``key``; ``"total_los"``).
        count_title: the heading of its count in a table of the outcome partition (``"Left"``);
            None for a metric of several outcomes (its count is their sum).
        episode_key: its key in a result file's ``episode_counts`` / ``episode_rates``, or None
            when results carry no per-episode rate of it.
        episode_all: per episode, whether every aircraft must show it (``all_reached``) or
            any one (``any_storm_los``).
        episode_doc: what a run must show to count (``EPISODE_KEYS``' description).
        logged: whether training log rows and the training rates dicts carry it.

    The rate of several outcomes is the sum of their rates (the floats the training log has
    always written); a result file's rate of it is the sum of their counts over the total.

    Example:
        >>> los = Metric.from_key("los")
        >>> los.result_key, los.episode_key, los.outcomes == (Outcome.AIRCRAFT_LOS, Outcome.STORM_LOS)
        ('total_los', 'any_los', True)
        >>> los.count({"aircraft_los": 3, "storm_los": 1}), Metric.from_key("reached").title
        (4, 'Goal reach')
    """

    key: str
    label: str
    outcomes: tuple[Outcome, ...]
    result_key: str = ""
    count_title: str | None = None
    episode_key: str | None = None
    episode_all: bool = False
    episode_doc: str = ""
    logged: bool = False

    def __post_init__(self) -> None:
        if not self.outcomes or Outcome.FLYING in self.outcomes:
            raise ValueError(f"metric {self.key!r}: outcomes must be final outcomes")
        if not self.result_key:
            object.__setattr__(self, "result_key", self.key)

    @property
    def title(self) -> str:
        """The label as a column heading: ``"Aircraft LOS"``, ``"Goal reach"``."""
        return self.label[:1].upper() + self.label[1:]

    @property
    def episode_label(self) -> str:
        """The per-episode rate's label: ``"all reached"``, ``"any aircraft LOS"``."""
        what = self.outcomes[0].label if len(self.outcomes) == 1 else self.label
        return f"{'all' if self.episode_all else 'any'} {what}"

    def hits(self, outcomes: Any) -> Any:
        """Where an array of outcome codes (numpy or torch) is one of this metric's."""
        mask = outcomes == self.outcomes[0]
        for o in self.outcomes[1:]:
            mask = mask | (outcomes == o)
        return mask

    def rate(self, outcomes: Any) -> float:
        """The fraction of a non-empty numpy array of outcome codes this metric counts (for
        several outcomes, the sum of their fractions)."""
        return sum(float((outcomes == o).mean()) for o in self.outcomes)

    def count(self, counts: Mapping[str, int]) -> int:
        """Its aircraft-runs, from the counts per outcome key (a result's ``counts``)."""
        return sum(counts[o.key] for o in self.outcomes)

    def rate_from_counts(self, counts: Mapping[str, int], n: int) -> float:
        """:meth:`rate` from the counts per outcome key of ``n`` aircraft-runs: the same float
        as :meth:`rate` of the outcomes they count."""
        return sum(counts[o.key] / n for o in self.outcomes)

    @classmethod
    def from_key(cls, key: str) -> Metric:
        """The metric of :data:`METRICS` whose :attr:`key` is ``key``; an unknown key raises
        ValueError."""
        for m in METRICS:
            if m.key == key:
                return m
        raise ValueError(f"unknown metric {key!r}; allowed: {[m.key for m in METRICS]}")


_A, _S = Outcome.AIRCRAFT_LOS, Outcome.STORM_LOS

#: the outcome metrics, in the order every reader writes them (result ``rates`` and
#: ``episode_counts``, training log columns): one per final outcome (the partition of the
#: aircraft-runs, in :data:`~.outcomes.FINAL_OUTCOMES` order), then those of several outcomes
METRICS: tuple[Metric, ...] = (
    Metric(
        "reached",
        "goal reach",
        (Outcome.REACHED,),
        count_title="Reached",
        episode_key="all_reached",
        episode_all=True,
        episode_doc="every aircraft of the run reached its exit",
        logged=True,
    ),
    Metric(
        "aircraft_los",
        "aircraft LOS",
        (_A,),
        count_title="Aircraft LOS",
        episode_key="any_aircraft_los",
        episode_doc="at least one aircraft-aircraft loss of separation",
        logged=True,
    ),
    Metric(
        "storm_los",
        "storm LOS",
        (_S,),
        count_title="Storm LOS",
        episode_key="any_storm_los",
        episode_doc="at least one aircraft-storm loss of separation",
        logged=True,
    ),
    Metric("left_airspace", "left airspace", (Outcome.LEFT_AIRSPACE,), count_title="Left"),
    Metric("timeout", "timeout", (Outcome.TIMEOUT,), count_title="Timeout"),
    Metric(
        "los",
        "LOS",
        (_A, _S),
        result_key="total_los",
        episode_key="any_los",
        episode_doc="at least one loss of separation of either kind",
        logged=True,
    ),
)

# the table's single-outcome metrics are the outcome partition, in order, under their keys
assert [m.outcomes for m in METRICS if len(m.outcomes) == 1] == [(o,) for o in FINAL_OUTCOMES]
assert all(m.key == m.outcomes[0].key for m in METRICS if len(m.outcomes) == 1)
