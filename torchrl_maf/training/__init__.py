"""Training infrastructure: checkpoints, logging, the training loop pieces the recipes wire."""
