"""Windows of whole frames for frame-level inference, in two Warp launches (see :mod:`repose_warp.kernels.windows`).

:func:`frame_windows` gives what :meth:`repose_warp.models.RePOSE.refine_frames` refines each object against:
the window of its frame's features and mask logits around the projection of its initial pose's origin, the
window's intrinsics and the LM's target. It computes the same values as the torch functions
:func:`repose_warp.geometry.window_offsets`, :func:`~repose_warp.geometry.gather_windows`,
:func:`~repose_warp.geometry.crop_intrinsics` and ``RePOSE.lm_target`` (to float rounding of the sigmoid), but
not differentiably: it serves inference, where those fifty-odd small operators cost more host time than the
GPU time of the whole refinement.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import warp as wp

from ._warp import on_stream, warp_session, wp_device
from .kernels import windows as K_windows
from .kernels.validate import BAD_FRAME_INDEX

_MODES = {"none": 0, "soft": 1, "hard": 2}


class FrameWindows(NamedTuple):
    """The windows of :func:`frame_windows`, B objects, ``S`` x ``S`` pixels each, on the frames' device.

    ``index`` (B,) int64: each object's frame, clamped into ``[0, F)``; ``bad_index`` (B,) bool: where it was not;
    ``flags`` (B,) int32: ``BAD_FRAME_INDEX`` there, else 0 (a :class:`~repose_warp.Refiner`'s ``input_flags``);
    ``offset`` (B, 2) int64: the windows' top-left pixels ``(x0, y0)`` in their frames; ``K`` (B, 3, 3) float32:
    the windows' intrinsics; ``features`` (B, S, S, d) and ``mask_logits`` (B, S, S) float32: the windows of the
    frames' features and logits; ``target`` (B, S, S, d) float32: the LM's target; ``lm_mask`` (B, S, S) bool in
    mode ``"hard"``, else None."""

    index: torch.Tensor
    bad_index: torch.Tensor
    flags: torch.Tensor
    offset: torch.Tensor
    K: torch.Tensor
    features: torch.Tensor
    mask_logits: torch.Tensor
    target: torch.Tensor
    lm_mask: torch.Tensor | None


def frame_windows(features: torch.Tensor, mask_logits: torch.Tensor, frame_index: torch.Tensor,
                  poses: torch.Tensor, K: torch.Tensor, window: int, target_mask: torch.Tensor | None = None,
                  mask: str = "soft", level: float = 1.0) -> FrameWindows:
    """The ``window`` x ``window`` windows of B objects in F frames, and the LM's target in them.

    Args:
        features: (F, H, W, d) float32 feature maps of the frames (any strides).
        mask_logits: (F, H, W) float32 mask logits of the frames.
        frame_index: (B,) int64 frame of each object (out-of-range indices are clamped and flagged).
        poses: (B, 4, 4) float32 object-to-camera poses (metres); the window is centred on the projection of
            the object's origin.
        K: (F, 3, 3) float32 intrinsics of the frames (pixels).
        window: side of the windows in pixels, at most ``min(H, W)``.
        target_mask: optional (F, H, W) bool masks of the frames: the soft weights' 0/1 (``"soft"``) or the LM's
            target mask (``"hard"``) instead of the mask logits; unused in ``"none"``.
        mask: ``"soft"`` (target ``(features + level) * sigmoid(logits)``), ``"hard"`` (target
            ``features + level`` and a target mask ``logits > 0``) or ``"none"`` (``features + level``).
        level: the constant added to the features (``RePOSE``'s ``OBJECT_LEVEL``).

    Returns:
        :class:`FrameWindows`. No host synchronisation; not differentiable.
    """
    if mask not in _MODES:
        raise ValueError(f"mask: expected one of {tuple(_MODES)}, got {mask!r}")
    if features.ndim != 4 or features.dtype != torch.float32:
        raise ValueError(f"features: expected (F, H, W, d) float32, got {tuple(features.shape)} {features.dtype}")
    F, H, W, d = features.shape
    device = features.device
    if frame_index.ndim != 1:
        raise ValueError(f"frame_index: expected (B,) int64, got shape {tuple(frame_index.shape)}")
    B = frame_index.shape[0]
    checks = [("frame_index", frame_index, (B,), torch.int64), ("mask_logits", mask_logits, (F, H, W), torch.float32),
              ("K", K, (F, 3, 3), torch.float32), ("poses", poses, (B, 4, 4), torch.float32)]
    if target_mask is not None:
        checks.append(("target_mask", target_mask, (F, H, W), torch.bool))
    for name, t, shape, dtype in checks:
        if tuple(t.shape) != shape or t.dtype != dtype or t.device != device:
            raise ValueError(f"{name}: expected {shape} {dtype} on {device}, got {tuple(t.shape)} {t.dtype} on "
                             f"{t.device}")
    if not 1 <= window <= min(H, W):
        raise ValueError(f"window: expected 1..{min(H, W)} pixels, got {window}")
    index = torch.empty(B, dtype=torch.int64, device=device)
    bad_index = torch.empty(B, dtype=torch.bool, device=device)
    flags = torch.empty(B, dtype=torch.int32, device=device)
    offset = torch.empty(B, 2, dtype=torch.int64, device=device)
    window_K = torch.empty(B, 3, 3, dtype=torch.float32, device=device)
    out_features = torch.empty(B, window, window, d, dtype=torch.float32, device=device)
    out_logits = torch.empty(B, window, window, dtype=torch.float32, device=device)
    target = torch.empty_like(out_features)
    lm_mask = torch.empty(B, window, window, dtype=torch.bool, device=device) if mask == "hard" else None
    if B == 0:
        return FrameWindows(index, bad_index, flags, offset, window_K, out_features, out_logits, target, lm_mask)

    def view(t, dtype=None):
        return None if t is None else wp.from_torch(t, dtype=dtype, requires_grad=False, return_ctype=True)

    with warp_session(), on_stream(device):
        wp.launch(K_windows.place_windows, dim=B, device=wp_device(device),
                  inputs=[view(frame_index.contiguous()), view(poses.contiguous(), wp.mat44),
                          view(K.contiguous(), wp.mat33), int(window), H, W, int(BAD_FRAME_INDEX)],
                  outputs=[view(index), view(bad_index), view(flags), view(offset), view(window_K, wp.mat33)])
        wp.launch(K_windows.gather_windows, dim=(B, window, window), device=wp_device(device),
                  inputs=[view(features), view(mask_logits), view(target_mask), int(target_mask is not None),
                          view(index), view(offset), _MODES[mask], float(level)],
                  outputs=[view(out_features), view(out_logits), view(target), view(lm_mask)])
    return FrameWindows(index, bad_index, flags, offset, window_K, out_features, out_logits, target, lm_mask)

