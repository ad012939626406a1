"""Where the learner lives: the ``device=`` option of training and evaluation.

The simulator is numpy on the CPU. With ``device=cuda`` the env's outputs are moved to the
device once per step (:class:`~torchrl_maf.envs.StormAirspaceEnv`'s ``device``), and the
networks, the filter, the replay buffer's storage and the update live there; actions come
back to the CPU inside the env's step. :func:`resolve_device` reads the option and
:func:`check_on_device` is the check that nothing was left behind on another device.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any

import torch
from tensordict import TensorDictBase

__all__ = [
    "DEVICE_CHOICES",
    "DeviceError",
    "buffer_data",
    "check_on_device",
    "off_device",
    "resolve_device",
]

#: what ``device=`` accepts
DEVICE_CHOICES = "cpu, cuda, cuda:N or auto (cuda when one is visible, else cpu)"
_CUDA = re.compile(r"cuda(:\d+)?")


class DeviceError(RuntimeError):
    """A tensor of the run is not on the run's device (one line: which, and where it is)."""


def resolve_device(spec: Any, *, key: str = "device") -> torch.device:
    """The torch device of a ``device=`` value; a one-line ValueError naming ``key``, the
    value and what is allowed for anything else (a CUDA device this machine does not have
    included).

    Example:
        >>> resolve_device("cpu")
        device(type='cpu')
        >>> resolve_device("auto") == resolve_device("cuda" if torch.cuda.is_available() else "cpu")
        True
    """
    if isinstance(spec, torch.device):
        spec = str(spec)
    if not isinstance(spec, str) or not (spec in ("cpu", "auto") or _CUDA.fullmatch(spec)):
        raise ValueError(f"{key}={spec!r} is invalid: expected {DEVICE_CHOICES}")
    if spec == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if spec == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ValueError(
            f"{key}={spec!r} is invalid: this machine has no CUDA device visible to torch "
            f"{torch.__version__} (use {key}=cpu or {key}=auto)"
        )
    index = int(spec.split(":")[1]) if ":" in spec else 0
    count = torch.cuda.device_count()
    if index >= count:
        raise ValueError(
            f"{key}={spec!r} is invalid: this machine has {count} CUDA device(s), "
            f"cuda:0 to cuda:{count - 1}"
        )
    return torch.device("cuda", index)


def _tensors(name: str, obj: Any) -> Iterator[tuple[str, torch.Tensor]]:
    if isinstance(obj, torch.nn.Module):
        for k, t in obj.state_dict(keep_vars=True).items():
            if isinstance(t, torch.Tensor):
                yield f"{name}.{k}", t
    elif isinstance(obj, TensorDictBase):
        for k, t in obj.items(True, True):
            yield f"{name}[{k!r}]", t
    elif isinstance(obj, torch.Tensor):
        yield name, obj


def off_device(parts: dict[str, Any], device: torch.device | str) -> list[str]:
    """The names of the tensors in ``parts`` (modules' parameters and buffers, TensorDicts,
    tensors; a name maps to one of them) that are not on ``device``, with their device."""
    want = torch.device(device)
    out = []
    for name, obj in parts.items():
        for where, t in _tensors(name, obj):
            d = t.device
            if d.type != want.type or (want.index is not None and d.index != want.index):
                out.append(f"{where} on {d}")
    return out


def check_on_device(parts: dict[str, Any], device: torch.device | str, *, what: str) -> None:
    """Raise a one-line :class:`DeviceError` naming the first tensors of ``parts`` that are not on
    ``device`` (``what``: the run, for the message).

    Example:
        >>> check_on_device({"net": torch.nn.Linear(2, 1)}, "cpu", what="a run")
        >>> check_on_device({"net": torch.nn.Linear(2, 1).to("meta")}, "cpu", what="a run")
        Traceback (most recent call last):
        ...
        torchrl_maf.policies.device.DeviceError: a run with device=cpu left 2 tensor(s) elsewhere: net.weight on meta, net.bias on meta
    """
    bad = off_device(parts, device)
    if bad:
        shown = ", ".join(bad[:3]) + (f", ... ({len(bad) - 3} more)" if len(bad) > 3 else "")
        raise DeviceError(
            f"{what} with device={torch.device(device)} left {len(bad)} tensor(s) elsewhere: {shown}"
        )


def buffer_data(buffer: Any) -> TensorDictBase | None:
    """The replay buffer's storage TensorDict once it holds data (None before)."""
    data = getattr(getattr(buffer, "_storage", None), "_storage", None)
    return data if isinstance(data, TensorDictBase) else None
