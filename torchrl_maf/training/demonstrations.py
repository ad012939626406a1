"""Demonstrations from space-time FMT* for the goal-naming actor.

The rule-residual actor (:mod:`torchrl_maf.modules.rule_residual`) names a target heading as
``safe-bin rule's target + intent * residual_deg``. A teacher that names target headings can
therefore be written in the actor's own action space: ``intent = wrap(teacher - rule) /
residual_deg``, clipped to [-1, 1]; with ``residual_deg = 180`` every heading has an intent,
and the head turns that intent into exactly the teacher's turn-limited action.

:class:`FMTTeacher` is that teacher: FMT* (:class:`~torchrl_maf.planners.FMTPolicy`, which
knows the storms' future and plans the aircraft against each other) and optionally the
safe-bin rule where FMT*'s heading is unsafe by the 12-bin mask. :func:`record_demonstrations`
flies it behind a filter, as evaluation flies (deterministic, MAF-Net's escape turn on), and
keeps, for every active aircraft-step, what the actor reads (observation and mask) and the
teacher's intent; with a ``student`` it flies the student and only labels with the teacher
(DAgger). :func:`fit_intent` regresses the actor's intent network on them.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from storm_airspace import AirspaceConfig, obs_layout
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_maf import keys
from torchrl_maf.filters.geometry import safe_bin_target, wrap_deg
from torchrl_maf.planners import FMTPolicy, decode_state

__all__ = [
    "TEACHER_INTENT",
    "TEACHER_MODES",
    "FMTTeacher",
    "record_demonstrations",
    "hindsight_choice",
    "fit_intent",
    "intent_of",
]

#: mask values are exactly 0 (unsafe), 0.5 and 1: safe above the threshold the filters use
_SAFE_ABOVE = 0.25
#: where :class:`FMTTeacher` writes its target heading in the actor's action space
TEACHER_INTENT = keys.agents("teacher_intent")
#: ``fmt``: FMT*'s heading always; ``mix``: FMT*'s heading where its bin of the 12-bin mask
#: is safe, else the safe-bin rule's target; ``mix-ok``: as ``mix``, and the rule's target
#: also where the aircraft's last FMT* plan failed (it then flies toward the tree node
#: nearest its exit, checking nothing on the last leg); ``pick``: FMT*'s heading for the
#: aircraft of :attr:`FMTTeacher.use_fmt`, the rule's for the others (the hindsight teacher
#: of :func:`hindsight_choice` sets it per scenario)
TEACHER_MODES = ("fmt", "mix", "mix-ok", "pick")


def intent_of(target_deg: torch.Tensor, rule_deg: torch.Tensor, residual_deg: float):
    """The intent that names ``target_deg`` over the rule's ``rule_deg`` (clipped to [-1, 1]).

    Example:
        >>> intent_of(torch.tensor([90.0, 350.0]), torch.tensor([0.0, 10.0]), 180.0)
        tensor([ 0.5000, -0.1111])
    """
    return (wrap_deg(target_deg - rule_deg) / float(residual_deg)).clamp(-1.0, 1.0)


class _FMTHeadings(FMTPolicy):
    """FMTPolicy that keeps the absolute heading it steers toward (before the turn limit)."""

    last_heading: np.ndarray | None = None

    def heading_action(self, pic, heading):
        self.last_heading = np.asarray(heading, np.float64)
        return super().heading_action(pic, heading)

    def plan_ok(self) -> np.ndarray:
        """[E, N] whether each aircraft's last plan reached its goal."""
        return self._ok.copy()


