"""NStepReturns: per-aircraft n-step targets for the critics, from a collected batch.

TorchRL's :class:`~torchrl.data.postprocs.MultiStep` sums rewards up to the scenario's
``done``; here rewards and costs are per aircraft (``[*B, T, N, 1]`` under ``"agents"``) while
the reset signal is the scenario's (``[*B, T, 1]``), so MultiStep's shape rules do not fit.
This transform keeps MultiStep's contract and key name:

* the window of step ``t`` is the ``k <= n_steps`` steps ``t .. t + k - 1``, cut at the
  scenario's ``done`` (a reset follows it inside the batch) and at the batch's end;
* each listed reward becomes ``sum_j gamma^j r(t + j)`` over the window;
* everything under ``"next"`` is that of step ``t + k - 1`` (the observation to bootstrap from);
* ``("agents", "steps_to_next_obs")`` holds ``k``: TorchRL's TD estimators discount the
  bootstrap by ``gamma ** k`` when the key is set (``set_keys(steps_to_next_obs=...)``).

Per aircraft nothing else is needed: an aircraft that finishes inside the window earns nothing
afterwards (the simulator pays only aircraft that flew) and its ``terminated`` flag stays True,
so its target does not bootstrap; a time-capped aircraft ends with its scenario's ``done``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_maf import keys

__all__ = ["NStepReturns", "STEPS_TO_NEXT_OBS"]

#: [*B, N, 1] window length k of each transition (TorchRL's key name, per aircraft)
STEPS_TO_NEXT_OBS = keys.agents("steps_to_next_obs")


class NStepReturns:
    """Rewrite a collected ``[*B, T]`` batch into per-aircraft n-step transitions.

    Args:
        n_steps: the window (1 returns the batch unchanged but for ``steps_to_next_obs``).
        gamma: the discount inside the window (the critics' gamma).
        reward_keys: per-aircraft rewards summed over the window, read under ``"next"``
            (e.g. the learning reward and the cost).
        done_key: the scenario-level done flag under ``"next"`` that ends a window.
        steps_key: where the window length is written (at the root of each transition).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> T = 4
        >>> nxt = TensorDict({("agents", "reward"): torch.ones(1, T, 2, 1),
        ...     "done": torch.tensor([[[False], [True], [False], [False]]]),
        ...     "t": torch.arange(1, T + 1).view(1, T)}, [1, T])
        >>> td = TensorDict({"next": nxt}, [1, T])
        >>> out = NStepReturns(n_steps=3, gamma=0.5, reward_keys=[("agents", "reward")])(td)
        >>> out["next", "agents", "reward"][0, :, 0, 0]
        tensor([1.5000, 1.0000, 1.5000, 1.0000])
        >>> out["next", "t"][0]  # steps 0-1 end at the done of step 1; 2-3 at the batch end
        tensor([2, 2, 4, 4])
    """

    def __init__(
        self,
        *,
        n_steps: int,
        gamma: float,
        reward_keys: Sequence[NestedKey],
        done_key: NestedKey = keys.DONE,
        steps_key: NestedKey = STEPS_TO_NEXT_OBS,
    ) -> None:
        if isinstance(n_steps, bool) or not isinstance(n_steps, int) or n_steps < 1:
            raise ValueError(f"n_steps={n_steps!r} is invalid: expected an integer >= 1")
        if not 0.0 <= float(gamma) <= 1.0:
            raise ValueError(f"gamma={gamma!r} is invalid: expected 0 <= gamma <= 1")
        self.n_steps, self.gamma = n_steps, float(gamma)
        self.reward_keys = list(reward_keys)
        self.done_key, self.steps_key = done_key, steps_key

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        """The n-step batch (a new TensorDict; ``batch`` itself is not changed)."""
        if batch.ndim < 1:
            raise ValueError("NStepReturns needs a batch with a time dimension [*B, T]")
        *lead, T = batch.batch_size
        nxt = batch.get("next")
        done = nxt.get(self.done_key).reshape(*lead, T)
        t = torch.arange(T, device=done.device).expand(*lead, T)
        # first done at or after t (the batch's last step when none): a reverse running min
        # of the done steps' indices
        stop = torch.where(done, t, torch.full_like(t, T - 1))
        stop = stop.flip(-1).cummin(-1).values.flip(-1)
        last = torch.minimum(stop, t + (self.n_steps - 1))  # [*B, T]
        k = last - t + 1
        out = batch.clone(False)
        # "next" of the window's last step, gathered along time for every leading index
        flat_last = (last + T * torch.arange(k[..., 0].numel()).view(*lead, 1)).reshape(-1)
        new_next = nxt.reshape(-1)[flat_last].reshape(*lead, T)
        for key in self.reward_keys:
            r = nxt.get(key)  # [*B, T, N, 1]
            acc = torch.zeros_like(r)
            for j in range(self.n_steps):
                idx = (t + j).clamp(max=T - 1)
                inside = (j < k).view(*lead, T, *([1] * (r.ndim - len(lead) - 1)))
                shifted = torch.gather(
                    r, len(lead), idx.view(*idx.shape, *([1] * (r.ndim - len(lead) - 1)))
                    .expand_as(r)
                )  # fmt: skip
                acc = acc + (self.gamma**j) * shifted * inside.to(r.dtype)
            new_next.set(key, acc)
        out.set("next", new_next)
        reward = nxt.get(self.reward_keys[0]) if self.reward_keys else None
        shape = reward.shape if reward is not None else (*lead, T, 1)
        steps = k.view(*lead, T, *([1] * (len(shape) - len(lead) - 1))).expand(shape)
        out.set(self.steps_key, steps.to(torch.float32).clone())
        return out
