"""``render``: rasterise per-vertex feature textures of a batch of posed meshes.

:class:`RenderBuffers` holds one render's outputs on the device and launches the render stages (transform and
project, z-buffer, resolve with interpolation); :func:`render` is the checked public call over it.
"""

from __future__ import annotations

import threading
from contextlib import nullcontext
from dataclasses import dataclass

import torch
import warp as wp

from . import _checks
from ._warp import DeviceArray, active_tape, on_stream, warp_session, wp_device, wp_view
from .batch import MeshBatch, as_mesh_batch
from .kernels import bounds, project, rasterize

__all__ = ["RenderResult", "RenderBuffers", "render", "interpolate_features"]

_local = threading.local()  # per-thread cache of MeshBatches built from mesh lists (keyed by the meshes)


def _batch_cache() -> dict:
    if not hasattr(_local, "batches"):
        _local.batches = {}
    return _local.batches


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


class RenderBuffers:
    """Outputs of one render of a :class:`MeshBatch`: B images of H x W, flat pixel index b*H*W + y*W + x.

    Each output is a :class:`~repose_warp._warp.DeviceArray` (torch tensor + Warp view; with
    ``differentiable=True`` float outputs carry gradient buffers for Warp's tape).

    ``bounded=True`` (the refinement loop's renders, background 0 only): each render finds each object's pixel
    rectangle (:func:`repose_warp.kernels.bounds.object_rects`: the projection of boxes bounding it, into ``rects``; the previous render's in
    ``previous_rects``) and resolves only the pixels of their union, which keeps every pixel outside ``rects`` at
    the background; the outputs are the same as an unbounded render's, and the loop's reduction enumerates
    ``rects`` instead of the image. Unbounded buffers resolve the whole image on every render.
    """

    def __init__(self, batch: MeshBatch, height: int, width: int, channels: int, differentiable: bool = False,
                 bounded: bool = False):
        self.batch, self.height, self.width, self.channels = batch, height, width, channels
        self.differentiable, self.bounded = differentiable, bounded
        self.num_pixels = n = batch.batch * height * width
        self.threads_per_object = rasterize.pixel_threads(height * width)
        V, dev = batch.num_vertices, batch.device

        def array(shape, **kw):
            return DeviceArray(shape, dev, differentiable=differentiable, **kw)

        # a bounded render rewrites only the pixels its rectangles cover: the buffers start as a blank render
        blank = 0 if bounded else None
        self.vertices_cam = array((V, 3), wp_dtype=wp.vec3)
        self.vertices_px = array((V, 3), wp_dtype=wp.vec3)
        # an empty z-buffer; each render leaves it empty again (see launch)
        self.depth_keys = array((n,), dtype=torch.int64, fill=int(rasterize.EMPTY_KEY))
        self.face_id = array((n,), dtype=torch.int32, fill=-1 if bounded else None)
        self.bary = array((n, 3), wp_dtype=wp.vec3, fill=blank)
        self.depth = array((n,), fill=blank)
        self.features = array((n, channels), fill=blank)
        self.points = array((n, 3), fill=blank)
        # (x0, y0, x1, y1) per object, inclusive; a bounded render starts from empty ones, an unbounded one keeps
        # the whole image
        # (filled column by column: a copy from a host tensor would wait for the device)
        self.rects = DeviceArray((batch.batch, 4), dev, dtype=torch.int32, wp_dtype=wp.vec4i, fill=0)
        if bounded:
            self.rects.t[:, 2:].fill_(-1)
        else:
            self.rects.t[:, 2].fill_(width - 1)
            self.rects.t[:, 3].fill_(height - 1)
        self.previous_rects = DeviceArray((batch.batch, 4), dev, dtype=torch.int32, wp_dtype=wp.vec4i, fill=0)
        self.previous_rects.t.copy_(self.rects.t)

    def arrays(self) -> list[DeviceArray]:
        return [self.vertices_cam, self.vertices_px, self.depth_keys, self.face_id, self.bary, self.depth,
                self.features, self.points]

    def launch(self, poses: wp.array, intrinsics: wp.array, vertex_features: wp.array, near: float,
               background: float, rect_stream=None):
        """Transform (differentiable buffers only; otherwise the rasteriser's passes project the vertices they
        read), (bounded: find the objects' rectangles,) rasterise, then resolve and interpolate (features
        and object-frame points) in one pass, on the current stream of the device (call under
        :func:`~repose_warp._warp.warp_session`).

        The z-buffer starts empty and the resolve pass empties it again behind its read; under Warp's tape
        (``differentiable``), whose adjoint replay of the resolve pass reads the keys again, it is cleared by its
        own launch before the scatter instead (over the last render's rectangles).

        ``rect_stream`` (a ``wp.Stream`` of the device; bounded renders without a tape): the rectangles are found
        on it, beside the rasterisation, and the resolve pass waits for them (the captured loop's side stream)."""
        if self.bounded and background != 0.0:
            raise ValueError("a bounded render keeps background 0 outside its rectangles; got background "
                             f"{background}")
        p, dev = self.batch, wp_device(self.batch.device)
        tape = active_tape() if self.differentiable else None
        # without gradients the rasteriser's two passes project the vertices they read themselves (one launch
        # fewer per render); differentiable buffers keep the projection's own launch, through whose outputs the
        # tape's adjoint flows
        project_here = int(not self.differentiable)
        if not project_here:
            # under a tape the pose adjoint is the block-reduced kernel below, not Warp's generated one (whose
            # per-vertex atomics on the same 16 pose entries serialise)
            wp.launch(project.transform_and_project, dim=p.num_vertices, device=dev, record_tape=tape is None,
                      inputs=[p.wp_vertices, p.wp_vertex_object, poses, intrinsics, self.vertices_cam.w,
                              self.vertices_px.w])
        if tape is not None and poses.grad is not None:
            cam, px = self.vertices_cam.w, self.vertices_px.w

            def pose_adjoint():
                wp.launch_tiled(project.transform_and_project_adjoint, dim=[p.batch], block_dim=project.ADJOINT_BLOCK,
                                device=dev, record_tape=False,
                                inputs=[p.wp_vertices, p.wp_vertex_offsets, poses, intrinsics, cam.grad, px.grad,
                                        poses.grad])

            tape.record_func(pose_adjoint, [poses, cam, px])
        # rectangles and z-buffer keys are integers (no gradient): keep these launches off the tape
        if rect_stream is not None and (tape is not None or not self.bounded):
            raise ValueError("internal: a side stream for the rectangles needs bounded buffers and no tape")
        main = wp.get_stream(dev) if rect_stream is not None else None
        if self.bounded:
            with wp.ScopedStream(rect_stream, sync_enter=True) if rect_stream is not None else nullcontext():
                wp.launch_tiled(bounds.object_rects, dim=[p.batch], block_dim=bounds.RECT_BLOCK, device=dev,
                                record_tape=False,
                                inputs=[poses, intrinsics, p.wp_boxes, p.wp_box_offsets, near, self.height,
                                        self.width, self.rects.w, self.previous_rects.w])
        tpo = self.threads_per_object
        if self.differentiable:
            # the keys the last render left are inside its rectangles (previous_rects after object_rects)
            wp.launch(rasterize.clear_depth_keys, dim=p.batch * tpo, device=dev, record_tape=False,
                      inputs=[self.depth_keys.w, self.previous_rects.w, tpo, self.height, self.width])
        wp.launch(rasterize.rasterize_faces, dim=p.num_faces, device=dev, record_tape=False,
                  inputs=[p.wp_faces, p.wp_face_object, self.vertices_px.w, project_here, p.wp_vertices, poses,
                          intrinsics, near, self.height, self.width, self.depth_keys.w])
        if main is not None:
            main.wait_stream(rect_stream)  # the join: resolve reads the rectangles
        wp.launch(rasterize.resolve_pixels, dim=p.batch * tpo, device=dev,
                  inputs=[self.depth_keys.w, p.wp_faces, self.vertices_px.w, vertex_features, p.wp_vertices,
                          project_here, poses, intrinsics, self.rects.w, self.previous_rects.w, tpo, self.height,
                          self.width, int(not self.differentiable), self.channels, background, self.face_id.w,
                          self.bary.w, self.depth.w, self.features.w, self.points.w])

    def result(self) -> RenderResult:
        """The outputs as a :class:`RenderResult` (views of these buffers; face ids made per object)."""
        B, H, W = self.batch.batch, self.height, self.width
        face_id = self.face_id.t.view(B, H, W)
        mask = face_id >= 0
        local = torch.where(mask, face_id - self.batch.face_offsets.view(B, 1, 1), face_id)
        return RenderResult(features=self.features.t.view(B, H, W, self.channels), mask=mask,
                            depth=self.depth.t.view(B, H, W), face_id=local, bary=self.bary.t.view(B, H, W, 3),
                            points=self.points.t.view(B, H, W, 3))


