"""``refine``: batched Levenberg-Marquardt pose refinement against a feature map."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch

from . import _checks
from ._pipeline import REGIONS, Refiner, get_refiner, pack_meshes, wp_device
from .kernels.solve import STEP_CLIPPED, STEP_EMPTY, STEP_OK, STEP_SINGULAR  # noqa: F401 (re-exported)

logger = logging.getLogger(__name__)

__all__ = ["RefineResult", "refine", "Linearization", "linearize", "STEP_OK", "STEP_EMPTY", "STEP_SINGULAR", "STEP_CLIPPED"]


@dataclass
class RefineResult:
    """Outputs of :func:`refine` (tensors on the inputs' device).

    Attributes:
        poses: (B, 4, 4) refined object-to-camera poses.
        history: (iterations + 1, B, 4, 4) the pose before each iteration, then the final pose.
        residuals: (iterations, B) mean squared feature residual ``|F_inp - F_rend|^2`` (summed over
            channels) over the selected pixels, at the pose each iteration started from.
        pixels: (iterations, B) int number of selected pixels per iteration.
        status: (iterations, B) int step status: ``STEP_OK`` 0, ``STEP_EMPTY`` 1 (too few pixels, pose kept),
            ``STEP_SINGULAR`` 2 (singular system, pose kept), ``STEP_CLIPPED`` 3 (step shortened).
        steps: (iterations, B, 6) the increments taken, ``(omega [rad], tau [m])``.
    """

    poses: torch.Tensor
    history: torch.Tensor
    residuals: torch.Tensor
    pixels: torch.Tensor
    status: torch.Tensor
    steps: torch.Tensor

    @property
    def failed(self) -> torch.Tensor:
        """(B,) bool: objects whose every step was empty or singular (pose left unchanged)."""
        return ((self.status == STEP_EMPTY) | (self.status == STEP_SINGULAR)).all(0)


def refine(
    feature_map,
    meshes,
    vertex_features,
    poses_init,
    K,
    iterations: int = 5,
    damping=1e-3,
    region: str = "interior",
    target_mask=None,
    max_rotation: float = 0.2,
    max_translation: float = 0.03,
    min_pixels: int = 16,
    near: float = 0.01,
    use_graph: bool | None = None,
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
        meshes: one :class:`~repose_warp.Mesh` or a list of B.
        vertex_features: (N, d) float32 tensor or a list of B (N_b, d) tensors (the deep texture).
        poses_init: (B, 4, 4) float32 initial object-to-camera poses (metres).
        K: (3, 3) or (B, 3, 3) float32 intrinsics of the feature map's pixels.
        iterations: number of LM iterations (>= 1).
        damping: Marquardt factor ``lambda >= 0``: a float or a (B,) tensor.
        region: which pixels enter the normal equations: ``"interior"`` (default; the 5-point stencil inside
            the rendered mask), ``"mask"`` (rendered mask) or ``"mask_ring"`` (mask plus 1-px ring, as in the
            published code).
        target_mask: optional (B, H, W) bool mask of the object in ``feature_map``; selected pixels must lie
            inside it too (e.g. a segmentation, or the mask of a rendered target).
        max_rotation: trust region on each step's rotation, radians.
        max_translation: trust region on each step's translation, as a fraction of the object's depth ``t_z``.
        min_pixels: objects with fewer selected pixels keep their pose (status ``STEP_EMPTY``).
        near: near plane of the renderer, metres.
        use_graph: capture the iterations as a CUDA graph and replay it (default: True on CUDA).

    Returns:
        :class:`RefineResult`. Objects off screen, behind the camera or with an empty mask keep their pose
        and are reported in ``status`` (and logged).

    Raises:
        ValueError: wrong shapes, dtypes, devices, non-finite values, mismatched ``d`` or bad options.
    """
    pending = _checks.Pending()  # value checks, decided with one host synchronisation
    _checks.check_tensor(feature_map, "feature_map", 4, dtype=torch.float32, pending=pending)
    device = feature_map.device
    wp_device(device)
    B, H, W, d = feature_map.shape
    if B == 0 or d == 0:
        raise ValueError(f"feature_map: expected (B, H, W, d) with B, d >= 1, got {tuple(feature_map.shape)}")
    _checks.check_poses(poses_init, device=device, arg="poses_init", pending=pending)
    if poses_init.shape[0] != B:
        raise ValueError(f"poses_init: {poses_init.shape[0]} poses for a feature_map batch of {B}")
    meshes = _checks.as_mesh_list(meshes, B)
    feats = _checks.as_feature_list(vertex_features, meshes, device, pending=pending)
    if feats[0].shape[1] != d:
        raise ValueError(f"vertex_features: width {feats[0].shape[1]} does not match feature_map's d = {d}")
    K = _checks.check_intrinsics(K, B, device=device, pending=pending).detach()
    if not isinstance(iterations, int) or iterations < 1:
        raise ValueError(f"iterations: expected an int >= 1, got {iterations!r}")
    if region not in REGIONS:
        raise ValueError(f"region: expected one of {sorted(REGIONS)}, got {region!r}")
    if isinstance(damping, torch.Tensor):
        _checks.check_tensor(damping, "damping", (0, 1), device=device, pending=pending)
        damping_t = damping.to(torch.float32).expand(B) if damping.ndim == 0 else damping.to(torch.float32)
        if damping_t.shape != (B,):
            raise ValueError(f"damping: expected a scalar or shape ({B},), got {tuple(damping.shape)}")
        pending.add((damping_t >= 0).all(), "damping: must be >= 0")
    else:
        if not (float(damping) >= 0) or float(damping) == float("inf"):
            raise ValueError(f"damping: must be finite and >= 0, got {damping!r}")
        damping_t = torch.full((B,), float(damping), dtype=torch.float32, device=device)
    for name, value in (("max_rotation", max_rotation), ("max_translation", max_translation), ("near", near)):
        if not (float(value) > 0) or value != value:
            raise ValueError(f"{name}: must be a positive number, got {value!r}")
    if target_mask is not None:
        _checks.check_tensor(target_mask, "target_mask", 3, dtype=torch.bool, device=device)
        if tuple(target_mask.shape) != (B, H, W):
            raise ValueError(f"target_mask: expected shape {(B, H, W)}, got {tuple(target_mask.shape)}")
    pending.flush()

    packed = pack_meshes(meshes, device)
    settings = dict(near=float(near), min_pixels=float(min_pixels), max_rotation=float(max_rotation),
                    max_translation=float(max_translation))
    vertex_features_cat = torch.cat(list(feats)) if len(feats) > 1 else feats[0]
    differentiable = torch.is_grad_enabled() and any(
        t.requires_grad for t in (feature_map, vertex_features_cat, damping_t, poses_init))
    if differentiable:
        # fresh buffers per call: two refinements in one graph, or a later backward, never share memory
        refiner = Refiner(packed, H, W, d, iterations, region, target_mask is not None, differentiable=True)
        history = _RefineFunction.apply(feature_map, vertex_features_cat, damping_t, poses_init, target_mask, K,
                                        refiner, settings)
    else:
        refiner = get_refiner(packed, H, W, d, iterations, region, target_mask is not None)
        _copy_inputs(refiner, feature_map, vertex_features_cat, damping_t, poses_init, target_mask, K)
        refiner.run(settings, use_graph=device.type == "cuda" if use_graph is None else bool(use_graph))
        history = refiner.history.clone()
    neq = refiner.normal_eqs.detach()
    count = neq[..., 28]
    result = RefineResult(
        poses=history[-1],
        history=history,
        residuals=(neq[..., 27] / count.clamp(min=1)).clone(),
        pixels=count.round().to(torch.int64),
        status=refiner.status.clone().to(torch.int64),
        steps=refiner.steps.clone(),
    )
    if logger.isEnabledFor(logging.INFO):
        failed = result.failed
        if bool(failed.any()):
            logger.info("refine: objects %s kept their initial pose (empty or singular system)",
                        torch.nonzero(failed).flatten().tolist())
    return result


def _copy_inputs(refiner, feature_map, vertex_features, damping, poses_init, target_mask, K):
    B, H, W, d = feature_map.shape
    with torch.no_grad():
        refiner.target_in.copy_(feature_map.reshape(B * H * W, d))
        if target_mask is not None:
            refiner.target_mask_in.copy_(target_mask.reshape(-1))
        refiner.vertex_features_in.copy_(vertex_features)
        refiner.intrinsics_in.copy_(K)
        refiner.damping_in.copy_(damping)
        refiner.history[0].copy_(poses_init)


class _RefineFunction(torch.autograd.Function):
    """The unrolled refinement as a torch op: forward records Warp's tape, backward replays its adjoints.

    Inputs: feature_map (B,H,W,d), vertex_features (V,d) (all objects concatenated), damping (B,),
    poses_init (B,4,4); output: the pose history (iterations+1, B, 4, 4). Gradients flow to all four.
    """

    @staticmethod
    def forward(ctx, feature_map, vertex_features, damping, poses_init, target_mask, K, refiner, settings):
        _copy_inputs(refiner, feature_map, vertex_features, damping, poses_init, target_mask, K)
        refiner.zero_grads()
        ctx.tape = refiner.run_recorded(settings)
        ctx.refiner = refiner
        ctx.shape = feature_map.shape
        return refiner.history.clone()

    @staticmethod
    def backward(ctx, grad_history):
        r = ctx.refiner
        r.zero_grads()
        r.history_grad.copy_(grad_history)
        r.backward(ctx.tape)
        g = r.buffers.grad
        return (g["target"].view(ctx.shape).clone(), g["vertex_features"].clone(), g["damping"].clone(),
                r.history_grad[0].clone(), None, None, None, None)


@dataclass
class Linearization:
    """The LM system at one pose, for inspection and tests (see :func:`linearize`).

    Attributes:
        H: (B, 6, 6) ``sum J^T J`` over the selected pixels, increment order ``(omega, tau)``.
        g: (B, 6) ``sum J^T e``.
        cost: (B,) ``sum |e|^2``; pixels: (B,) number of selected pixels.
        jacobian: (B, H, W, d, 6) per-pixel ``J = dF_rend / dxi`` (zeros where not selected).
        residual: (B, H, W, d) ``e = F_inp - F_rend`` (zeros where not selected).
        selected: (B, H, W) bool, the pixels the region rule selected.
    """

    H: torch.Tensor
    g: torch.Tensor
    cost: torch.Tensor
    pixels: torch.Tensor
    jacobian: torch.Tensor
    residual: torch.Tensor
    selected: torch.Tensor


def linearize(feature_map, meshes, vertex_features, poses, K, region: str = "interior", target_mask=None,
              near: float = 0.01) -> Linearization:
    """Render at ``poses`` and return the Gauss-Newton system of the first LM iteration, pixel by pixel too.

    Same arguments and checks as :func:`refine`. Runs the production reduction kernel for ``H`` and ``g`` and
    its per-pixel twin for ``jacobian`` and ``residual``.
    """
    import warp as wp

    from ._pipeline import on_torch_stream, wp_view
    from .kernels import normal_eqs

    with torch.no_grad():  # the cached (non-differentiable) refiner holds the buffers read below
        refine(feature_map, meshes, vertex_features, poses, K, iterations=1, region=region,
               target_mask=target_mask, near=near, use_graph=False)
    B, Hh, Ww, d = feature_map.shape
    packed = pack_meshes(_checks.as_mesh_list(meshes, B), feature_map.device)
    refiner = get_refiner(packed, Hh, Ww, d, 1, region, target_mask is not None)
    r = refiner.render
    n = r.num_pixels
    dev = feature_map.device
    jac = torch.zeros(n, d, 6, dtype=torch.float32, device=dev)
    resid = torch.zeros(n, d, dtype=torch.float32, device=dev)
    sel = torch.zeros(n, dtype=torch.int32, device=dev)
    with on_torch_stream(dev):
        wp.launch(normal_eqs.pixel_jacobians, dim=(n, d), device=wp_device(dev),
                  inputs=[r.w["face_id"], refiner.w["target_mask"], int(target_mask is not None), REGIONS[region],
                          r.w["points"], r.w["features"], refiner.w["target"], refiner.w["grad_u0"],
                          refiner.w["grad_v0"], refiner.w["history"][0], refiner.w["intrinsics"], Hh, Ww],
                  outputs=[wp_view(jac), wp_view(resid), wp_view(sel)])
    neq = refiner.normal_eqs[0].double()
    iu = torch.triu_indices(6, 6)
    Hm = torch.zeros(B, 6, 6, dtype=torch.float64, device=dev)
    Hm[:, iu[0], iu[1]] = neq[:, :21]
    Hm = Hm + torch.triu(Hm, 1).transpose(1, 2)
    return Linearization(
        H=Hm, g=neq[:, 21:27], cost=neq[:, 27], pixels=neq[:, 28].round().long(),
        jacobian=jac.view(B, Hh, Ww, d, 6), residual=resid.view(B, Hh, Ww, d), selected=sel.view(B, Hh, Ww) > 0,
    )
