"""``render``: rasterise per-vertex feature textures of a batch of posed meshes."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from . import _checks
from ._pipeline import RenderBuffers, on_torch_stream, pack_meshes, wp_device, wp_view

__all__ = ["RenderResult", "render", "interpolate_features"]


@dataclass
class RenderResult:
    """Per-pixel outputs of :func:`render`; all tensors on the inputs' device, images row-major.

    Attributes:
        features: (B, H, W, d) float32 interpolated vertex features; ``background`` outside the mask.
        mask: (B, H, W) bool, True where a face covers the pixel centre.
        depth: (B, H, W) float32 camera-frame z in metres (0 outside the mask).
        face_id: (B, H, W) int32 face index into each object's own mesh (-1 = background).
        bary: (B, H, W, 3) float32 perspective-correct barycentric weights of the face's vertices.
        points: (B, H, W, 3) float32 object-frame surface points in metres (0 outside the mask).
    """

    features: torch.Tensor
    mask: torch.Tensor
    depth: torch.Tensor
    face_id: torch.Tensor
    bary: torch.Tensor
    points: torch.Tensor


def render(meshes, vertex_features, poses, K, image_size, near: float = 0.01, background: float = 0.0) -> RenderResult:
    """Render per-vertex features of B posed meshes (one launch per stage for the whole batch).

    Args:
        meshes: one :class:`~repose_warp.Mesh` (used for every pose) or a list of B meshes.
        vertex_features: (N, d) float32 tensor shared by all objects, or a list of B (N_b, d) tensors.
        poses: (B, 4, 4) float32 object-to-camera transforms, ``X_cam = R X_obj + t``, metres.
        K: (3, 3) or (B, 3, 3) float32 OpenCV intrinsics in pixels (pixel centre of the top-left pixel at 0, 0).
        image_size: (H, W) in pixels.
        near: near plane in metres; triangles with a vertex closer than this are discarded.
        background: feature value of uncovered pixels.

    Returns:
        :class:`RenderResult`. Not differentiable (see :func:`repose_warp.refine` for the optimisation).

    Raises:
        ValueError: wrong shapes, dtypes, devices, non-finite values or mismatched feature widths.
    """
    _checks.check_poses(poses)
    device = poses.device
    wp_device(device)
    B = poses.shape[0]
    meshes = _checks.as_mesh_list(meshes, B)
    feats = _checks.as_feature_list(vertex_features, meshes, device)
    K = _checks.check_intrinsics(K, B, device=device)
    H, W = _checks.check_image_size(image_size)
    if not (near > 0):
        raise ValueError(f"near: must be positive, got {near}")
    packed = pack_meshes(meshes, device)
    d = feats[0].shape[1]
    buffers = RenderBuffers(packed, H, W, d)
    vf = torch.cat([f.detach() for f in feats]).contiguous()
    poses_c = poses.detach().to(torch.float32).contiguous()
    K_c = K.detach().to(torch.float32).contiguous()
    import warp as wp

    with on_torch_stream(device):
        buffers.launch(wp_view(poses_c, wp.mat44), wp_view(K_c, wp.mat33), wp_view(vf), float(near), float(background))
    face_id = buffers.face_id.view(B, H, W)
    # face ids are global across the batch; report them per object
    mask = face_id >= 0
    local = torch.where(mask, face_id - packed.face_offsets.view(B, 1, 1), face_id)
    return RenderResult(
        features=buffers.features.view(B, H, W, d),
        mask=mask,
        depth=buffers.depth.view(B, H, W),
        face_id=local,
        bary=buffers.bary.view(B, H, W, 3),
        points=buffers.points.view(B, H, W, 3),
    )


def interpolate_features(result: RenderResult, meshes, vertex_features) -> torch.Tensor:
    """Differentiable (torch) re-interpolation of vertex features on a finished render.

    Face ids and barycentrics of ``result`` are taken as constants (they are piecewise constant in the
    features), so the output is ``sum_k bary_k * C[face_k]`` with gradients to ``vertex_features``; used for
    losses such as RePOSE's ``L_diff`` at the ground-truth pose.

    Args:
        result: a :class:`RenderResult` of B objects.
        meshes: the Mesh or the B meshes it was rendered with; vertex_features: (N, d) or list of B (N_b, d).

    Returns:
        (B, H, W, d) float32, ``0`` outside the mask.
    """
    B, H, W = result.face_id.shape
    device = result.face_id.device
    meshes = _checks.as_mesh_list(meshes, B)
    feats = _checks.as_feature_list(vertex_features, meshes, device)
    packed = pack_meshes(meshes, device)
    faces_global = packed.faces.long()  # cached on the device; global vertex ids
    rows = []
    for b in range(B):
        # per object, so that each object's gradient is accumulated on its own (the same rounding for a
        # texture shared by several objects as for separate ones); only covered pixels are gathered, with
        # index_select, whose backward is an atomic index_add (a gather over the whole crop sends every
        # background pixel's zero gradient to one face, and torch's sort-based index backward then
        # serialises on those duplicates)
        pixels = torch.nonzero(result.mask[b].reshape(-1)).squeeze(1)
        faces = result.face_id[b].reshape(-1).index_select(0, pixels).long() + int(packed.face_offsets_host[b])
        corner_ids = faces_global.index_select(0, faces) - packed.vertex_offsets[b]  # (P, 3) local vertex ids
        corners = feats[b].index_select(0, corner_ids.reshape(-1)).view(-1, 3, feats[b].shape[1])
        bary = result.bary[b].reshape(H * W, 3).index_select(0, pixels)
        values = (bary.unsqueeze(-1) * corners).sum(1)
        rows.append(feats[b].new_zeros(H * W, values.shape[1]).index_copy(0, pixels, values))
    return torch.stack(rows).view(B, H, W, -1)