def render(meshes, vertex_features, poses, K, image_size, near: float = 0.01, background: float = 0.0,
           validate: bool = True) -> RenderResult:
    """Render per-vertex features of B posed meshes (one launch per stage for the whole batch).

    Args:
        meshes: one :class:`~repose_warp.Mesh` (used for every pose), a list of B meshes, or a
            :class:`~repose_warp.MeshBatch` of B objects on the poses' device.
        vertex_features: (N, d) float32 tensor shared by all objects, or a list of B (N_b, d) tensors.
        poses: (B, 4, 4) float32 object-to-camera transforms, ``X_cam = R X_obj + t``, metres.
        K: (3, 3) or (B, 3, 3) float32 OpenCV intrinsics in pixels (pixel centre of the top-left pixel at 0, 0).
        image_size: (H, W) in pixels.
        near: near plane in metres (finite, > 0); triangles with a vertex closer than this are discarded.
        background: feature value of uncovered pixels (finite).
        validate: check the values of ``poses``, ``K`` and ``vertex_features`` (finite, rigid, a camera
            matrix), which waits for the device once; ``False`` keeps only the checks of shapes, dtypes and
            devices, so that a call in a loop (e.g. training data) never blocks the host. Bad values then give
            garbage pixels instead of an error.

    Returns:
        :class:`RenderResult`. Not differentiable (see :func:`repose_warp.refine` for the optimisation).

    Raises:
        ValueError / TypeError: wrong shapes, dtypes, devices, non-finite values or mismatched feature widths.
    """
    pending = _checks.Pending(enabled=bool(validate))
    _checks.check_poses(poses, pending=pending)
    device = poses.device
    B = poses.shape[0]
    batch = as_mesh_batch(meshes, B, device, _batch_cache())
    feats = _checks.as_feature_list(vertex_features, list(batch.meshes), device, pending=pending)
    K = _checks.check_intrinsics(K, B, device=device, pending=pending)
    pending.flush()  # one synchronisation for all value checks (none when validate is False)
    H, W = _checks.check_image_size(image_size)
    near = _checks.positive_number(near, "near")
    background = _checks.finite_number(background, "background")
    d = feats[0].shape[1]
    vf = torch.cat([f.detach() for f in feats]).contiguous()
    poses_c = poses.detach().to(torch.float32).contiguous()
    K_c = K.detach().to(torch.float32).contiguous()
    with warp_session():
        wp_device(device)
        buffers = RenderBuffers(batch, H, W, d)
        with on_stream(device):
            buffers.launch(wp_view(poses_c, wp.mat44), wp_view(K_c, wp.mat33), wp_view(vf), near, background)
    return buffers.result()


