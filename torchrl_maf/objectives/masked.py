"""Loss terms over the active aircraft: the masked means every multi-agent loss here shares.

Multi-agent data holds every aircraft of every scenario, also those waiting to enter or
already finished; a loss term is a mean over the (transition, aircraft) pairs whose aircraft
is active in the transition's first state, optionally weighted per pair. A new loss (e.g. a
constrained variant of another TorchRL loss) reads its mask with :func:`loss_mask` and
averages with :func:`masked_mean`, so it masks exactly as
:class:`~torchrl_maf.objectives.DDPGLagrangianLoss` does.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> td = TensorDict({"active": torch.tensor([[True], [False]])}, [2])
    >>> masked_mean(torch.tensor([[2.0], [100.0]]), loss_mask(td, active_key="active"))
    tensor(2.)
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["loss_mask", "masked_mean"]


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The mean of ``x`` over the entries ``mask`` selects (bool) or weighs (float).

    An all-inactive batch gives 0 rather than NaN (a bool mask's count is clamped at 1, a
    float mask's weight sum at 1e-8), so one empty batch cannot poison the optimisers.

    Example:
        >>> masked_mean(torch.tensor([1.0, 3.0]), torch.tensor([0.5, 1.5]))
        tensor(2.5000)
    """
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp(min=1e-8 if mask.is_floating_point() else 1.0)


def loss_mask(
    tensordict: TensorDictBase, *, active_key: NestedKey, weight_key: NestedKey | None = None
) -> torch.Tensor:
    """The loss mask: the active flags, times the per-aircraft weight where the batch has one.

    Args:
        tensordict: the sampled batch.
        active_key: the per-aircraft active flag of the transition's first state.
        weight_key: an optional per-aircraft weight (absent from the batch: the plain mask).
    """
    mask = tensordict.get(active_key)
    w = None if weight_key is None else tensordict.get(weight_key, None)
    return mask if w is None else mask.to(w.dtype) * w
