"""Training RePOSE end to end on synthetic renders of real meshes (the published code has no training).

``L = L_ADD(-S) + alpha * L_diff`` (:mod:`.loss`), with ``L_diff`` the squared difference of ``F_inp`` and the
texture rendered at the ground-truth pose over the visible object, divided by its area; Adam, learning rate
halved on a schedule; the LM iterations unrolled. Modules: :mod:`.config` (the run's options), :mod:`.loss`,
:mod:`.checkpoint` (atomic, ``weights_only`` loading), :mod:`.report` (progress, evaluation, overlays, loss
curve), :mod:`.loop` (``build``, ``train``), :mod:`.cli` (``repose-warp train``).
"""

from .checkpoint import load_checkpoint, save_checkpoint
from .config import FIELD_HELP, TrainConfig
from .loop import build, train
from .loss import add_errors, add_loss_weights, compute_loss, diff_mask
from .report import Progress, evaluate, save_overlays

__all__ = ["TrainConfig", "FIELD_HELP", "build", "train", "compute_loss", "add_errors", "add_loss_weights",
           "diff_mask", "Progress", "evaluate", "save_overlays", "load_checkpoint", "save_checkpoint"]