def interpolate_features(result: RenderResult, meshes, vertex_features, validate: bool = True) -> torch.Tensor:
    """Differentiable (torch) re-interpolation of vertex features on a finished render.

    Face ids and barycentrics of ``result`` are taken as constants (they are piecewise constant in the
    features), so the output is ``sum_k bary_k * C[face_k]`` with gradients to ``vertex_features``; used for
    losses such as RePOSE's ``L_diff`` at the ground-truth pose.

    Args:
        result: a :class:`RenderResult` of B objects.
        meshes: the Mesh, the B meshes or the MeshBatch it was rendered with.
        vertex_features: (N, d) or list of B (N_b, d).
        validate: check that the features are finite, which waits for the device once; ``False`` keeps only the
            checks of shapes, dtypes and devices (a training loss: no host synchronisation).

    Returns:
        (B, H, W, d) float32, ``0`` outside the mask.
    """
    B, H, W = result.face_id.shape
    device = result.face_id.device
    batch = as_mesh_batch(meshes, B, device, _batch_cache())
    pending = _checks.Pending(enabled=bool(validate))
    feats = _checks.as_feature_list(vertex_features, list(batch.meshes), device, pending=pending)
    pending.flush()
    d = feats[0].shape[1]
    # every pixel of every object at once, with no host synchronisation: the objects' features concatenated in
    # batch order (rows numbered as the batch's vertices), so that each object's gradient is accumulated in rows
    # of its own (the same rounding for a texture shared by several objects as for separate ones) and then summed
    # into the texture by the concatenation's backward. Uncovered pixels read some face (their pixel index
    # modulo the face count: spread, so that their zero gradients do not all land on one row, which would
    # serialise index_select's atomic backward) and are multiplied by 0.
    table = torch.cat(feats) if len(feats) > 1 else feats[0]
    mask = result.mask.reshape(B * H * W)
    local = result.face_id.reshape(B, H * W).long() + batch.face_offsets.view(B, 1).long()
    spread = torch.arange(B * H * W, device=device) % batch.num_faces
    faces = torch.where(mask, local.reshape(-1), spread)
    corner_ids = batch.faces.long().index_select(0, faces)  # (BHW, 3) global vertex ids
    corners = table.index_select(0, corner_ids.reshape(-1)).view(B * H * W, 3, d)
    values = (result.bary.reshape(B * H * W, 3, 1) * corners).sum(1) * mask[:, None].to(corners.dtype)
    return values.view(B, H, W, d)
