"""torchrl-maf: safe multi-agent RL with the MAF-Net action filter, built on TorchRL."""

__version__ = "0.1.0"


def load_pretrained_policy(name: str, **kwargs):
    """A shipped trained policy (actor plus its filter); see
    :func:`torchrl_maf.training.load_pretrained_policy`. Imported lazily: ``import torchrl_maf``
    stays light."""
    from torchrl_maf.training.pretrained import load_pretrained_policy as _load

    return _load(name, **kwargs)


def list_pretrained() -> list[str]:
    """Names of the shipped policies; see :func:`torchrl_maf.training.list_pretrained`."""
    from torchrl_maf.training.pretrained import list_pretrained as _list

    return _list()
