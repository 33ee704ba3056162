"""A learned depth correction after the LM: the distance along the viewing ray that the refined pose still has wrong.

Depth is the direction the LM's features pin least (BENCHMARKS.md, "Where the remaining error is": every
remaining `lm` failure of the shipped models is a depth error), yet a small CNN trained for it reads part of the
needed correction from what the model already computes at its refined pose ("A depth probe"). The head is that
CNN as a part of the model:

* inputs, ``C = 2 d + 5`` channels at the crop's size (:func:`depth_head_inputs`): F_inp, the textures rendered
  at the refined pose, the mask head's probability, the render's silhouette and the RGB crop, each channel
  standardised by the head's buffers ``mean`` / ``std`` (C,), fitted on its training inputs;
* output: ``p``, the relative depth correction in percent, ``100 log(z_true / z_refined)``;
* ``views``: the prediction is that of the inputs as they are (1), or the mean over the 8 flips and quarter
  turns of all channels together (:func:`dihedral_views`; the 4 that keep the shape of a crop that is not
  square), the augmentation it was trained with; the model's
  ``depth_head_views``, chosen on validation samples with the gain;
* the pose moves along its ray by ``gain * p`` (:func:`move_along_ray`): its translation is scaled by
  ``exp(gain * p / 100)``, so the object's image position is kept and only its distance changes. ``gain`` (a
  buffer) is chosen on validation samples when the head is trained (:mod:`repose_warp.training.depth`); 0
  switches the head off;
* only where its inputs look like those it was trained on: the :func:`agreement` of the mask head's
  probability and the render's silhouette (their soft IoU) must be at least ``min_agreement`` (a buffer, set
  from the validation samples when the head is trained; 0: everywhere). A pose far from the truth, or an object
  mostly hidden, renders a silhouette that the predicted mask does not match, and there the head's prediction
  lowered the accuracy (BENCHMARKS.md, "The depth head abstains where mask and render disagree").

The head is trained on its own, with the rest of the model fixed (``repose-warp train-depth``).
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["DepthHead", "depth_head_inputs", "depth_target", "move_along_ray", "input_channels",
           "agreement", "dihedral_views", "VIEWS"]

VIEWS = (1, 8)  # predictions averaged over: the inputs as they are, or all 8 flips and quarter turns


def input_channels(feature_channels: int) -> int:
    """``C``, the head's input width for features of width ``d``: ``2 d + 5``."""
    return 2 * int(feature_channels) + 5


