"""The learner's reward, made from the env's by a collector ``postproc``.

The env pays the paper's Eq. 12 reward, and the logs report it unchanged. What the critics
learn from is a copy, ``LEARNING_REWARD``, that the collector writes into every batch:
the loss reads it through ``loss.set_keys(reward=LEARNING_REWARD)``.
"""

from __future__ import annotations

import math
import numbers

from storm_airspace import Outcome
from tensordict import TensorDictBase

from torchrl_maf.keys import AGENT_DONE, LEARNING_REWARD, OUTCOME, REWARD

__all__ = ["LEARNING_REWARD", "LeavePenalty"]


class LeavePenalty:
    """Collector ``postproc``: the learning reward is the env's minus ``penalty`` in the step
    in which an aircraft left the airspace.

    The Eq. 12 reward has no term for leaving the box, so ending the flight there stops the
    per-step costs: a learner discovers that flying out early beats a long detour. The
    penalty (the recipe's ``leave_penalty``, default the LOS weight 10) closes that exit.

    Args:
        penalty: subtracted once per aircraft that leaves (>= 0; 0 copies the reward).
        out_key: where the learning reward is written, under ``"next"``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> nxt = TensorDict({("agents", "reward"): torch.zeros(1, 2, 1),
        ...                   ("agents", "outcome"): torch.tensor([[[4], [0]]])}, [1])
        >>> td = TensorDict({("agents", "done"): torch.zeros(1, 2, 1, dtype=torch.bool),
        ...                  "next": nxt}, [1])
        >>> LeavePenalty(penalty=10.0)(td)["next", "agents", "learning_reward"].flatten()
        tensor([-10.,   0.])
    """

    def __init__(self, *, penalty: float, out_key=LEARNING_REWARD) -> None:
        ok = isinstance(penalty, numbers.Real) and not isinstance(penalty, bool)
        if not (ok and math.isfinite(penalty) and penalty >= 0):  # the recipes' check too
            raise ValueError(f"leave_penalty={penalty!r} is invalid: expected a number >= 0")
        self.penalty = float(penalty)
        self.out_key = out_key

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        nxt = batch.get("next")
        reward = nxt.get(REWARD)
        if self.penalty:
            left = (nxt.get(OUTCOME) == Outcome.LEFT_AIRSPACE) & ~batch.get(AGENT_DONE)
            reward = reward - self.penalty * left.to(reward.dtype)
        else:
            reward = reward.clone()
        nxt.set(self.out_key, reward)
        return batch
