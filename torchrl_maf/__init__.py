"""torchrl-maf: safe multi-agent RL with the MAF-Net action filter, built on TorchRL.

The package root is the bottom of the package's layers (docs/architecture.md, "Layers"): every
subpackage imports it first, so it imports nothing of ours at module level. The two functions
below are the one sanctioned exception, a documented front door to the shipped policies that
imports ``torchrl_maf.training`` when called (tests/test_layering.py lists it by name).
"""

from torchrl_maf._version import __version__

__all__ = ["__version__", "list_pretrained", "load_pretrained_policy"]


def load_pretrained_policy(name: str, **kwargs):
    """A shipped trained policy (actor plus its filter); see
    :func:`torchrl_maf.policies.load_pretrained_policy`. Imported lazily: ``import torchrl_maf``
    stays light."""
    from torchrl_maf.policies import load_pretrained_policy as _load

    return _load(name, **kwargs)


def list_pretrained() -> list[str]:
    """Names of the shipped policies; see :func:`torchrl_maf.policies.list_pretrained`."""
    from torchrl_maf.policies import list_pretrained as _list

    return _list()
