"""What every algorithm is: a typed config and a class that turns it into TorchRL parts.

An :class:`Algorithm` owns the pieces a recipe would otherwise hand-wire: the networks, the
TorchRL loss, its optimisers and target updates, the deterministic policy (evaluation,
export) and the exploring one (collection), the multiplier update after each collected batch,
and one gradient step. The recipe keeps the env, the collector, the replay buffer, the
logger and the loop. BenchMARL's ``benchmarl/algorithms`` has the same split.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule

__all__ = ["Algorithm", "AlgorithmConfig", "ScheduleConfig"]


def _err(name: str, value: Any, allowed: str) -> ValueError:
    return ValueError(f"{name}={value!r} is invalid: expected {allowed}")


@dataclass(kw_only=True)
class AlgorithmConfig:
    """The fields every algorithm config has.

    Attributes:
        name: the algorithm's name (run folders, logs, exported policies).
        family: the registered class that builds it (:func:`register_algorithm`).
    """

    name: str = "???"
    family: str = "???"

    def __post_init__(self) -> None:
        for f in ("name", "family"):
            v = getattr(self, f)
            if not isinstance(v, str) or not v or v == "???":
                raise _err(f"algorithm.{f}", v, "a non-empty string")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> AlgorithmConfig:
        """The config from a plain mapping (a composed hydra node); unknown keys are an error."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(
                f"algorithm has unknown key(s) {unknown} for family {values.get('family')!r}; "
                f"allowed: {sorted(known)}"
            )
        return cls(**dict(values))


@dataclass(kw_only=True)
class ScheduleConfig:
    """The optimisation settings an algorithm reads from the recipe's ``schedule`` group.

    Attributes:
        lr_actor: actor learning rate (Adam).
        lr_critic: critics' learning rate (Adam).
        tau: soft target-update rate.
        gamma: discount.
        grad_clip: gradient-norm clip of each parameter group.
        sigma_init: exploration noise at the start (action units, the action is in [-1, 1]).
        sigma_end: exploration noise after the annealing.
        anneal_frames: frames over which sigma decays linearly.
    """

    lr_actor: float = 5e-4
    lr_critic: float = 1e-3
    tau: float = 0.01
    gamma: float = 0.99
    grad_clip: float = 10.0
    sigma_init: float = 1.0
    sigma_end: float = 0.03
    anneal_frames: int = 1

    @classmethod
    def from_schedule(cls, schedule: Mapping[str, Any], *, total_frames: int) -> ScheduleConfig:
        """From the recipe's ``schedule`` node: the fields above, annealing over
        ``anneal_frac * total_frames`` frames."""
        names = {f.name for f in fields(cls)} - {"anneal_frames"}
        kw = {k: float(schedule[k]) for k in names if k in schedule}
        frames = max(1, int(float(schedule.get("anneal_frac", 1.0)) * total_frames))
        return cls(anneal_frames=frames, **kw)


class Algorithm(abc.ABC):
    """Base class: a typed config turned into a loss, optimisers and policies.

    Subclasses set :attr:`config_class` and build everything in ``__init__``.

    Args:
        config: the algorithm's config (an instance of :attr:`config_class`).
        env: the training env; specs, agent count and observation layout are read from it.
        filter: the action filter between actor and env (identity for none).
        schedule: the optimisation settings.
        network: hidden sizes and actor options (``num_cells``, ``depth``, ``exit_prior``).
        cost_limit: the constraint's epsilon (constrained algorithms only).
        device: where the networks, the filter, the noise and the loss live (the env's
            ``device``, the one its outputs are moved to; ``torch.device("cpu")`` default).

    Attributes:
        policy: actor then filter, deterministic (evaluation, export).
        exploration_policy: actor, exploration noise, filter (collection).
        loss: the TorchRL loss module.
    """

    config_class: ClassVar[type[AlgorithmConfig]] = AlgorithmConfig

    policy: TensorDictModule
    exploration_policy: TensorDictModule
    loss: torch.nn.Module

    def device_parts(self) -> dict[str, Any]:
        """The modules whose tensors must live on the run's ``device`` (checked by the
        recipe with :func:`~torchrl_maf.policies.check_on_device`)."""
        return {"exploration_policy": self.exploration_policy, "loss": self.loss}

    @abc.abstractmethod
    def update(self, batch: TensorDictBase) -> TensorDictBase:
        """One gradient step on a sampled batch (targets updated too); the loss terms."""

    def on_batch(self, stats: Mapping[str, float], frames: int) -> None:
        """After each collected batch of ``frames`` frames: multiplier update, noise decay.

        ``stats`` holds the batch's measured rates (``los``: the per-aircraft LOS rate of the
        aircraft that finished, the cost measure J_c; ``aircraft_done``: how many did)."""
        return None  # an algorithm without either has nothing to do

    def replay_data(self, batch: TensorDictBase) -> TensorDictBase:
        """The transitions to store from a collected ``[num_envs, T]`` batch (before it is
        flattened into the replay buffer); by default the batch itself."""
        return batch

    @abc.abstractmethod
    def state_dict(self) -> dict[str, Any]:
        """Everything a resumed run needs (networks, targets, optimisers, noise)."""

    @abc.abstractmethod
    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict`."""

    @property
    def log_values(self) -> dict[str, float]:
        """Scalars to log after each batch (e.g. lambda, sigma)."""
        return {}

    def postfix(self, row: Mapping[str, Any]) -> dict[str, str]:
        """This algorithm's entries of the progress bar, formatted from a logged ``row``
        (which holds :attr:`log_values`); the recipe shows them after its own."""
        return {}

    @property
    def actor_kwargs(self) -> dict[str, Any]:
        """The :func:`~torchrl_maf.modules.make_actor` arguments that rebuild the actor
        (written into exported policy files)."""
        raise NotImplementedError
