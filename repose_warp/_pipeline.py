"""Buffers and launch sequences over the Warp kernels (the only module that launches them).

``PackedBatch`` concatenates the B meshes of a batch on one device; ``RenderBuffers`` holds one render's
outputs; ``Refiner`` holds everything an unrolled refinement needs and can replay itself as a CUDA graph.
torch tensors own the memory; Warp sees them zero-copy through ``wp.from_torch``.
"""

from __future__ import annotations

import math
from collections import OrderedDict

import torch
import warp as wp

from .kernels import gradient, interpolate, normal_eqs, project, rasterize, solve
from .mesh import Mesh

wp.config.quiet = True
BLOCK_DIM = 256  # threads per block of the normal-equation reduction
REGIONS = {"mask": normal_eqs.REGION_MASK, "mask_ring": normal_eqs.REGION_MASK_RING, "interior": normal_eqs.REGION_INTERIOR}

_initialised = False


def wp_device(device: torch.device) -> str:
    global _initialised
    if not _initialised:
        wp.init()
        _initialised = True
    if device.type == "cuda":
        return f"cuda:{device.index if device.index is not None else torch.cuda.current_device()}"
    if device.type == "cpu":
        return "cpu"
    raise ValueError(f"unsupported device {device}: repose-warp runs on 'cpu' and 'cuda'")


def torch_stream(device: torch.device):
    return wp.stream_from_torch(device) if device.type == "cuda" else None


def wp_view(t: torch.Tensor, dtype=None):
    """Zero-copy Warp view of a contiguous torch tensor."""
    assert t.is_contiguous()
    return wp.from_torch(t, dtype=dtype) if dtype is not None else wp.from_torch(t)


class PackedBatch:
    """The meshes of a batch concatenated on one device (global vertex indices in ``faces``)."""

    def __init__(self, meshes: list[Mesh], device: torch.device):
        self.meshes = list(meshes)  # holds references, so ids in the cache key stay unique
        self.device = device
        counts = [m.num_vertices for m in meshes]
        self.vertex_offsets = [0] + list(torch.tensor(counts).cumsum(0).tolist())
        verts = torch.cat([torch.from_numpy(m.vertices) for m in meshes]).to(device)
        faces = torch.cat(
            [torch.from_numpy(m.faces) + off for m, off in zip(meshes, self.vertex_offsets[:-1])]
        ).to(device=device, dtype=torch.int32)
        self.vertices = verts.contiguous()
        self.faces = faces.contiguous()
        self.vertex_object = torch.repeat_interleave(
            torch.arange(len(meshes), dtype=torch.int32), torch.tensor(counts)
        ).to(device)
        self.face_object = torch.repeat_interleave(
            torch.arange(len(meshes), dtype=torch.int32), torch.tensor([m.num_faces for m in meshes])
        ).to(device)
        self.wp_vertices = wp_view(self.vertices, wp.vec3)
        self.wp_vertices_2d = wp_view(self.vertices)
        self.wp_faces = wp_view(self.faces, wp.vec3i)
        self.wp_vertex_object = wp_view(self.vertex_object)
        self.wp_face_object = wp_view(self.face_object)

    @property
    def batch(self) -> int:
        return len(self.meshes)

    @property
    def num_vertices(self) -> int:
        return self.vertex_offsets[-1]

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])


_pack_cache: OrderedDict = OrderedDict()


def pack_meshes(meshes: list[Mesh], device: torch.device) -> PackedBatch:
    key = (tuple(id(m) for m in meshes), str(device))
    hit = _pack_cache.get(key)
    if hit is not None:
        _pack_cache.move_to_end(key)
        return hit
    packed = PackedBatch(meshes, device)
    _pack_cache[key] = packed
    while len(_pack_cache) > 16:
        _pack_cache.popitem(last=False)
    return packed


