"""The typed config groups of ``torchrl-maf train``: schedule, collector, eval, checkpoint, logger.

Each group is a kw_only dataclass whose defaults are the recipe's defaults (the schedule's are
``schedule=cpu``'s) and whose fields carry their rule (:class:`Rule`, in the field's
metadata): the range of every value is stated once, here, as data, and one validator
(:func:`check_values`) turns a value outside it into the one-line message the recipe prints,
``eval.runs=0 is invalid: expected an integer >= 1``. A group checks itself when it is built
(:meth:`ConfigGroup.from_mapping`); what one value's rule cannot say (``batch_size`` at most
``buffer_size``, a target reach needing periodic evaluations) is the group's
:meth:`~ConfigGroup.check`. The keys that are no group (the run's own, ``network``) have rule
tables of their own (:data:`RUN_KEYS`, :data:`NETWORK_KEYS`).

:func:`store_schemas` (run when this module is imported) puts the groups into hydra's
ConfigStore as schemas (``schedule/schedule_schema``; ``train_schema`` for train.yaml's
collector, eval, checkpoint and logger; ``lagrange_schema`` for the library recipes'
multiplier block), so a yaml file states only what differs from these defaults. A schema
fixes the keys and the defaults; the types are this module's: the schema's fields take any
value, so that a composed config holds exactly what was written (OmegaConf's own conversion
would take ``checkpoint.save_buffer=1`` as true and store ``collector.timeout: 300`` as
300.0) and a wrong value is named, with what is allowed, by
:func:`~torchrl_maf.training.check_train_config` before any work.
"""

from __future__ import annotations

import copy
import dataclasses
import numbers
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

from torchrl_maf.algorithms import LagrangeConfig, ScheduleConfig

from .collectors import COLLECTOR_BACKENDS
from .logging import check_logger_backend
from .ttq import check_target_reach

__all__ = [
    "COST_MEASURES",
    "NETWORK_KEYS",
    "RUN_KEYS",
    "CheckpointConfig",
    "CollectorConfig",
    "ConfigGroup",
    "EvalConfig",
    "LoggerConfig",
    "Rule",
    "TrainSchedule",
    "check_values",
    "hydra_schema",
    "store_schemas",
]

#: the algorithms' optimisation defaults (lr, tau, gamma, noise, clip), read by TrainSchedule
_OPT = ScheduleConfig()
#: where the multiplier's cost J_c is measured (the recipe's ``cost_measure``)
COST_MEASURES = ("batch", "deterministic")
#: ``logger.wandb_mode`` choices
WANDB_MODES = ("offline", "online", "disabled")


