"""torchrl-maf: safe multi-agent RL with the MAF-Net action filter, built on TorchRL."""

__version__ = "0.1.0"