class RenderBuffers:
    """Outputs of one render of a batch: B images of H x W, flat pixel index b*H*W + y*W + x."""

    def __init__(self, packed: PackedBatch, height: int, width: int, channels: int):
        dev = packed.device
        self.packed, self.height, self.width, self.channels = packed, height, width, channels
        n = packed.batch * height * width
        self.num_pixels = n
        f32 = dict(dtype=torch.float32, device=dev)
        self.vertices_cam = torch.empty(packed.num_vertices, 3, **f32)
        self.vertices_px = torch.empty(packed.num_vertices, 3, **f32)
        self.depth_keys = torch.empty(n, dtype=torch.int64, device=dev)
        self.face_id = torch.empty(n, dtype=torch.int32, device=dev)
        self.bary = torch.empty(n, 3, **f32)
        self.depth = torch.empty(n, **f32)
        self.features = torch.empty(n, channels, **f32)
        self.points = torch.empty(n, 3, **f32)
        self.w = {
            "vertices_cam": wp_view(self.vertices_cam, wp.vec3),
            "vertices_px": wp_view(self.vertices_px, wp.vec3),
            "depth_keys": wp_view(self.depth_keys),
            "face_id": wp_view(self.face_id),
            "bary": wp_view(self.bary, wp.vec3),
            "depth": wp_view(self.depth),
            "features": wp_view(self.features),
            "points": wp_view(self.points),
        }

    def launch(self, poses: wp.array, intrinsics: wp.array, vertex_features: wp.array, near: float, background: float):
        """Transform, rasterise, resolve and interpolate (features and object-frame points)."""
        p, w, dev = self.packed, self.w, wp_device(self.packed.device)
        wp.launch(project.transform_and_project, dim=p.num_vertices, device=dev,
                  inputs=[p.wp_vertices, p.wp_vertex_object, poses, intrinsics, w["vertices_cam"], w["vertices_px"]])
        wp.launch(rasterize.clear_depth_keys, dim=self.num_pixels, device=dev, inputs=[w["depth_keys"]])
        wp.launch(rasterize.rasterize_faces, dim=p.num_faces, device=dev,
                  inputs=[p.wp_faces, p.wp_face_object, w["vertices_px"], near, self.height, self.width, w["depth_keys"]])
        wp.launch(rasterize.resolve_pixels, dim=self.num_pixels, device=dev,
                  inputs=[w["depth_keys"], p.wp_faces, w["vertices_px"], self.height, self.width,
                          w["face_id"], w["bary"], w["depth"]])
        wp.launch(interpolate.interpolate_attributes, dim=(self.num_pixels, self.channels), device=dev,
                  inputs=[w["face_id"], w["bary"], p.wp_faces, vertex_features, background, w["features"]])
        wp.launch(interpolate.interpolate_attributes, dim=(self.num_pixels, 3), device=dev,
                  inputs=[w["face_id"], w["bary"], p.wp_faces, p.wp_vertices_2d, 0.0, w["points"]])


