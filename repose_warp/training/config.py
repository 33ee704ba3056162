"""``TrainConfig``: everything a training run depends on (saved with every checkpoint), its checks and its
``--help`` texts."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from ..lm import REGIONS, region_help

DIFF_REGIONS = ("object", "crop")  # pixels of L_diff, see loss.diff_mask
ADD_LOSSES = ("final", "ramp")  # which iterates L_ADD(-S) scores, see loss.add_loss_weights
STAGES = ("features", "refine", "both")  # see TrainConfig.stage_at
MIN_CROP = 32  # the U-Net's output stride is 8; smaller crops hold no object


@dataclass
class TrainConfig:
    """Everything a run depends on (saved with every checkpoint)."""

    objects: list = field(default_factory=lambda: ["ape"])
    data: str = ""  # BOP/LineMOD models folder; default: $REPOSE_WARP_DATA/linemod/models or ../shared/data/...
    background: str = ""  # a real frame for background crops (YCB-Video 000001); optional
    preset: str = "lm"
    stage: str = "both"
    feature_steps: int = 1000  # with stage "both": the first this many steps are the dense stage
    steps: int = 2000
    batch_size: int = 4
    lr: float = 1e-3
    lr_halve_every: int = 500
    alpha: float = 0.1
    mask_weight: float = 1.0
    fixed_point_weight: float = 0.0  # weight of the drift of a refinement started at the ground truth
    loss_points: int = 2048  # model points per object in L_ADD(-S) (every k-th vertex); 0: every vertex
    iterations: int = 5
    crop: int = 256
    image_scale: float = 1.0  # scale of the LineMOD camera (0.5: objects half as large, for CPU runs)
    width: int = 64
    channels: int = 3
    texture_init: str = "colors"  # what the textures start as: "colors" (vertex colours) or "coordinates"
    encoder_weights: str = ""  # a torchvision-format ResNet-18 state dict to start the encoder from
    init_weights: str = ""  # a whole model (shipped name or checkpoint) to start every weight from
    amp: bool = True  # bf16 autocast + channels-last for the U-Net on CUDA
    unet_graph: bool = False  # the U-Net's forward and backward as CUDA graphs (RePOSE.unet_train_graph)
    lm_graph: bool = False  # the differentiable LM and its backward as CUDA graphs (Refiner graph_tape)
    optimizer_graph: bool = False  # the clipped, guarded Adam step as one CUDA graph (training/optimizer.py)
    balanced_batches: bool = False  # every training batch holds the objects in one fixed order (one refiner layout)
    prefetch: bool = True  # on CUDA, the next batch made by a worker thread during the step (training/prefetch.py)
    prefetch_process: bool = False  # with prefetch: a spawned worker process instead of the thread (also on the CPU)
    region: str = "auto"  # pixel rule of the LM normal equations (see repose_warp.REGIONS)
    diff_region: str = "object"  # pixels of L_diff: "object" (visible object, published) or "crop" (+ background)
    add_loss: str = "final"  # L_ADD(-S) of the final pose (published) or "ramp": of every iterate, weighted k
    seed: int = 0
    eval_seed: int = 1000
    eval_samples: int = 100
    calibration_samples: int = 256  # per object, for the step gains fitted when a training call ends; 0: none
    checkpoint_every: int = 250
    max_minutes: float = 0.0  # stop (and checkpoint) after this much training time; 0 = no limit
    device: str = "cuda" if torch.cuda.is_available() else "cpu"
    out: str = "runs/repose"

    def prefetch_mode(self) -> str:
        """How the training batches are made (:func:`~repose_warp.training.prefetch.make_prefetcher`'s ``mode``):
        "process" (``prefetch`` and ``prefetch_process``), "thread" (``prefetch``) or "none" (in line)."""
        if not self.prefetch:
            return "none"
        return "process" if self.prefetch_process else "thread"

    def stage_at(self, step: int) -> str:
        """The stage of step ``step`` (0-based): "features" (the dense stage: the U-Net regresses the textures
        rendered at the ground truth and the mask; textures fixed) or "refine" (end to end through the LM)."""
        if self.stage == "both":
            return "features" if step < self.feature_steps else "refine"
        return self.stage

    def validate(self) -> "TrainConfig":
        """Raise ValueError naming the field of the first bad value; returns self."""
        from ..data.synthetic import PRESETS
        from .loss import add_loss_weights

        if self.preset not in PRESETS:
            raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {self.preset!r}")
        for name in ("steps", "batch_size", "iterations", "crop", "width", "channels", "lr_halve_every",
                     "checkpoint_every"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: must be an integer >= 1, got {value!r}")
        if self.crop % 8 or self.crop < MIN_CROP:
            raise ValueError(f"crop: must be a multiple of 8 and at least {MIN_CROP} pixels, got {self.crop}")
        for name, low in (("lr", 0.0), ("image_scale", 0.0)):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and low < value < math.inf):
                raise ValueError(f"{name}: must be a positive finite number, got {value!r}")
        if self.stage not in STAGES:
            raise ValueError(f"stage: expected one of {STAGES}, got {self.stage!r}")
        if isinstance(self.feature_steps, bool) or not isinstance(self.feature_steps, int) or self.feature_steps < 0:
            raise ValueError(f"feature_steps: must be an integer >= 0, got {self.feature_steps!r}")
        if not isinstance(self.amp, bool):
            raise ValueError(f"amp: must be True or False, got {self.amp!r}")
        if isinstance(self.calibration_samples, bool) or not isinstance(self.calibration_samples, int) \
                or self.calibration_samples < 0:
            raise ValueError(f"calibration_samples: must be an integer >= 0, got {self.calibration_samples!r}")
        if isinstance(self.loss_points, bool) or not isinstance(self.loss_points, int) or self.loss_points < 0:
            raise ValueError(f"loss_points: must be an integer >= 0, got {self.loss_points!r}")
        for name in ("alpha", "max_minutes", "mask_weight", "fixed_point_weight"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0 <= value < math.inf):
                raise ValueError(f"{name}: must be a finite number >= 0, got {value!r}")
        if not self.objects:
            raise ValueError("objects: name at least one LineMOD object")
        if self.region not in REGIONS:
            raise ValueError(f"region: expected one of {sorted(REGIONS)}, got {self.region!r}")
        from ..models.repose import TEXTURE_INITS

        if self.texture_init not in TEXTURE_INITS:
            raise ValueError(f"texture_init: expected one of {TEXTURE_INITS}, got {self.texture_init!r}")
        if self.diff_region not in DIFF_REGIONS:
            raise ValueError(f"diff_region: expected one of {DIFF_REGIONS}, got {self.diff_region!r}")
        add_loss_weights(self.add_loss, self.iterations)
        try:
            device = torch.device(self.device)
        except (RuntimeError, TypeError):
            raise ValueError(f"device: expected cpu or cuda[:N], got {self.device!r}") from None
        if device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device: {self.device} asked for, but this torch has no CUDA device (use --device cpu)")
        if device.type not in ("cpu", "cuda"):
            raise ValueError(f"device: expected cpu or cuda[:N], got {self.device!r}")
        return self


# how a resumed run treats a field that differs from its checkpoint's
ARCHITECTURE_FIELDS = ("objects", "channels", "width", "texture_init")  # shapes of the weights: must match
SCHEDULE_FIELDS = ("lr", "lr_halve_every")  # honoured: applied to the restored optimiser, and logged
RUN_FIELDS = ("steps", "max_minutes", "checkpoint_every", "eval_samples", "eval_seed", "calibration_samples", "out", "device", "data",
              "background", "stage", "feature_steps", "encoder_weights", "init_weights",
              "amp", "unet_graph", "lm_graph", "optimizer_graph", "balanced_batches", "prefetch",
              "prefetch_process")  # how long, where, which stage
# (a run resumes across stages: a dense-stage checkpoint continues with --stage refine), free to change
REFINE_FIELDS = ("region", "alpha", "add_loss", "iterations", "fixed_point_weight", "loss_points")  # read by the end-to-end
# stage alone: free to change where the checkpoint was written in the dense stage (no LM ran before it)


# --help text of every TrainConfig field (the CLI is generated from the dataclass)
FIELD_HELP = {
    "objects": "LineMOD object names to train on, e.g. ape cat (one texture network each)",
    "data": "BOP/LineMOD models folder (obj_*.ply and models_info.yml); default: $REPOSE_WARP_DATA/linemod/models "
            "or ../shared/data/linemod/models",
    "background": "a real RGB frame (PNG) whose random crops are used as backgrounds, besides procedural ones",
    "preset": "initial-pose error model: 'lm' (PVNet on LineMOD, ~86%% ADD@0.1d) or 'lmo' (Occlusion-LineMOD, "
              "~41%%, heavier occlusion)",
    "stage": "what is trained: 'features' (dense stage: the U-Net regresses the textures rendered at the ground "
             "truth over the visible object, and its mask; textures fixed), 'refine' (end to end: L_ADD(-S) + alpha "
             "L_diff + mask loss through the unrolled LM, textures learnable) or 'both' (features, then refine)",
    "feature_steps": "with --stage both: the first this many steps are the dense stage, the rest end to end",
    "steps": "optimiser steps in all (one synthetic batch each), counted over both stages",
    "batch_size": "samples per step",
    "lr": "Adam learning rate",
    "lr_halve_every": "halve the learning rate every this many steps",
    "mask_weight": "weight of the mask head's binary cross-entropy on the visible-object mask (both stages)",
    "fixed_point_weight": "end-to-end stage: weight of the mean ADD(-S) of a second refinement started at the "
                          "ground truth (its drift; zero where the true pose is a fixed point of the LM on the "
                          "learned features); 0: off",
    "loss_points": "model points per object that L_ADD(-S) scores in the refine stage: every kth vertex of the mesh, "
                   "about this many (ADD over them; ADD-S from each of them to the nearest of all vertices, since "
                   "ADD-S over all vertex pairs of an 18k vertex mesh costs more than the refinement); 0: all "
                   "vertices. Evaluation always uses all vertices",
    "alpha": "weight of L_diff (feature difference at the ground truth) in L = L_ADD(-S) + alpha * L_diff",
    "iterations": "unrolled Levenberg-Marquardt iterations per refinement",
    "crop": f"side of the square crops (pixels, a multiple of 8, >= {MIN_CROP}) around the initial pose's "
            "projected box",
    "image_scale": "scale of the LineMOD camera; 0.5 makes objects half as large (small CPU runs)",
    "width": "channel width of the U-Net decoder's first level",
    "channels": "feature channels d of F_inp and of the deep textures",
    "texture_init": "what the textures start as (and the dense stage regresses): 'coordinates' (normalised object "
                    "coordinates) or 'colors' (the meshes' vertex colours: the U-Net then predicts the object's "
                    "unshaded colour)",
    "encoder_weights": "a torchvision-format ResNet-18 state dict (.pth; ImageNet or a pose estimator's backbone) "
                       "to start the encoder from; needs --width 64; default: random weights",
    "init_weights": "start every weight (U-Net, mask head, textures, damping) from a whole model: the name of a "
                    "shipped model (python -m repose_warp.pretrained list) or a training checkpoint; its objects, width, "
                    "channels and texture initialisation must be this run's; the run starts at step 0 with a "
                    "fresh optimiser (fine tuning, e.g. the end to end stage from a shipped dense model); "
                    "ignored with --resume, whose checkpoint holds the weights",
    "amp": "run the U-Net in bf16 autocast with channels-last tensors on CUDA (the LM stays float32); "
           "--no-amp for float32",
    "unet_graph": "on CUDA, run the U-Net's forward and backward in training as two CUDA graphs captured for the "
                  "batch's image shape (fewer launches from the host; the same gradients to float rounding)",
    "lm_graph": "on CUDA, replay the end-to-end stage's unrolled LM and its backward as two CUDA graphs (captured "
                "at a refiner's second call; the same gradients, fewer launches from the host)",
    "optimizer_graph": "on CUDA (one process), replay the optimiser's part of a step (gradient clipping, skipping "
                       "a step whose gradient is not finite, fused Adam, zeroing the gradients) as one CUDA graph, "
                       "recaptured when the learning rate halves (the same update, one launch from the host instead "
                       "of dozens)",
    "balanced_batches": "every training batch holds the objects in one fixed order, cycling through them (each "
                        "its share of a batch whose size is a multiple of their number) instead of one drawn per "
                        "sample; with several objects and LM graphs (lm_graph) the refiner and its graphs are then "
                        "captured once instead of for each new mix of objects",
    "prefetch": "on CUDA, make the next training batch in a worker thread on a side stream while the step runs "
                "(the same batches; --no-prefetch makes them in line)",
    "prefetch_process": "with --prefetch, make the batches in a spawned worker process (its own interpreter, so its "
                        "Python does not hold up the step's; shared slots and CUDA IPC events) instead of a thread; "
                        "on the CPU too",
    "region": "pixels of the LM normal equations: " + region_help().replace("%", "%%"),
    "diff_region": "pixels of L_diff: 'object' (visible object, as published) or 'crop' (also the background)",
    "add_loss": "which poses L_ADD(-S) scores: 'final' (the refined pose, as published) or 'ramp' (every "
                "iterate k, weighted k)",
    "seed": "seed of the training stream (samples and initialisation)",
    "eval_seed": "seed of the held-out stream used for evaluation",
    "eval_samples": "held-out samples evaluated after training (0: skip)",
    "calibration_samples": "samples per object (preset --preset, a seed of their own) on which the step gains are "
                           "fitted when the call ends: how far the LM's step is followed per axis (0: none, the "
                           "LM's poses as they are); training itself runs with gains of 1",
    "checkpoint_every": "write last.pt every this many steps",
    "max_minutes": "stop (and checkpoint) after this much training time; 0: no limit",
    "device": "torch device: cpu or cuda[:N]",
    "out": "run folder for checkpoints, config.json, loss_curve.png, eval.json and eval_overlays.png",
}
