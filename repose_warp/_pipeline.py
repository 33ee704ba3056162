"""Buffers and launch sequences over the Warp kernels (the only module that launches them).

``PackedBatch`` concatenates the B meshes of a batch on one device; ``RenderBuffers`` holds one render's
outputs; ``Refiner`` holds everything an unrolled refinement needs and can replay itself as a CUDA graph.
torch tensors own the memory; Warp sees them zero-copy through ``wp.from_torch``.
"""

from __future__ import annotations

import contextlib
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


def on_torch_stream(device: torch.device):
    """Context that makes Warp launch on torch's current stream (a no-op on the CPU)."""
    return wp.ScopedStream(torch_stream(device)) if device.type == "cuda" else contextlib.nullcontext()


def wp_view(t: torch.Tensor, dtype=None, grad: torch.Tensor | None = None):
    """Zero-copy Warp view of a contiguous torch tensor (and of its gradient buffer, for Warp's tape)."""
    assert t.is_contiguous()
    kwargs = {} if grad is None else {"grad": grad, "requires_grad": True}
    return wp.from_torch(t, dtype=dtype, **kwargs) if dtype is not None else wp.from_torch(t, **kwargs)


class Buffers:
    """torch tensors with Warp views; with ``differentiable=True`` each float tensor gets a zeroed gradient
    buffer that the Warp views share, so that ``wp.Tape.backward`` accumulates into torch memory."""

    def __init__(self, device: torch.device, differentiable: bool):
        self.device, self.differentiable = device, differentiable
        self.t, self.grad, self.w = {}, {}, {}

    def add(self, name: str, shape, dtype=torch.float32, wp_dtype=None, fill=None):
        t = torch.empty(shape, dtype=dtype, device=self.device) if fill is None else torch.full(
            shape, fill, dtype=dtype, device=self.device)
        g = torch.zeros_like(t) if self.differentiable and dtype == torch.float32 else None
        self.t[name], self.grad[name] = t, g
        self.w[name] = wp_view(t, wp_dtype, g)
        return t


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
        # (B,) int32 index of each object's first face in ``faces`` (global face id = local + offset)
        self.face_offsets_host = [0] + list(torch.tensor([m.num_faces for m in meshes[:-1]]).cumsum(0).tolist())
        self.face_offsets = torch.tensor(self.face_offsets_host, dtype=torch.int32, device=device)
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

    def __init__(self, packed: PackedBatch, height: int, width: int, channels: int, differentiable: bool = False):
        self.packed, self.height, self.width, self.channels = packed, height, width, channels
        n = packed.batch * height * width
        V = packed.num_vertices
        self.num_pixels = n
        self.buffers = b = Buffers(packed.device, differentiable)
        self.vertices_cam = b.add("vertices_cam", (V, 3), wp_dtype=wp.vec3)
        self.vertices_px = b.add("vertices_px", (V, 3), wp_dtype=wp.vec3)
        self.depth_keys = b.add("depth_keys", (n,), dtype=torch.int64)
        self.face_id = b.add("face_id", (n,), dtype=torch.int32)
        self.bary = b.add("bary", (n, 3), wp_dtype=wp.vec3)
        self.depth = b.add("depth", (n,))
        self.features = b.add("features", (n, channels))
        self.points = b.add("points", (n, 3))
        self.w = b.w

    def launch(self, poses: wp.array, intrinsics: wp.array, vertex_features: wp.array, near: float, background: float):
        """Transform, rasterise, resolve and interpolate (features and object-frame points)."""
        p, w, dev = self.packed, self.w, wp_device(self.packed.device)
        wp.launch(project.transform_and_project, dim=p.num_vertices, device=dev,
                  inputs=[p.wp_vertices, p.wp_vertex_object, poses, intrinsics, w["vertices_cam"], w["vertices_px"]])
        # z-buffer keys are integers (no gradient): keep these two launches off the tape
        wp.launch(rasterize.clear_depth_keys, dim=self.num_pixels, device=dev, inputs=[w["depth_keys"]],
                  record_tape=False)
        wp.launch(rasterize.rasterize_faces, dim=p.num_faces, device=dev, record_tape=False,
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

    ``differentiable=True`` (training): every iteration gets its own render, gradient and normal-equation
    buffers, each with a gradient buffer, so that Warp's tape replays the adjoints against the values that
    iteration really used; :meth:`run_recorded` returns the tape.
    """

    def __init__(self, packed: PackedBatch, height: int, width: int, channels: int, iterations: int,
                 region: str, use_target_mask: bool, differentiable: bool = False):
        dev = packed.device
        B = packed.batch
        self.packed, self.height, self.width, self.channels = packed, height, width, channels
        self.iterations, self.region, self.use_target_mask = iterations, REGIONS[region], use_target_mask
        self.differentiable = differentiable
        per_iteration = iterations if differentiable else 1
        self.renders = [RenderBuffers(packed, height, width, channels, differentiable) for _ in range(per_iteration)]
        self.render = self.renders[0]
        n = self.render.num_pixels
        self.buffers = b = Buffers(dev, differentiable)
        self.target_in = b.add("target", (n, channels))
        self.target_mask_in = b.add("target_mask", (n if use_target_mask else 1,), dtype=torch.uint8, fill=1)
        self.vertex_features_in = b.add("vertex_features", (packed.num_vertices, channels))
        self.intrinsics_in = b.add("intrinsics", (B, 3, 3), wp_dtype=wp.mat33)
        self.damping_in = b.add("damping", (B,))
        self.history = torch.empty(iterations + 1, B, 4, 4, dtype=torch.float32, device=dev)
        self.history_grad = torch.zeros_like(self.history) if differentiable else None
        self.grad_u = [b.add(f"grad_u{i}", (n, channels)) for i in range(per_iteration)]
        self.grad_v = [b.add(f"grad_v{i}", (n, channels)) for i in range(per_iteration)]
        self.normal_eqs = torch.zeros(iterations, B, normal_eqs.NORMAL_EQ_SIZE, dtype=torch.float32, device=dev)
        self.normal_eqs_grad = torch.zeros_like(self.normal_eqs) if differentiable else None
        self.steps = torch.zeros(iterations, B, 6, dtype=torch.float32, device=dev)
        self.status = torch.zeros(iterations, B, dtype=torch.int32, device=dev)
        self.pixels_padded = int(math.ceil(height * width / BLOCK_DIM) * BLOCK_DIM)
        self.accumulate = normal_eqs.make_normal_equations_kernel(channels)
        self.graph = None

        def grad_of(g, i):
            return None if g is None else g[i]

        self.w = dict(b.w)
        self.w["history"] = [wp_view(self.history[i], wp.mat44, grad_of(self.history_grad, i))
                             for i in range(iterations + 1)]
        self.w["normal_eqs"] = [wp_view(self.normal_eqs[i], normal_eqs.vec29, grad_of(self.normal_eqs_grad, i))
                                for i in range(iterations)]
        self.w["steps"] = [wp_view(self.steps[i], wp.spatial_vector) for i in range(iterations)]
        self.w["status"] = [wp_view(self.status[i]) for i in range(iterations)]

    def zero_grads(self):
        for buffers in [self.buffers] + [r.buffers for r in self.renders]:
            for g in buffers.grad.values():
                if g is not None:
                    g.zero_()
        self.history_grad.zero_()
        self.normal_eqs_grad.zero_()

    def launch_iteration(self, i: int, settings: dict):
        k = i if self.differentiable else 0  # buffer set of this iteration
        w, r, dev = self.w, self.renders[k], wp_device(self.packed.device)
        pose = w["history"][i]
        r.launch(pose, w["intrinsics"], w["vertex_features"], settings["near"], 0.0)
        grad_u, grad_v = w[f"grad_u{k}"], w[f"grad_v{k}"]
        wp.launch(gradient.central_differences, dim=(r.num_pixels, self.channels), device=dev,
                  inputs=[r.w["features"], self.height, self.width, grad_u, grad_v])
        w["normal_eqs"][i].zero_()
        wp.launch(self.accumulate, dim=self.packed.batch * self.pixels_padded, block_dim=BLOCK_DIM, device=dev,
                  inputs=[r.w["face_id"], w["target_mask"], int(self.use_target_mask), self.region, r.w["points"],
                          r.w["features"], w["target"], grad_u, grad_v, pose, w["intrinsics"],
                          self.height, self.width, self.pixels_padded, w["normal_eqs"][i]])
        wp.launch(solve.solve_and_update, dim=self.packed.batch, device=dev,
                  inputs=[w["normal_eqs"][i], w["damping"], settings["min_pixels"], settings["max_rotation"],
                          settings["max_translation"], pose, w["history"][i + 1], w["steps"][i], w["status"][i]])

    def launch_all(self, settings: dict):
        for i in range(self.iterations):
            self.launch_iteration(i, settings)

    def run_recorded(self, settings: dict) -> wp.Tape:
        """Launch all iterations under a Warp tape (differentiable buffers only), on torch's stream."""
        assert self.differentiable
        tape = wp.Tape()
        device = self.packed.device
        with on_torch_stream(device), tape:
            self.launch_all(settings)
        return tape

    def backward(self, tape: wp.Tape):
        """Replay the adjoints; gradients land in the ``grad`` tensors (history_grad must be set first)."""
        device = self.packed.device
        with on_torch_stream(device):
            tape.backward()

    def run(self, settings: dict, use_graph: bool):
        device = self.packed.device
        if device.type != "cuda":
            self.launch_all(settings)
            return
        caller = torch_stream(device)
        if not use_graph:
            with on_torch_stream(device):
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
