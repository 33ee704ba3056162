"""Training RePOSE on synthetic renders of real meshes (the published code has no training), in two stages.

The dense stage (``--stage features``) trains the U-Net alone: ``L = L_diff + mask_weight * L_mask``, F_inp
regressing the textures rendered at the ground-truth pose (fixed at their start: vertex colours by default) over the
visible object, and the mask head the visible mask. The end-to-end stage (``--stage refine``) unrolls the LM on
the predicted mask: ``L = L_ADD(-S) + alpha * L_diff + mask_weight * L_mask`` (:mod:`.loss`), textures
learnable. ``--stage both`` (default) runs the first, then the second. Adam, learning rate halved on a schedule. Modules: :mod:`.config` (the run's options), :mod:`.loss`,
:mod:`.optimizer` (Adam, the guarded step, its CUDA graph), :mod:`.checkpoint` (atomic, ``weights_only`` loading), :mod:`.report` (progress, evaluation, overlays, loss
curve), :mod:`.loop` (``build``, ``train``), :mod:`.cli` (``repose-warp train``).
"""

from .checkpoint import load_checkpoint, save_checkpoint
from .config import FIELD_HELP, TrainConfig
from .loop import build, load_init_weights, train
from .optimizer import OptimizerStep, apply_gradients, make_optimizer
from .loss import add_errors, add_loss_weights, compute_loss, diff_mask, feature_stage_loss, mask_loss, stage_loss
from .report import Progress, evaluate, save_overlays

__all__ = ["TrainConfig", "FIELD_HELP", "OptimizerStep", "apply_gradients", "build", "load_init_weights", "make_optimizer", "train", "compute_loss", "add_errors", "add_loss_weights",
           "diff_mask", "feature_stage_loss", "mask_loss", "stage_loss", "Progress", "evaluate", "save_overlays", "load_checkpoint", "save_checkpoint"]
