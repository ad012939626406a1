"""Hydra recipes: short, top-to-bottom wiring of torchrl_maf parts (importable as torchrl_maf_recipes)."""