@dataclass(frozen=True)
class Rule:
    """What one config value may be, and the words of the message when it is not.

    Attributes:
        kind: ``int`` (an integer >= ``lo``; a bool is none), ``number`` (a real number in
            [``lo``, ``hi``], each end open or not, finite unless ``finite`` is false),
            ``bool``, ``choice`` (one of ``choices``), ``mapping``, ``path`` (a non-empty
            string or null) or ``check`` (``check(value, key=KEY)`` raises the ValueError).
        lo: the lower bound (int, number).
        hi: the upper bound (number); a string names another key of the same group, whose
            (already checked) value is the bound.
        lo_open: ``lo`` itself is outside the range.
        hi_open: ``hi`` itself is outside the range.
        finite: an infinite number is outside the range (number).
        what: what the message says is expected (number, mapping).
        choices: the allowed values (choice).
        check: the function that checks the value (check).
        nullable: null is allowed too.
        missing: the value a mapping without the key reads as (rule tables; a group's
            absent keys are null unless its field is optional).

    Example:
        >>> Rule("int", lo=1).validate("eval.runs", 0)
        Traceback (most recent call last):
        ...
        ValueError: eval.runs=0 is invalid: expected an integer >= 1
    """

    kind: str
    lo: float | None = None
    hi: float | str | None = None
    lo_open: bool = False
    hi_open: bool = False
    finite: bool = True
    what: str = ""
    choices: tuple = ()
    check: Callable[..., None] | None = None
    nullable: bool = False
    missing: Any = None

    def validate(self, key: str, value: Any, group: Mapping[str, Any] | None = None) -> None:
        """Raise the one-line ``ValueError`` naming ``key`` unless ``value`` keeps this rule
        (``group``: the other values of its group, for a bound named by key)."""
        if value is None and self.nullable:
            return
        if self.kind == "check":
            self.check(value, key=key)
            return
        if self.kind == "choice":
            if value not in self.choices:
                raise ValueError(f"{key}={value!r} is invalid; allowed: {list(self.choices)}")
            return
        if self.kind == "int":
            ok = isinstance(value, int) and not isinstance(value, bool) and value >= self.lo
            what = f"an integer >= {self.lo}"
        elif self.kind == "number":
            ok, what = _in_range(self, value, group or {}), self.what
        elif self.kind == "bool":
            ok, what = isinstance(value, bool), "true or false"
        elif self.kind == "mapping":
            ok, what = isinstance(value, Mapping), self.what
        elif self.kind == "path":
            ok, what = value is None or (isinstance(value, str) and bool(value)), "a path or null"
        else:
            raise ValueError(f"rule kind {self.kind!r} of {key} is unknown")
        if not ok:
            raise ValueError(f"{key}={value!r} is invalid: expected {what}")


def _in_range(rule: Rule, v: Any, group: Mapping[str, Any]) -> bool:
    if not isinstance(v, numbers.Real) or isinstance(v, bool) or v != v:  # NaN fails too
        return False
    hi = group[rule.hi] if isinstance(rule.hi, str) else rule.hi
    if rule.lo is not None and not (v > rule.lo if rule.lo_open else v >= rule.lo):
        return False
    if hi is not None and not (v < hi if rule.hi_open else v <= hi):
        return False
    return not (rule.finite and abs(v) == float("inf"))


# the rules the groups use, by what they say
def integer(lo: int, **kw) -> Rule:
    return Rule("int", lo=lo, **kw)


def number(what: str, **kw) -> Rule:
    return Rule("number", what=what, **kw)


FLAG = Rule("bool")
UNIT = number("0 < value <= 1", lo=0, hi=1, lo_open=True)  # rates and fractions


def check_values(
    values: Mapping[str, Any],
    rules: Mapping[str, Rule],
    section: str = "",
    *,
    names: tuple[str, ...] | None = None,
) -> None:
    """Check ``values`` against ``rules`` (``names``: only those, in that order; default all,
    in the table's order); the first value outside its rule raises the one-line ValueError
    naming ``section.key``. An absent key reads as its rule's ``missing`` value.

    Example:
        >>> check_values({"seed": -1}, RUN_KEYS, names=("seed",))
        Traceback (most recent call last):
        ...
        ValueError: seed=-1 is invalid: expected an integer >= 0
    """
    for name in rules if names is None else names:
        rule = rules[name]
        key = f"{section}.{name}" if section else name
        rule.validate(key, values.get(name, rule.missing), values)


def setting(default: Any, rule: Rule | None = None, *, optional: bool = False) -> Any:
    """A group's field: its default and its rule (None: any value). ``optional``: a mapping
    without the key (a run stored before it existed) takes the default rather than null."""
    if isinstance(default, (dict, list)):
        return field(
            default_factory=lambda: copy.deepcopy(default),
            metadata={"rule": rule, "optional": optional},
        )
    return field(default=default, metadata={"rule": rule, "optional": optional})


