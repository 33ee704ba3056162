"""``refine`` and ``linearize``: one-call convenience over :class:`~repose_warp.Refiner`.

``refine`` builds (or reuses) a :class:`~repose_warp.MeshBatch` and a :class:`~repose_warp.Refiner` for its
arguments. The reuse is per thread: each thread keeps its own small cache (the last 8 refiners and 16 mesh
batches it built, keyed by the mesh objects themselves, which are immutable, and by shape and options), so calls
from several threads never share buffers. For full control (memory, streams), build the objects yourself.
"""

from __future__ import annotations

import threading

import torch

from . import _checks
from .batch import as_mesh_batch
from .lm import LMOptions
from .refiner import STEP_CLIPPED, STEP_EMPTY, STEP_OK, STEP_SINGULAR, Linearization, Refiner, RefineResult

__all__ = ["RefineResult", "refine", "Linearization", "linearize", "STEP_OK", "STEP_EMPTY", "STEP_SINGULAR",
           "STEP_CLIPPED"]

_local = threading.local()
_MAX_REFINERS = 8


def _caches():
    if not hasattr(_local, "refiners"):
        from .render import _batch_cache

        _local.batches, _local.refiners = _batch_cache(), {}
    return _local.batches, _local.refiners




def _cached_refiner(batch, H, W, d, options: LMOptions, use_graph) -> Refiner:
    _, refiners = _caches()
    key = (batch, H, W, d, options.graph_key(), use_graph)  # the key holds the batch: no id() reuse
    hit = refiners.pop(key, None)
    if hit is None:
        hit = Refiner(batch, (H, W), d, options, use_graph=use_graph)
    refiners[key] = hit  # most recent last
    while len(refiners) > _MAX_REFINERS:
        refiners.pop(next(iter(refiners)))
    return hit


def _feature_map_shape(feature_map) -> tuple[int, int, int, int]:
    _checks.check_tensor(feature_map, "feature_map", 4, dtype=torch.float32, finite=False)
    B, H, W, d = feature_map.shape
    if B == 0 or d == 0 or H == 0 or W == 0:
        raise ValueError(f"feature_map: expected (B, H, W, d) with every size >= 1, got {tuple(feature_map.shape)}")
    return B, H, W, d


