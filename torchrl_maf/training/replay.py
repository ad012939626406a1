"""Replay batches for one round of updates, sampled a chunk at a time."""

from __future__ import annotations

import warnings
from collections.abc import Iterator

from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer

__all__ = ["sample_batches"]


def sample_batches(
    buffer: ReplayBuffer, n: int, batch_size: int, *, chunk: int = 16
) -> Iterator[TensorDictBase]:
    """``n`` replay batches of ``batch_size``, drawn ``chunk`` batches per buffer call.

    One ``buffer.sample(chunk * batch_size)`` gathers the rows of ``chunk`` updates at once
    (the per-call cost of a TensorDict storage gather is most of a 128-row sample), then
    splits them. With TorchRL's uniform sampler the indices are the same as those of ``n``
    separate ``buffer.sample(batch_size)`` calls: ``torch.randint`` draws one stream either
    way. The buffer must not change while the batches are used (the recipe extends it only
    between rounds of updates).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> buf = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=4)
        >>> _ = buf.extend(TensorDict({"x": torch.arange(100)}, [100]))
        >>> [b.batch_size for b in sample_batches(buf, 3, 4, chunk=2)]
        [torch.Size([4]), torch.Size([4]), torch.Size([4])]
    """
    if n < 0 or batch_size < 1 or chunk < 1:
        raise ValueError(f"n={n}, batch_size={batch_size}, chunk={chunk}: expected n >= 0, >= 1")
    done = 0
    while done < n:
        k = min(chunk, n - done)
        with warnings.catch_warnings():  # a larger sample than the buffer's batch is the point
            warnings.filterwarnings("ignore", message="Got conflicting batch_sizes")
            rows = buffer.sample(k * batch_size)
        yield from rows.split(batch_size)
        done += k
