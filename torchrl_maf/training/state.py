"""Everything a training run must save to resume: one object with ``state_dict``."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from omegaconf import OmegaConf
from storm_airspace import METRICS

from .checkpoint import (
    ALGORITHM_KEYS,
    DEFAULT_RECIPE,
    RESUME_OVERRIDABLE,
    load_checkpoint,
    resume_config,
    rng_state,
    save_training_checkpoint,
    set_rng_state,
)

__all__ = ["TrainingState"]

#: the run counters every checkpoint carries
COUNTERS = ("iteration", "frames", "episodes", "updates", "wall_s")
#: the batch statistics (EpisodeTracker) every log row carries: the mean return, the outcome
#: rates of ``storm_airspace.METRICS`` marked ``logged`` (reached, aircraft_los, storm_los,
#: los), and the per-step cost rate
LOGGED = ("episode_reward", *(m.key for m in METRICS if m.logged), "cost_rate")


class TrainingState:
    """The algorithm (networks, optimisers, noise), the replay buffer, the counters and the
    random streams of a run, saved and restored together.

    Args:
        algorithm: the :class:`~torchrl_maf.algorithms.Algorithm` being trained.
        buffer: the replay buffer.
        env: the training env (its scenario stream is part of the state).
        recipe: the command whose checkpoints these are (default ``train``; only that command
            resumes them, :func:`~torchrl_maf.training.checkpoint.load_checkpoint`).
        keys: the entries of ``algorithm.state_dict()`` (default: ``train``'s algorithms').

    Example:
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_maf.envs import StormAirspaceEnv
        >>> class Alg:  # any object with state_dict / load_state_dict
        ...     def state_dict(self): return {"w": 1}
        ...     def load_state_dict(self, s): self.w = s["w"]
        >>> env = StormAirspaceEnv(num_envs=1, n_aircraft=2, seed=0)
        >>> state = TrainingState(algorithm=Alg(), env=env,
        ...     buffer=TensorDictReplayBuffer(storage=LazyTensorStorage(10)))
        >>> state.counters["iteration"] += 3
        >>> s = state.state_dict(with_buffer=False)
        >>> TrainingState(algorithm=Alg(), env=env, buffer=None).load_state_dict(s)
        >>> s["counters"]["iteration"], s["buffer"]
        (3, None)
    """

    def __init__(
        self,
        *,
        algorithm,
        buffer,
        env,
        recipe: str = DEFAULT_RECIPE,
        keys: tuple[str, ...] = ALGORITHM_KEYS,
    ) -> None:
        self.algorithm, self.buffer, self.env = algorithm, buffer, env
        self.recipe, self.keys = str(recipe), tuple(keys)
        self.counters: dict[str, float] = {k: 0 for k in COUNTERS}
        self.counters["wall_s"] = 0.0
        #: the best periodic evaluation so far (:meth:`improved`), and at which iteration
        self.best: dict[str, float] = {"score": float("-inf"), "iteration": 0}
        #: the first periodic evaluation at ``eval.target_reach`` (:mod:`.ttq`), None before;
        #: checkpointed so that a resumed run keeps its first hit
        self.ttq: dict[str, float] | None = None

    def improved(self, evaluation: Mapping[str, float]) -> bool:
        """Whether a periodic evaluation beats every earlier one (score: goal reach minus the
        LOS rate, both per aircraft); if so it becomes the best."""
        score = float(evaluation["reached"]) - float(evaluation["los"])
        if score <= self.best["score"]:
            return False
        self.best = {"score": score, "iteration": int(self.counters["iteration"])}
        return True

    def record(
        self, *, frames: int, stats: Mapping[str, float], losses: list, seconds: dict
    ) -> dict[str, float]:
        """Count one iteration and return its log row: the counters, the batch's ``stats``
        (:data:`LOGGED`), the algorithm's :attr:`log_values`, the mean of the ``losses``
        terms, and the speeds from ``seconds`` (``collect``, ``update``, ``iteration``)."""
        c = self.counters
        c["iteration"] += 1
        c["frames"] += frames
        c["episodes"] += stats["episodes_done"]
        c["updates"] += len(losses)
        c["wall_s"] += seconds["iteration"]
        row = {k: c[k] for k in ("iteration", "frames", "episodes", "updates")}
        row.update(wall_s=round(c["wall_s"], 2), **{k: stats[k] for k in LOGGED})
        row.update(self.algorithm.log_values)
        row.update(fps=frames / max(seconds["collect"], 1e-9))
        row.update(ups=len(losses) / max(seconds["update"], 1e-9) if losses else 0.0)
        if losses:
            row.update({k: float(v) for k, v in torch.stack(losses).mean(0).items()})
        return row

    def save(self, path, *, config: Mapping[str, Any], with_buffer: bool) -> None:
        """Write the checkpoint atomically (:func:`save_training_checkpoint`), with the
        run's ``config`` (a plain dict) so ``resume=`` can check what may change."""
        save_training_checkpoint(
            path,
            {**self.state_dict(with_buffer=with_buffer), "config": dict(config)},
            recipe=self.recipe,
            keys=self.keys,
        )

    def state_dict(self, *, with_buffer: bool) -> dict[str, Any]:
        """The checkpoint's content (the recipe adds its config)."""
        out = {
            **self.algorithm.state_dict(),
            "counters": dict(self.counters),
            "rng": rng_state(self.env),
            "buffer": self.buffer.state_dict() if with_buffer else None,
            "best": dict(self.best),
        }
        if self.ttq is not None:  # only runs with eval.target_reach that reached it
            out["time_to_quality"] = dict(self.ttq)
        return out

    def load_state_dict(self, state: Mapping[str, Any], *, source: str = "checkpoint") -> None:
        """Restore :meth:`state_dict` (a buffer only if one was saved).

        Raises:
            ValueError: one line naming ``source`` when the saved state does not fit.
        """
        try:
            self.algorithm.load_state_dict(state)
            if state.get("buffer") is not None:
                self.buffer.load_state_dict(state["buffer"])
            set_rng_state(state["rng"], self.env)
            self.counters.update({k: state["counters"][k] for k in COUNTERS})
            if "best" in state:  # checkpoints before keep_best have none
                self.best = {k: float(state["best"][k]) for k in ("score", "iteration")}
            if state.get("time_to_quality") is not None:  # older checkpoints have none
                self.ttq = dict(state["time_to_quality"])
        except (RuntimeError, KeyError, TypeError, ValueError, IndexError) as err:
            # the configs agree, so only a damaged or hand-made file gets here
            first = " ".join(str(err).split())[:200] or type(err).__name__
            raise ValueError(
                f"{source}: its saved state does not fit the networks its config builds ({first})"
            ) from None