def depth_target(refined: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """(B,) float32 ``100 log(z_true / z_refined)`` of (B,4,4) poses (object to camera): the relative depth
    correction in percent that moves ``refined`` to the true depth."""
    return (100 * torch.log(truth[:, 2, 3].double() / refined[:, 2, 3].double())).float()


def move_along_ray(poses: torch.Tensor, percent: torch.Tensor) -> torch.Tensor:
    """(B,4,4) ``poses`` with each translation scaled by ``exp(percent / 100)`` (``percent`` (B,)): the object's
    distance changed by that relative amount along the ray through its origin, its rotation and image position
    kept. Differentiable in both."""
    out = poses.clone()
    out[:, :3, 3] = poses[:, :3, 3] * torch.exp(percent.to(poses.dtype) / 100)[:, None]
    return out


def depth_head_inputs(feature_map: torch.Tensor, rendered: torch.Tensor, mask_logits: torch.Tensor,
                      silhouette: torch.Tensor, images: torch.Tensor) -> torch.Tensor:
    """(B, 2d+5, H, W) float32 head inputs from F_inp ``feature_map`` (B,H,W,d), the textures ``rendered`` at the
    refined pose (B,H,W,d), ``mask_logits`` (B,H,W), the render's ``silhouette`` (B,H,W) bool and the RGB crops
    ``images`` (B,3,H,W) in [0, 1]; unstandardised, detached."""
    B, H, W, d = feature_map.shape
    if rendered.shape != (B, H, W, d):
        raise ValueError(f"rendered: expected {(B, H, W, d)}, got {tuple(rendered.shape)}")
    if mask_logits.shape != (B, H, W) or silhouette.shape != (B, H, W):
        raise ValueError(f"mask_logits, silhouette: expected {(B, H, W)}, got {tuple(mask_logits.shape)}, "
                         f"{tuple(silhouette.shape)}")
    if images.shape != (B, 3, H, W):
        raise ValueError(f"images: expected {(B, 3, H, W)}, got {tuple(images.shape)}")
    return torch.cat([feature_map.permute(0, 3, 1, 2).float(), rendered.permute(0, 3, 1, 2).float(),
                      torch.sigmoid(mask_logits.float())[:, None], silhouette[:, None].float(),
                      images.float()], 1).detach()


def agreement(x: torch.Tensor) -> torch.Tensor:
    """(B,) float32 soft IoU, in [0, 1], of the mask head's probability and the render's silhouette in the head's
    unstandardised inputs ``x`` (B, 2d+5, H, W) (:func:`depth_head_inputs`, channels 2d and 2d+1):
    ``sum(p s) / sum(p + s - p s)``; 0 where both are empty."""
    if x.ndim != 4 or x.shape[1] < 5 or (x.shape[1] - 5) % 2:
        raise ValueError(f"agreement: expected (B, 2d+5, H, W) depth head inputs, got {tuple(x.shape)}")
    c = x.shape[1] - 5
    p, s = x[:, c].float(), x[:, c + 1].float()
    both = (p * s).sum((1, 2))
    return both / (p.sum((1, 2)) + s.sum((1, 2)) - both).clamp_min(1e-6)


def dihedral_views(x: torch.Tensor) -> torch.Tensor:
    """The symmetries of the image grid applied to all channels of ``x`` (B, C, H, W) together, stacked along the
    batch (view ``v`` of sample ``b`` is row ``v B + b``): for square inputs the 8 of a square (``x``, then 1, 2 and 3
    quarter turns, then the same four of ``x`` flipped left to right), otherwise the 4 that keep the shape (``x``,
    a half turn, the left-right and the up-down flip). They keep the object's image size, the scale the depth head
    reads."""
    if x.ndim != 4:
        raise ValueError(f"dihedral views: expected (B, C, H, W) inputs, got {tuple(x.shape)}")
    if x.shape[2] != x.shape[3]:
        return torch.cat([x, torch.rot90(x, 2, (2, 3)), x.flip(3), x.flip(2)])
    flipped = x.flip(3)
    return torch.cat([torch.rot90(x, k, (2, 3)) for k in range(4)] + [torch.rot90(flipped, k, (2, 3))
                                                                      for k in range(4)])


def _block(i: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(i, o, 3, 2, 1), nn.BatchNorm2d(o), nn.ReLU(),
                         nn.Conv2d(o, o, 3, 1, 1), nn.BatchNorm2d(o), nn.ReLU())


class DepthHead(nn.Module):
    """Four stride-2 convolution blocks (32, 64, 96, 128 channels), global average pooling and one linear output:
    (B, C, H, W) unstandardised inputs (:func:`depth_head_inputs`) -> (B,) predicted depth correction, percent.

    Buffers: ``mean`` / ``std`` (C,) the input standardisation (0 / 1 until fitted), ``gain`` () how far
    :meth:`RePOSE.forward <repose_warp.models.RePOSE.forward>` follows the prediction (0: not at all),
    ``min_agreement`` () the least :func:`agreement` of the inputs for which the prediction is followed (0: all
    inputs; a state dict saved before this buffer existed loads with 0, which is how such a head acted)."""

    def __init__(self, channels: int):
        super().__init__()
        self.channels = int(channels)
        self.net = nn.Sequential(_block(channels, 32), _block(32, 64), _block(64, 96), _block(96, 128),
                                 nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(128, 1))
        self.register_buffer("mean", torch.zeros(channels))
        self.register_buffer("std", torch.ones(channels))
        self.register_buffer("gain", torch.tensor(0.0))
        self.register_buffer("min_agreement", torch.tensor(0.0))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        key = prefix + "min_agreement"
        if key not in state_dict and prefix + "gain" in state_dict:  # saved before the buffer existed
            state_dict[key] = torch.zeros((), dtype=state_dict[prefix + "gain"].dtype)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def acts(self, x: torch.Tensor) -> torch.Tensor:
        """(B,) bool: whether the prediction is followed for the unstandardised inputs ``x`` (B, C, H, W), whose
        :func:`agreement` must be at least ``min_agreement``."""
        return agreement(x) >= self.min_agreement

    def standardise(self, x: torch.Tensor) -> torch.Tensor:
        return (x.float() - self.mean[:, None, None]) / self.std[:, None, None]

    def forward(self, x: torch.Tensor, standardised: bool = False, views: int = 1) -> torch.Tensor:
        """(B,) predictions (percent) for inputs ``x`` (B, C, H, W), unstandardised unless ``standardised``;
        ``views`` 1: of ``x`` as it is, 8: the mean over its :func:`dihedral_views` (one pass of 8 B rows; 4 B
        where H != W)."""
        if x.ndim != 4 or x.shape[1] != self.channels:
            raise ValueError(f"depth head: expected (B, {self.channels}, H, W) inputs, got {tuple(x.shape)}")
        if views not in VIEWS:
            raise ValueError(f"depth head: views must be one of {VIEWS}, got {views!r}")
        x = x.float() if standardised else self.standardise(x)
        if views == 1:
            return self.net(x).squeeze(1)
        return self.net(dihedral_views(x)).squeeze(1).view(-1, x.shape[0]).mean(0)