def refine(
    feature_map,
    meshes,
    vertex_features,
    poses_init,
    K,
    iterations: int = LMOptions.iterations,
    damping=LMOptions.damping,
    region: str = LMOptions.region,
    target_mask=None,
    max_rotation: float = LMOptions.max_rotation,
    max_translation: float = LMOptions.max_translation,
    min_pixels: float = LMOptions.min_pixels,
    near: float = LMOptions.near,
    use_graph: bool | None = None,
    options: LMOptions | None = None,
    *,
    robust: str = LMOptions.robust,
    robust_scale: float = LMOptions.robust_scale,
    step_control: bool = LMOptions.step_control,
    pyramid: tuple = LMOptions.pyramid,
    pyramid_split: str = LMOptions.pyramid_split,
    coarse_gain: float = LMOptions.coarse_gain,
    coarse_gain_depth: float | None = LMOptions.coarse_gain_depth,
    max_stencil_gap: float = LMOptions.max_stencil_gap,
    finest_region: str = LMOptions.finest_region,
    finest_robust: str = LMOptions.finest_robust,
    finest_robust_scale: float = LMOptions.finest_robust_scale,
    window: int | str | None = None,
    validate: bool | str = True,
) -> RefineResult:
    """Refine B object poses so that their rendered features match ``feature_map`` (RePOSE's LM loop).

    Each iteration renders the vertex features at the current pose, takes central-difference image
    gradients, reduces the per-object normal equations over the pixels chosen by ``region`` and solves
    ``(H + damping * diag(H)) xi = g`` for the left-multiplicative increment ``xi = (omega, tau)``:
    ``R <- exp([omega]_x) R``, ``t <- t + tau``. See :mod:`repose_warp.kernels.normal_eqs` and
    :mod:`repose_warp.kernels.solve` for the exact rules.

    Args:
        feature_map: (B, H, W, d) float32 channels-last input features ``F_inp`` (one image per object: a crop
            or the full frame, with ``K`` to match).
        meshes: one :class:`~repose_warp.Mesh`, a list of B, or a :class:`~repose_warp.MeshBatch`.
        vertex_features: (N, d) float32 tensor or a list of B (N_b, d) tensors (the deep texture).
        poses_init: (B, 4, 4) float32 initial object-to-camera poses (metres).
        K: (3, 3) or (B, 3, 3) float32 intrinsics of the feature map's pixels.
        iterations, region, max_rotation, max_translation, min_pixels, near, robust, robust_scale,
            step_control, pyramid, pyramid_split, coarse_gain, coarse_gain_depth, max_stencil_gap, finest_region,
            finest_robust, finest_robust_scale:
            see :class:`~repose_warp.LMOptions` (ignored when ``options`` is given).
        damping: Marquardt factor ``lambda >= 0``: a float or a (B,) tensor (a tensor that requires grad is
            learned through the refinement).
        target_mask: optional (B, H, W) bool mask of the object in ``feature_map``; selected pixels must lie
            inside it too (e.g. a segmentation, or the mask of a rendered target).
        use_graph: capture the iterations as a CUDA graph and replay it (default: True on CUDA).
        options: an :class:`~repose_warp.LMOptions` instead of the individual options.
        window: refine each object on a ``window`` x ``window`` part of its image instead of the whole image
            (full frames, where an object covers a few per cent of the pixels): the part around the projection
            of the initial pose's object origin, kept inside the image, its corner on a multiple of the
            pyramid's coarsest factor (so the coarse levels pool the same blocks as on the whole image), with
            ``K`` shifted to it. The poses do not depend on the window as long as it holds each object's render
            (pick it larger than the objects' projected size plus their initial error); ``residuals`` and
            ``costs`` then cover the window. ``"auto"``: the smallest multiple of 32 pixels that holds every
            object's bounding sphere (``Mesh.radius``) at its initial pose 1.5 times over (one host
            synchronisation). None (the default), or a window not smaller than the image: the whole image.
        validate: the value checks (finite inputs, rigid poses, the form of ``K``, damping >= 0): ``True``: a bad
            value raises ValueError naming the argument (one host synchronisation: without autograd the loop's
            device-side flags are read once after it; under autograd the host checks before); ``"device"``
            inside the loop, without synchronising: a bad object keeps its initial pose and is flagged in
            ``RefineResult.input_errors`` (:meth:`RefineResult.check_inputs` raises); ``False`` skipped. See
            :meth:`Refiner.__call__`.

    Returns:
        :class:`RefineResult`. Objects off screen, behind the camera or with an empty mask keep their pose
        and are reported in ``status`` (``RefineResult.failed``). Differentiable when any of ``feature_map``,
        ``vertex_features``, ``damping`` or ``poses_init`` requires grad.

    Raises:
        ValueError / TypeError naming the argument: wrong shapes, dtypes, devices, non-finite values (with
        ``validate=True``), mismatched ``d`` or bad options.
    """
    if options is None:
        options = LMOptions(iterations=iterations, damping=0.0 if isinstance(damping, torch.Tensor) else damping,
                            region=region, max_rotation=max_rotation, max_translation=max_translation,
                            min_pixels=min_pixels, near=near, robust=robust, robust_scale=robust_scale,
                            step_control=step_control, pyramid=pyramid, pyramid_split=pyramid_split,
                            coarse_gain=coarse_gain, coarse_gain_depth=coarse_gain_depth,
                            max_stencil_gap=max_stencil_gap, finest_region=finest_region, finest_robust=finest_robust,
                            finest_robust_scale=finest_robust_scale)
    elif not isinstance(options, LMOptions):
        raise TypeError(f"options: expected an LMOptions, got {type(options).__name__}")
    B, H, W, d = _feature_map_shape(feature_map)
    device = feature_map.device
    _checks.check_device(device, "feature_map")
    batches, _ = _caches()
    batch = as_mesh_batch(meshes, B, device, batches)
    if window is not None:
        if isinstance(window, str) and window == "auto":
            window = _auto_window(batch, poses_init, K, B)
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ValueError(f"window: expected an int >= 1 (pixels), 'auto' or None, got {window!r}")
        if window < min(H, W):
            feature_map, target_mask, K = _windows(feature_map, target_mask, poses_init, K, window,
                                                   max(options.pyramid))
            H = W = window
    # the per-call damping: a tensor as given, else the options' factor (a cached refiner may have been built
    # with another default: its graph does not depend on the damping, its input buffer does)
    damping = damping if isinstance(damping, torch.Tensor) else options.damping
    grads = torch.is_grad_enabled() and any(
        isinstance(t, torch.Tensor) and t.requires_grad for t in
        [feature_map, poses_init, damping] + (list(vertex_features) if isinstance(vertex_features, (list, tuple))
                                              else [vertex_features]))
    if grads:
        # fresh buffers per call: two refinements in one autograd graph, or a later backward, never share memory
        refiner = Refiner(batch, (H, W), d, options, differentiable=True, use_graph=False)
    else:
        refiner = _cached_refiner(batch, H, W, d, options, use_graph)
    return refiner(feature_map, vertex_features, poses_init, K, damping=damping, target_mask=target_mask,
                   validate=validate)