class Refiner:
    """Persistent buffers and the launch sequence of ``iterations`` LM steps for one batch layout.

    Inputs are copied into the ``*_in`` tensors before each run so that a captured CUDA graph (fixed
    pointers) can be replayed; on CPU, or with ``use_graph=False``, the sequence is launched directly.
    """

    def __init__(self, packed: PackedBatch, height: int, width: int, channels: int, iterations: int,
                 region: str, use_target_mask: bool):
        dev = packed.device
        B = packed.batch
        self.packed, self.height, self.width, self.channels = packed, height, width, channels
        self.iterations, self.region, self.use_target_mask = iterations, REGIONS[region], use_target_mask
        self.render = RenderBuffers(packed, height, width, channels)
        n = self.render.num_pixels
        f32 = dict(dtype=torch.float32, device=dev)
        self.target_in = torch.empty(n, channels, **f32)
        self.target_mask_in = torch.ones(n if use_target_mask else 1, dtype=torch.uint8, device=dev)
        self.vertex_features_in = torch.empty(packed.num_vertices, channels, **f32)
        self.intrinsics_in = torch.empty(B, 3, 3, **f32)
        self.damping_in = torch.empty(B, **f32)
        self.history = torch.empty(iterations + 1, B, 4, 4, **f32)
        self.grad_u = torch.empty(n, channels, **f32)
        self.grad_v = torch.empty(n, channels, **f32)
        self.normal_eqs = torch.zeros(iterations, B, normal_eqs.NORMAL_EQ_SIZE, **f32)
        self.steps = torch.zeros(iterations, B, 6, **f32)
        self.status = torch.zeros(iterations, B, dtype=torch.int32, device=dev)
        self.pixels_padded = int(math.ceil(height * width / BLOCK_DIM) * BLOCK_DIM)
        self.accumulate = normal_eqs.make_normal_equations_kernel(channels)
        self.graph = None
        self.w = {
            "target": wp_view(self.target_in),
            "target_mask": wp_view(self.target_mask_in),
            "vertex_features": wp_view(self.vertex_features_in),
            "intrinsics": wp_view(self.intrinsics_in, wp.mat33),
            "damping": wp_view(self.damping_in),
            "history": [wp_view(self.history[i], wp.mat44) for i in range(iterations + 1)],
            "grad_u": wp_view(self.grad_u),
            "grad_v": wp_view(self.grad_v),
            "normal_eqs": [wp_view(self.normal_eqs[i], normal_eqs.vec29) for i in range(iterations)],
            "steps": [wp_view(self.steps[i], wp.spatial_vector) for i in range(iterations)],
            "status": [wp_view(self.status[i]) for i in range(iterations)],
        }

    def launch_iteration(self, i: int, settings: dict):
        w, r, dev = self.w, self.render, wp_device(self.packed.device)
        pose = w["history"][i]
        r.launch(pose, w["intrinsics"], w["vertex_features"], settings["near"], 0.0)
        wp.launch(gradient.central_differences, dim=(r.num_pixels, self.channels), device=dev,
                  inputs=[r.w["features"], self.height, self.width, w["grad_u"], w["grad_v"]])
        w["normal_eqs"][i].zero_()
        wp.launch(self.accumulate, dim=self.packed.batch * self.pixels_padded, block_dim=BLOCK_DIM, device=dev,
                  inputs=[r.w["face_id"], w["target_mask"], int(self.use_target_mask), self.region, r.w["points"],
                          r.w["features"], w["target"], w["grad_u"], w["grad_v"], pose, w["intrinsics"],
                          self.height, self.width, self.pixels_padded, w["normal_eqs"][i]])
        wp.launch(solve.solve_and_update, dim=self.packed.batch, device=dev,
                  inputs=[w["normal_eqs"][i], w["damping"], settings["min_pixels"], settings["max_rotation"],
                          settings["max_translation"], pose, w["history"][i + 1], w["steps"][i], w["status"][i]])

    def launch_all(self, settings: dict):
        for i in range(self.iterations):
            self.launch_iteration(i, settings)

    def run(self, settings: dict, use_graph: bool):
        device = self.packed.device
        if device.type != "cuda":
            self.launch_all(settings)
            return
        caller = torch_stream(device)
        if not use_graph:
            with wp.ScopedStream(caller):
                self.launch_all(settings)
            return
        key = tuple(sorted(settings.items()))
        if self.graph is None or self.graph_key != key:
            self.stream = wp.Stream(wp_device(device))
            self.stream.wait_stream(caller)
            with wp.ScopedStream(self.stream):
                self.launch_all(settings)  # warm-up: loads modules outside the capture
                with wp.ScopedCapture(device=wp_device(device), stream=self.stream) as capture:
                    self.launch_all(settings)
            self.graph, self.graph_key = capture.graph, key
        self.stream.wait_stream(caller)
        wp.capture_launch(self.graph, stream=self.stream)
        caller.wait_stream(self.stream)


_refiner_cache: OrderedDict = OrderedDict()


def get_refiner(packed: PackedBatch, height: int, width: int, channels: int, iterations: int, region: str,
                use_target_mask: bool) -> Refiner:
    key = (id(packed), height, width, channels, iterations, region, use_target_mask)
    hit = _refiner_cache.get(key)
    if hit is not None and hit.packed is packed:
        _refiner_cache.move_to_end(key)
        return hit
    refiner = Refiner(packed, height, width, channels, iterations, region, use_target_mask)
    _refiner_cache[key] = refiner
    while len(_refiner_cache) > 8:
        _refiner_cache.popitem(last=False)
    return refiner
