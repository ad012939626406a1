"""Policy files: a trained actor and its filter, exported and loaded safely (weights only).

The one home of the policy file format: training writes it (:func:`export_policy`),
evaluation and the CLI read it (:func:`load_policy`, ``policy:NAME`` / ``policy:PATH``), and
the shipped policies live in ``torchrl_maf/assets/policies`` (:func:`list_pretrained`).
"""

from .device import buffer_data, check_on_device, resolve_device
from .files import (
    POLICY_DIR,
    export_policy,
    list_pretrained,
    load_policy,
    load_pretrained_policy,
    with_filter,
)

__all__ = [
    "buffer_data",
    "check_on_device",
    "resolve_device",
    "export_policy",
    "load_policy",
    "load_pretrained_policy",
    "list_pretrained",
    "with_filter",
    "POLICY_DIR",
]