def resume_run(
    cfg,
    run_dir,
    set_keys,
    *,
    check,
    recipe: str = DEFAULT_RECIPE,
    keys: tuple[str, ...] = ALGORITHM_KEYS,
    groups: tuple[str, ...] = ("algorithm", "filter"),
    overridable: tuple[str, ...] = RESUME_OVERRIDABLE,
) -> tuple[Any, dict, Any]:
    """The stored config, the checkpoint and the run folder of ``cfg.resume`` (a checkpoint
    or its run folder): the run continues in its own folder with its own config; only the
    keys of :data:`~torchrl_maf.training.checkpoint.RESUME_OVERRIDABLE` may differ.

    Args:
        cfg: the composed config with ``resume`` set.
        run_dir: the run folder the caller asked for (must be the checkpoint's, or None).
        set_keys: the keys this invocation set (None: every key of ``cfg`` counts as set).
        check: validates the merged config (raises ValueError).
        recipe: the command resuming it: another recipe's checkpoint is refused.
        keys: the algorithm's entries the checkpoint must hold.
        groups: the recipe's hydra config groups, taken whole from the stored config.
        overridable: the keys that may change (the defaults: ``torchrl-maf train``'s).
    """
    path = Path(cfg.resume)
    folder, path = (path, path / "checkpoint.pt") if path.is_dir() else (path.parent, path)
    # a one-line ValueError for anything but a training checkpoint of this recipe
    ckpt = load_checkpoint(path, recipe=recipe, keys=keys)
    merged = resume_config(
        ckpt["config"],
        OmegaConf.to_container(cfg, resolve=True),
        changed=set_keys,
        source=str(path),
        groups=groups,
        overridable=overridable,
    )
    merged["resume"] = str(path)  # the file itself, for the messages and config.yaml
    cfg = OmegaConf.create(merged)
    check(cfg)
    wanted = run_dir if run_dir is not None else cfg.run_dir
    if wanted and Path(wanted).resolve() != folder.resolve():
        raise ValueError(
            f"resume={str(path)!r} continues in its own run folder {str(folder)!r}, not "
            f"run_dir={str(wanted)!r}: leave run_dir unset"
        )
    return cfg, ckpt, folder