class FMTTeacher(TensorDictModuleBase):
    """FMT* (optionally with the safe-bin rule as fallback) as a target-heading teacher.

    Writes the turn-limited action toward its target to ``("agents", "action")`` (fly it
    behind a filter like any policy) and the target as the rule-residual actor's intent to
    :data:`TEACHER_INTENT`. Stateful like :class:`~torchrl_maf.planners.FMTPolicy`: it
    keeps one plan per aircraft and must see every step of a scenario.

    Args:
        config: the env's AirspaceConfig.
        mode: one of :data:`TEACHER_MODES`.
        residual_deg: the actor's ``residual_deg`` (the intent's unit).
        seed: FMT*'s sample-set seed.
        **fmt_kwargs: further :class:`~torchrl_maf.planners.FMTPolicy` options.

    Example:
        >>> from torchrl_maf.envs import StormAirspaceEnv
        >>> env = StormAirspaceEnv(num_envs=2, n_aircraft=3, seed=0)
        >>> td = FMTTeacher(config=env.config, n_samples=300)(env.reset())
        >>> td["agents", "teacher_intent"].shape, td["agents", "action"].shape
        (torch.Size([2, 3, 1]), torch.Size([2, 3, 1]))
    """

    def __init__(
        self,
        *,
        config: AirspaceConfig,
        mode: str = "mix",
        residual_deg: float = 180.0,
        seed: int = 0,
        **fmt_kwargs,
    ) -> None:
        super().__init__()
        if mode not in TEACHER_MODES:
            raise ValueError(
                f"FMTTeacher mode={mode!r} is invalid: expected one of {TEACHER_MODES}"
            )
        if not (isinstance(residual_deg, (int, float)) and 0 < residual_deg <= 180):
            raise ValueError(
                f"FMTTeacher residual_deg={residual_deg!r} is invalid: expected a number in "
                "(0, 180]"
            )
        self.config, self.mode, self.residual_deg = config, mode, float(residual_deg)
        self.fmt = _FMTHeadings(config=config, seed=seed, **fmt_kwargs)
        lay = obs_layout(config)
        self._h, self._e = lay["heading"].start, lay["exit_bearing_rel"].start
        self.in_keys = [keys.STATE, keys.OBSERVATION, keys.ACTION_MASK]
        self.out_keys = [keys.ACTION, TEACHER_INTENT]
        #: mode ``pick``: [E, N] bool, which aircraft follow FMT* (None: none)
        self.use_fmt: torch.Tensor | None = None

    def reset_stats(self) -> None:
        self.fmt.reset_stats()

    def evaluation_stats(self) -> dict:
        return self.fmt.evaluation_stats()

    def targets(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(teacher's target, rule's target, heading), compass degrees [E, N] (float64)."""
        state = td.get(keys.STATE)
        pic = decode_state(state.detach().cpu().numpy(), self.config)
        self.fmt.act(pic)
        obs = td.get(keys.OBSERVATION).detach().cpu().to(torch.float64)
        mask = td.get(keys.ACTION_MASK).detach().cpu()
        h = torch.rad2deg(torch.atan2(obs[..., self._h], obs[..., self._h + 1])) % 360.0
        rel = torch.rad2deg(torch.atan2(obs[..., self._e], obs[..., self._e + 1]))
        rule = safe_bin_target(mask, h, h + rel)
        fmt = torch.rad2deg(torch.from_numpy(self.fmt.last_heading)) % 360.0
        if self.mode == "fmt":
            return fmt, rule, h
        if self.mode == "pick":
            pick = torch.zeros_like(h, dtype=torch.bool) if self.use_fmt is None else self.use_fmt
            return torch.where(pick.to(h.device), fmt, rule), rule, h
        n = mask.shape[-1]
        fmt_bin = torch.floor(fmt / (360.0 / n)).long() % n
        safe = mask.gather(-1, fmt_bin.unsqueeze(-1)).squeeze(-1) > _SAFE_ABOVE
        use = safe | ~(mask > _SAFE_ABOVE).any(-1)  # no safe bin: the filter decides
        if self.mode == "mix-ok":
            use = use & torch.from_numpy(self.fmt.plan_ok())
        return torch.where(use, fmt, rule), rule, h

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        target, rule, h = self.targets(tensordict)
        obs = tensordict.get(keys.OBSERVATION)
        active = tensordict.get(keys.ACTIVE).squeeze(-1).cpu()
        turn = (wrap_deg(target - h) / self.config.max_turn_deg).clamp(-1.0, 1.0)
        turn = torch.where(active, turn, torch.zeros_like(turn))
        intent = intent_of(target, rule, self.residual_deg)
        tensordict.set(keys.ACTION, turn.unsqueeze(-1).to(obs.dtype).to(obs.device))
        tensordict.set(TEACHER_INTENT, intent.unsqueeze(-1).to(obs.dtype).to(obs.device))
        return tensordict


def _env_at(config: AirspaceConfig, num_envs: int, state: dict):
    """An env whose next reset draws the scenarios a generator in ``state`` draws."""
    from torchrl_maf.envs import StormAirspaceEnv

    env = StormAirspaceEnv(config, num_envs=num_envs)
    env.set_rng_state(state)
    return env


def _reached(policy, config: AirspaceConfig, num_envs: int, state: dict) -> torch.Tensor:
    """[E, N] whether each aircraft reached its exit, ``policy`` flying the scenarios of
    ``state`` (see :func:`_env_at`)."""
    from storm_airspace import Outcome

    from torchrl_maf.evaluation.protocol import fly

    env = _env_at(config, num_envs, state)
    fly(policy, env)
    return torch.from_numpy(env.metrics()["outcome"] == int(Outcome.REACHED))


def hindsight_choice(
    config: AirspaceConfig,
    filt: Callable[[TensorDictBase], TensorDictBase],
    *,
    num_envs: int,
    state: dict,
    **teacher_kwargs,
) -> torch.Tensor:
    """[E, N] the aircraft that should follow FMT*, in hindsight: those that reach their exit
    when every aircraft flies FMT* behind ``filt`` and do not when every aircraft flies the
    safe-bin rule behind it (each of the scenarios ``state`` draws, flown twice).

    A teacher, not a policy: it knows how each scenario ends (``sigma = 0`` replays exactly).
    :class:`FMTTeacher` in mode ``pick`` with this as :attr:`~FMTTeacher.use_fmt` flies the
    rule except for those aircraft.
    """
    from torchrl_maf.planners import SafeBinPolicy

    rule = SafeBinPolicy(config=config)
    fmt = FMTTeacher(config=config, mode="fmt", **teacher_kwargs)
    by_rule = _reached(lambda td: filt(rule(td)), config, num_envs, state)
    by_fmt = _reached(lambda td: filt(fmt(td)), config, num_envs, state)
    return by_fmt & ~by_rule


def record_demonstrations(
    teacher: FMTTeacher,
    filt: Callable[[TensorDictBase], TensorDictBase],
    *,
    config: AirspaceConfig,
    episodes: int,
    seed: int,
    num_envs: int = 50,
    student: Callable[[TensorDictBase], TensorDictBase] | None = None,
    beta: float = 1.0,
    hindsight: bool = False,
) -> TensorDict:
    """Fly ``episodes`` scenarios of ``StormAirspaceEnv(config, seed=seed)`` (``num_envs`` at a
    time, one generator stream) and keep every active aircraft-step's observation, mask and
    teacher intent.

    The teacher labels every step (it must see them all to keep its plans). Who flies: the
    teacher behind ``filt``; with a ``student`` (a module writing ``("agents", "action")``
    from the observation and mask), each scenario is flown by the teacher with probability
    ``beta``, else by the student, both behind ``filt`` (DAgger's mixture). With
    ``hindsight`` (teacher mode ``pick``), each batch of scenarios is first flown by the rule
    and by FMT* to set the teacher's :attr:`~FMTTeacher.use_fmt` (:func:`hindsight_choice`).

    Returns:
        A flat TensorDict [M] with ``observation`` [M, obs_dim], ``action_mask``
        [M, n_bins], ``intent`` [M, 1] and ``flown_by_teacher`` [M] (bool).
    """
    from torchrl_maf.envs import StormAirspaceEnv
    from torchrl_maf.evaluation.protocol import fly

    if hindsight and teacher.mode != "pick":
        raise ValueError(f"record_demonstrations hindsight=True needs a teacher in mode 'pick', "
                         f"not {teacher.mode!r}")  # fmt: skip
    rng = np.random.default_rng([int(seed), 7])
    stream = StormAirspaceEnv(config, num_envs=num_envs, seed=int(seed))
    parts: list[TensorDict] = []
    done = 0
    while done < episodes:
        state = stream.rng_state()
        stream.reset()  # advance the stream past this batch's scenarios
        if hindsight:
            teacher.use_fmt = hindsight_choice(config, filt, num_envs=num_envs, state=state)
        env = _env_at(config, num_envs, state)
        by_teacher = torch.from_numpy(rng.random(num_envs) < beta) if student is not None else None
        kept: list[TensorDict] = []

        def policy(td: TensorDictBase, by_teacher=by_teacher, kept=kept) -> TensorDictBase:
            td = teacher(td)
            active = td.get(keys.ACTIVE).squeeze(-1)
            flags = torch.ones_like(active)
            if student is not None:
                action = td.get(keys.ACTION)
                td = student(td)
                pick = by_teacher.view(-1, 1, 1).expand_as(action)
                td.set(keys.ACTION, torch.where(pick, action, td.get(keys.ACTION)))
                flags = by_teacher.view(-1, 1).expand_as(active)
            kept.append(
                TensorDict(
                    {
                        "observation": td.get(keys.OBSERVATION)[active],
                        "action_mask": td.get(keys.ACTION_MASK)[active],
                        "intent": td.get(TEACHER_INTENT)[active],
                        "flown_by_teacher": flags[active],
                    },
                    batch_size=[int(active.sum())],
                )
            )
            return filt(td)

        fly(policy, env)
        parts.extend(kept)
        done += num_envs
    return torch.cat(parts)


def fit_intent(
    net: torch.nn.Module,
    demos: TensorDictBase,
    *,
    epochs: int = 20,
    batch_size: int = 1024,
    lr: float = 1e-3,
    seed: int = 0,
    log: Callable[[int, float], None] | None = None,
) -> list[float]:
    """Regress ``net(observation, mask) -> intent`` (MSE, Adam) on ``demos``.

    Args:
        net: the intent network (the rule-residual actor's first module's ``module``, a
            :class:`~torchrl_maf.modules.rule_residual.MaskedInput`).
        demos: what :func:`record_demonstrations` returns.
        epochs, batch_size, lr: the optimisation.
        seed: the shuffling's seed.
        log: called with (epoch, mean loss) after every epoch.

    Returns:
        The mean loss of each epoch.
    """
    gen = torch.Generator().manual_seed(int(seed))
    obs, mask, target = demos["observation"], demos["action_mask"], demos["intent"]
    opt = torch.optim.Adam(net.parameters(), lr=float(lr))
    n = obs.shape[0]
    losses = []
    for epoch in range(int(epochs)):
        perm = torch.randperm(n, generator=gen)
        total = 0.0
        for k in range(0, n, batch_size):
            idx = perm[k : k + batch_size]
            loss = (net(obs[idx], mask[idx]) - target[idx]).pow(2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * idx.numel()
        losses.append(total / n)
        if log is not None:
            log(epoch, losses[-1])
    return losses