def _auto_window(batch, poses_init, K, B: int) -> int:
    """The ``window="auto"`` size (see :func:`refine`; one transfer to the host)."""
    poses, Kb = _shapes_checked(poses_init, K, B, batch.device)
    depth_focal = torch.stack([poses[:, 2, 3].to(Kb.dtype), Kb[:, 0, 0], Kb[:, 1, 1]]).detach().double().cpu()
    depth = depth_focal[0].clamp(min=1e-6)
    focal = depth_focal[1:].amax(0)
    radius = torch.tensor([m.radius for m in batch.meshes], dtype=torch.float64)
    side = float((3.0 * radius * focal / depth).max())
    return int(-(-side // 32) * 32) if side < 1e9 else 1 << 30


def _windows(feature_map, target_mask, poses_init, K, window: int, align: int):
    """Each object's ``window`` x ``window`` part of ``feature_map`` (and of ``target_mask``) and its K (see
    :func:`refine`); no host synchronisation."""
    from . import geometry as G

    B, H, W, _ = feature_map.shape
    poses, Kb = _shapes_checked(poses_init, K, B, feature_map.device)
    offset = G.window_offsets(poses, Kb, window, H, W, align)
    index = torch.arange(B, device=feature_map.device)
    mask = G.gather_windows(target_mask, index, offset, window) if target_mask is not None else None
    return G.gather_windows(feature_map, index, offset, window), mask, G.crop_intrinsics(Kb, offset.to(Kb.dtype))


def _shapes_checked(poses_init, K, B: int, device):
    """Poses and (B, 3, 3) K with their shapes checked; their values are checked once, by the refiner's call."""
    shapes_only = _checks.Pending(enabled=False)
    _checks.check_poses(poses_init, device=device, arg="poses_init", pending=shapes_only)
    return poses_init, _checks.check_intrinsics(K, B, device=device, pending=shapes_only)


def linearize(feature_map, meshes, vertex_features, poses, K, region: str = LMOptions.region, target_mask=None,
              near: float = LMOptions.near, robust: str = LMOptions.robust,
              robust_scale: float = LMOptions.robust_scale,
              max_stencil_gap: float = LMOptions.max_stencil_gap) -> Linearization:
    """Render at ``poses`` and return the Gauss-Newton system of the first LM iteration, pixel by pixel too
    (robust weights included; ``robust="none"`` for plain least squares).

    Same arguments and checks as :func:`refine` (see :meth:`Refiner.linearize`).
    """
    B, H, W, d = _feature_map_shape(feature_map)
    device = feature_map.device
    _checks.check_device(device, "feature_map")
    batches, _ = _caches()
    batch = as_mesh_batch(meshes, B, device, batches)
    options = LMOptions(iterations=1, region=region, near=near, robust=robust, robust_scale=robust_scale, pyramid=(1,),
                        max_stencil_gap=max_stencil_gap)
    refiner = _cached_refiner(batch, H, W, d, options, False)
    with torch.no_grad():
        return refiner.linearize(feature_map, vertex_features, poses, K, target_mask=target_mask)
