"""Training and evaluation data."""

from .synthetic import PRESETS, PerturbationPreset, SyntheticBatch, SyntheticGenerator, perturb_with_preset

__all__ = ["PRESETS", "PerturbationPreset", "SyntheticBatch", "SyntheticGenerator", "perturb_with_preset"]
