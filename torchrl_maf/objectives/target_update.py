"""A soft target update that lerps all target tensors in one foreach call."""

from __future__ import annotations

import torch
from torchrl.objectives import SoftUpdate

__all__ = ["ForeachSoftUpdate"]


class ForeachSoftUpdate(SoftUpdate):
    """TorchRL's :class:`~torchrl.objectives.SoftUpdate`, with one ``_foreach_lerp_`` per step.

    SoftUpdate walks its source and target TensorDicts on every step (one lerp per network
    plus the TensorDict bookkeeping), about 3 ms an update here, longer than the lerp itself.
    This one caches the flat lists of the same target and source tensors and lerps them in a
    single call: the same update, ``target <- target + tau (source - target)``, bit for bit.
    The lists follow SoftUpdate's own TensorDicts, rebuilt when those are.

    Args:
        loss_module: the loss whose ``target_*_params`` follow its online parameters.
        tau: the Polyak step (``1 - eps``).

    Example:
        >>> from torchrl_maf.modules import make_actor, make_critic
        >>> from torchrl_maf.objectives import DDPGLagrangianLoss
        >>> loss = DDPGLagrangianLoss(make_actor(obs_dim=4, n_agents=2, num_cells=8),
        ...     make_critic(obs_dim=4, n_agents=2, state_dim=3, num_cells=8))
        >>> updater = ForeachSoftUpdate(loss, tau=0.01)
        >>> updater.step()
    """

    def __init__(self, loss_module, *, tau: float) -> None:
        super().__init__(loss_module, tau=tau)

    def _flat(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        sources, targets = self._sources, self._targets
        cached = self.__dict__.get("_flat_lists")
        if cached is None or cached[0] is not sources or cached[1] is not targets:
            src, tgt = [], []
            for key, source in sources.items(True, True):
                key = (key,) if isinstance(key, str) else key
                target = targets.get(("target_" + key[0], *key[1:]))
                if target.requires_grad:
                    raise RuntimeError("the target parameter is part of a graph.")
                src.append(source.data)
                tgt.append(target.data)
            cached = self.__dict__["_flat_lists"] = (sources, targets, src, tgt)
        return cached[2], cached[3]

    def step(self) -> None:
        if not self.initialized:
            raise RuntimeError(
                f"{type(self).__name__} must be initialized (init_()) before calling step()"
            )
        src, tgt = self._flat()
        torch._foreach_lerp_(tgt, src, 1 - self.eps)
