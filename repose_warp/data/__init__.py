"""Training and evaluation data: LineMOD constants and meshes (:mod:`.linemod`), synthetic samples
(:mod:`.synthetic`)."""

from .linemod import LINEMOD_K, LINEMOD_NAMES, LINEMOD_SYMMETRIC, default_models_dir, linemod_meshes
from .synthetic import PRESETS, PerturbationPreset, SyntheticBatch, SyntheticGenerator, perturb_with_preset

__all__ = ["LINEMOD_K", "LINEMOD_NAMES", "LINEMOD_SYMMETRIC", "default_models_dir", "linemod_meshes", "PRESETS",
           "PerturbationPreset", "SyntheticBatch", "SyntheticGenerator", "perturb_with_preset"]