@dataclass(kw_only=True)
class ConfigGroup:
    """A typed config group: built, it has checked every field's rule, in field order, and
    then :meth:`check` (what one value's rule cannot say)."""

    #: the group's key in the recipe's config (``eval``), the messages' prefix
    section: ClassVar[str] = ""

    def __post_init__(self) -> None:
        check_values(self._values(), self.rules(), self.section)
        self.check()

    def check(self) -> None:
        """The group's rules between its fields; raise a one-line ValueError."""

    @classmethod
    def rules(cls) -> dict[str, Rule]:
        """The fields' rules, in field order (fields without one take any value)."""
        return {f.name: f.metadata["rule"] for f in fields(cls) if f.metadata.get("rule")}

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any] | None):
        """The group of a composed or stored config's node (None: an empty one). An absent
        key reads as null (and fails its rule), unless its field is optional; keys the group
        does not have are left alone (a stored run's, for the resume to take whole).

        Example:
            >>> EvalConfig.from_mapping({"every": 0, "runs": 2, "final_runs": 2, "seed": 0}).runs
            2
            >>> EvalConfig.from_mapping({"every": 20, "runs": 2, "final_runs": 0, "seed": 0})
            Traceback (most recent call last):
            ...
            ValueError: eval.final_runs=0 is invalid: expected an integer >= 1
        """
        if values is None:
            values = {}
        if not isinstance(values, Mapping):
            names = [f.name for f in fields(cls)]
            raise ValueError(
                f"{cls.section}={values!r} is invalid: expected a mapping of its keys {names}"
            )
        kw = {}
        for f in fields(cls):
            if f.name in values:
                kw[f.name] = values[f.name]
            elif f.metadata.get("optional"):
                kw[f.name] = _default(f)
            else:
                kw[f.name] = None
        return cls(**kw)

    def _values(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _default(f: dataclasses.Field) -> Any:
    return f.default_factory() if f.default is dataclasses.MISSING else f.default


@dataclass(kw_only=True)
class TrainSchedule(ConfigGroup):
    """The ``schedule`` group; its defaults are ``schedule=cpu``'s (recipes/conf/schedule/:
    ``paper`` and ``tiny`` state what differs). One iteration = ``n_envs`` fresh scenarios
    flown for one episode cap, then ``updates_per_batch`` gradient steps.

    Attributes:
        name: the schedule's name (any string).
        n_envs: scenarios per collector batch.
        iterations: collector batches of the run.
        updates_per_batch: gradient steps after each batch.
        batch_size: transitions per gradient step (each holds every aircraft of a scenario);
            at most ``buffer_size``.
        buffer_size: transitions the replay buffer holds.
        lr_actor: actor learning rate (Adam), in (0, 1].
        lr_critic: critics' learning rate, in (0, 1].
        tau: soft target-update rate, in (0, 1].
        gamma: discount, in [0, 1] (the paper's 0.95; 0.99 lets the exit reward reach
            further back).
        sigma_init: exploration noise at the start (action units), >= 0.
        sigma_end: exploration noise after the annealing, in [0, sigma_init].
        anneal_frac: fraction of the run over which sigma decays linearly, in (0, 1].
        grad_clip: gradient-norm clip, > 0.

    Example:
        >>> TrainSchedule(batch_size=512, buffer_size=100)
        Traceback (most recent call last):
        ...
        ValueError: schedule.batch_size=512 is invalid: expected at most schedule.buffer_size=100
    """

    section: ClassVar[str] = "schedule"

    name: str = setting("cpu")
    n_envs: int = setting(16, integer(1))
    iterations: int = setting(200, integer(1))
    updates_per_batch: int = setting(64, integer(1))
    batch_size: int = setting(128, integer(1))
    buffer_size: int = setting(40000, integer(1))
    # the optimisation settings' defaults are the algorithms' own (one definition)
    lr_actor: float = setting(_OPT.lr_actor, UNIT)
    lr_critic: float = setting(_OPT.lr_critic, UNIT)
    tau: float = setting(_OPT.tau, UNIT)
    gamma: float = setting(_OPT.gamma, number("0 <= gamma <= 1", lo=0, hi=1))
    sigma_init: float = setting(_OPT.sigma_init, number("a number >= 0", lo=0))
    sigma_end: float = setting(
        _OPT.sigma_end, number("0 <= sigma_end <= sigma_init", lo=0, hi="sigma_init")
    )
    anneal_frac: float = setting(0.3, UNIT)
    grad_clip: float = setting(_OPT.grad_clip, number("a number > 0", lo=0, lo_open=True))

    def check(self) -> None:
        if self.batch_size > self.buffer_size:
            raise ValueError(
                f"schedule.batch_size={self.batch_size!r} is invalid: expected at most "
                f"schedule.buffer_size={self.buffer_size!r}"
            )


@dataclass(kw_only=True)
class CollectorConfig(ConfigGroup):
    """The ``collector`` group: how batches are collected. Its keys are optional (runs stored
    before them take these defaults). The rules between it and the rest of the config
    (``workers`` must divide ``schedule.n_envs``, asynchronous collection is local only, the
    workers fly on the CPU) are :func:`~torchrl_maf.training.check_train_config`'s.

    Attributes:
        workers: collecting processes (TorchRL's MultiSyncCollector when > 1; each flies
            ``schedule.n_envs / workers`` scenarios with its own seed).
        backend: ``local`` (this machine) or ``ray`` (TorchRL's RayCollector: the workers are
            Ray actors, on a local Ray instance or a cluster; the ray extra).
        sync: false: TorchRL's MultiAsyncCollector, workers in the background each flying
            whole batches while the trainer updates (local only; the batches fly one round of
            updates older weights; not bit-reproducible).
        timeout: seconds any wait on a worker may last (start-up, a batch, a weight sync);
            past it, or at once if a worker dies, the run saves its last whole iteration and
            ends with one line (docs/training.md, "Failures").
        ray_init: ``ray.init`` keyword arguments, e.g. ``+collector.ray_init.address=auto``.
    """

    section: ClassVar[str] = "collector"

    workers: int = setting(1, integer(1), optional=True)
    backend: str = setting("local", Rule("choice", choices=COLLECTOR_BACKENDS), optional=True)
    sync: bool = setting(True, FLAG, optional=True)
    timeout: float = setting(
        300, number("a number of seconds > 0", lo=0, lo_open=True, finite=False), optional=True
    )
    ray_init: dict = setting(
        {}, Rule("mapping", what="a mapping of ray.init keyword arguments"), optional=True
    )


@dataclass(kw_only=True)
class EvalConfig(ConfigGroup):
    """The ``eval`` group: the deterministic evaluations during and after the run.

    Attributes:
        every: iterations between periodic evaluations (0: only the final one).
        runs: scenarios per periodic evaluation.
        final_runs: scenarios of the final evaluation (the paper's 100 runs).
        seed: the evaluation scenarios are fixed by this seed.
        target_reach: time to quality: null, a goal-reach rate in [0, 1], or a method (e.g.
            ``straight+maf``: its goal reach on these ``runs`` scenarios of ``seed``, flown
            once at the start); the first periodic evaluation at or above it is logged
            (``ttq_*`` columns) and kept in policy.pt. It needs ``every`` >= 1.
    """

    section: ClassVar[str] = "eval"

    every: int = setting(20, integer(0))
    runs: int = setting(20, integer(1))
    final_runs: int = setting(100, integer(1))
    seed: int = setting(1000, integer(0))
    target_reach: float | str | None = setting(None, Rule("check", check=check_target_reach))

    def check(self) -> None:
        if self.target_reach is not None and self.every == 0:
            raise ValueError(
                f"eval.target_reach={self.target_reach!r} needs periodic evaluations: "
                "eval.every=0 has none (set eval.every >= 1)"
            )


@dataclass(kw_only=True)
class CheckpointConfig(ConfigGroup):
    """The ``checkpoint`` group.

    Attributes:
        every: iterations between periodic checkpoints (0: only the final one); a killed run
            loses at most this many iterations.
        save_buffer: include the replay buffer (large): needed for a bit-exact resume.
        keep_best: also keep policy_best.pt, the policy of the best periodic evaluation (goal
            reach minus LOS rate, on ``eval.runs`` scenarios of ``eval.seed``).
    """

    section: ClassVar[str] = "checkpoint"

    every: int = setting(20, integer(0))
    save_buffer: bool = setting(False, FLAG)
    keep_best: bool = setting(False, FLAG, optional=True)


@dataclass(kw_only=True)
class LoggerConfig(ConfigGroup):
    """The ``logger`` group (progress.csv is always written).

    Attributes:
        backend: ``csv``, ``wandb`` (its module installed: the wandb extra) or ``none``.
        project: the wandb project.
        wandb_mode: ``offline``, ``online`` or ``disabled``.
    """

    section: ClassVar[str] = "logger"

    backend: str = setting("csv", Rule("check", check=check_logger_backend))
    project: str = setting("torchrl-maf")
    wandb_mode: str = setting("offline", Rule("choice", choices=WANDB_MODES))


#: the rules of train.yaml's top-level keys (the run's own; they are no group)
RUN_KEYS: dict[str, Rule] = {
    "cost_limit": number("0 <= value < 1 (a LOS rate)", lo=0, hi=1, hi_open=True),
    "cost_measure": Rule("choice", choices=COST_MEASURES, missing="batch"),
    "train_escape": FLAG,
    "progress_bar": FLAG,
    "figures": FLAG,
    "leave_penalty": number("a number >= 0", lo=0),
    "seed": integer(0),
    "torch_threads": integer(1),
    "stop_after": integer(1, nullable=True),
    "resume": Rule("path"),
    "run_dir": Rule("path"),
}
#: the rules of train.yaml's ``network`` block
NETWORK_KEYS: dict[str, Rule] = {
    "num_cells": integer(1),
    "depth": integer(0),
    "exit_prior": Rule("bool", missing=False),
}


def hydra_schema(cls: type) -> type:
    """``cls`` as a hydra schema: a dataclass of the same name, fields and defaults, each field
    taking any value (the rules are checked by the recipe, with their own words).

    Example:
        >>> from omegaconf import OmegaConf
        >>> OmegaConf.structured(hydra_schema(CheckpointConfig))
        {'every': 20, 'save_buffer': False, 'keep_best': False}
    """
    spec = []
    for f in fields(cls):
        if f.default is dataclasses.MISSING:
            spec.append((f.name, Any, field(default_factory=f.default_factory)))
        else:
            spec.append((f.name, Any, field(default=f.default)))
    return dataclasses.make_dataclass(cls.__name__, spec, kw_only=True)


#: train.yaml's groups under ``train_schema`` (the schedule is a config group of its own)
TRAIN_GROUPS: dict[str, type[ConfigGroup]] = {
    "collector": CollectorConfig,
    "eval": EvalConfig,
    "checkpoint": CheckpointConfig,
    "logger": LoggerConfig,
}


def store_schemas() -> None:
    """Put the schemas into hydra's ConfigStore (idempotent; run when this module is
    imported): ``schedule/schedule_schema`` (the schedule yamls' defaults list names it),
    ``train_schema`` (train.yaml's collector, eval, checkpoint and logger) and
    ``lagrange_schema`` (:class:`~torchrl_maf.algorithms.LagrangeConfig`: the library
    recipes' ``lagrange`` block, ``lagrange_schema@lagrange``). Their names end in
    ``_schema``: ``--help`` and the recipes' messages leave them out."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    cs.store(group="schedule", name="schedule_schema", node=hydra_schema(TrainSchedule))
    cs.store(name="train_schema", node={k: hydra_schema(c) for k, c in TRAIN_GROUPS.items()})
    cs.store(name="lagrange_schema", node=hydra_schema(LagrangeConfig))


store_schemas()
