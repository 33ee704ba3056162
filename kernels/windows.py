"""Windows of whole frames for frame-level inference: where each object's window lies, and its pixels.

:meth:`repose_warp.models.RePOSE.refine_frames` refines every object of a frame against a ``window`` x
``window`` part of the frame's feature map. Two kernels make those parts, where a chain of some fifty small torch
operators did (each one a host-side dispatch while the GPU waits):

* ``place_windows`` (one thread per object): the object's frame (clamped into ``[0, F)``, flagged when it was
  not, as a bool and as the given error bit for the refiner's ``input_flags``), the window's top-left pixel ``(x0, y0)`` centred on the projection of the object's origin and kept
  inside the frame, and the window's intrinsics (the frame's with the principal point shifted by ``(x0, y0)``).
  The corner is ``rint(centre - window / 2)`` (round half to even, as ``torch.round``), a NaN centre counts as 0
  and an infinite one as the nearest limit (``torch.nan_to_num``), then clamped to ``[0, size - window]``.
* ``gather_windows`` (one thread per window pixel): copies the pixel's features and mask logit and writes the
  LM's target there, ``(features + level) * weight`` with the weight 1 (mode ``none``, ``hard``), the target
  mask's 0/1 or the logit's sigmoid (``soft``), and the LM's target mask (``hard``: the target mask's pixel, or
  ``logit > 0``).

Both read the frames where they lie (strided Warp views of the U-Net's outputs, no copies of whole frames).
"""

import warp as wp

MODE_NONE = wp.constant(0)
MODE_SOFT = wp.constant(1)
MODE_HARD = wp.constant(2)


@wp.func
def window_corner(centre: float, window: int, size: int):
    """Top-left coordinate of a ``window`` wide part of ``size`` pixels centred on ``centre`` (see the module)."""
    v = centre - float(window) * 0.5
    if wp.isnan(v):
        v = 0.0
    v = wp.rint(v)  # an infinite corner stays infinite and is clamped below
    v = wp.min(wp.max(v, 0.0), float(size - window))
    return wp.int64(v)


@wp.kernel
def place_windows(
    frame_index: wp.array(dtype=wp.int64),
    poses: wp.array(dtype=wp.mat44),
    frame_K: wp.array(dtype=wp.mat33),
    window: int,
    height: int,
    width: int,
    bad_index_flag: int,
    index_out: wp.array(dtype=wp.int64),
    bad_index_out: wp.array(dtype=wp.bool),
    flags_out: wp.array(dtype=wp.int32),
    offset_out: wp.array2d(dtype=wp.int64),
    window_K_out: wp.array(dtype=wp.mat33),
):
    b = wp.tid()
    frames = wp.int64(frame_K.shape[0])
    f = frame_index[b]
    bad = f < wp.int64(0) or f >= frames
    bad_index_out[b] = bad
    flags_out[b] = wp.where(bad, bad_index_flag, 0)
    f = wp.clamp(f, wp.int64(0), frames - wp.int64(1))
    index_out[b] = f
    K = frame_K[wp.int32(f)]
    T = poses[b]
    p = K * wp.vec3(T[0, 3], T[1, 3], T[2, 3])
    x0 = window_corner(p[0] / p[2], window, width)
    y0 = window_corner(p[1] / p[2], window, height)
    offset_out[b, 0] = x0
    offset_out[b, 1] = y0
    K[0, 2] = K[0, 2] - float(x0)
    K[1, 2] = K[1, 2] - float(y0)
    window_K_out[b] = K


@wp.kernel
def gather_windows(
    features: wp.array4d(dtype=float),
    mask_logits: wp.array3d(dtype=float),
    target_mask: wp.array3d(dtype=wp.bool),
    has_target_mask: int,
    index: wp.array(dtype=wp.int64),
    offset: wp.array2d(dtype=wp.int64),
    mode: int,
    level: float,
    features_out: wp.array4d(dtype=float),
    mask_logits_out: wp.array3d(dtype=float),
    target_out: wp.array4d(dtype=float),
    lm_mask_out: wp.array3d(dtype=wp.bool),
):
    b, y, x = wp.tid()
    f = wp.int32(index[b])
    sy = wp.int32(offset[b, 1]) + y
    sx = wp.int32(offset[b, 0]) + x
    logit = mask_logits[f, sy, sx]
    mask_logits_out[b, y, x] = logit
    weight = float(1.0)
    if mode == MODE_SOFT:
        if has_target_mask != 0:
            weight = wp.where(target_mask[f, sy, sx], 1.0, 0.0)
        else:
            weight = 1.0 / (1.0 + wp.exp(-logit))
    if mode == MODE_HARD:
        if has_target_mask != 0:
            lm_mask_out[b, y, x] = target_mask[f, sy, sx]
        else:
            lm_mask_out[b, y, x] = logit > 0.0
    for c in range(features.shape[3]):
        v = features[f, sy, sx, c]
        features_out[b, y, x, c] = v
        target_out[b, y, x, c] = (v + level) * weight
