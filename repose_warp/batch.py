"""``MeshBatch``: the B meshes of a batch packed on one device (a snapshot; the renderer's geometry input)."""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

from ._warp import wp_view
from .mesh import Mesh

__all__ = ["MeshBatch", "as_mesh_batch"]

def _on_device(mesh: Mesh, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """The mesh's vertices (N, 3) float32 and faces (F, 3) int32 on ``device``, uploaded once (cached with the
    immutable mesh), so that packing a new combination of known meshes is device work only."""
    key = ("packed", str(device))
    if key not in mesh._device_cache:
        mesh._device_cache[key] = (mesh.vertices_on(device), torch.from_numpy(mesh.faces.copy()).to(device))
    return mesh._device_cache[key]


def host_to_device(values, dtype, device: torch.device) -> torch.Tensor:
    """A small host list/array as a tensor on ``device``; to a GPU through pinned memory without blocking the
    host (a pageable copy would wait for the stream's earlier work)."""
    t = torch.as_tensor(values, dtype=dtype)
    if device.type != "cuda":
        return t.to(device)
    return t.pin_memory().to(device, non_blocking=True)


class MeshBatch:
    """B meshes concatenated on one device, as the kernels read them.

    The vertices and faces are copied at construction: the batch is an immutable snapshot (a :class:`Mesh` is
    itself read-only), so what was rendered is always what the batch holds. Build one per set of objects and
    reuse it; :class:`~repose_warp.Refiner` and :func:`~repose_warp.render` take it in place of a mesh list.

    Args:
        meshes: a :class:`Mesh` or a sequence of B meshes (the same mesh may appear several times).
        device: torch device of the packed tensors.

    Attributes:
        meshes: tuple of the B meshes, in batch order.
        vertices: (V, 3) float32, all objects' object-frame vertices (metres), concatenated.
        faces: (F, 3) int32 global vertex indices into ``vertices``.
        vertex_object / face_object: (V,) / (F,) int32 object index of each vertex / face.
        vertex_offsets / face_offsets_host: lists of B + 1 / B ints, each object's first vertex / face.
        face_offsets: (B,) int32 tensor of ``face_offsets_host`` on the device.
        boxes: (C, 2, 3) float32 object-frame boxes ``(lo, hi)`` (metres) bounding the vertices of each object
            (:meth:`Mesh.cell_boxes`), object after object; box_offsets: (B + 1,) int32 each object's first box.
    """

    def __init__(self, meshes, device="cpu"):
        meshes = [meshes] if isinstance(meshes, Mesh) else list(meshes)
        if not meshes:
            raise ValueError("meshes: empty list")
        for k, m in enumerate(meshes):
            if not isinstance(m, Mesh):
                raise ValueError(f"meshes[{k}]: expected a repose_warp.Mesh, got {type(m).__name__}")
        self.meshes = tuple(meshes)
        from ._checks import resolve_device

        self.device = device = resolve_device(device)
        counts = [m.num_vertices for m in meshes]
        face_counts = [m.num_faces for m in meshes]
        self.vertex_offsets = [0]
        for c in counts:
            self.vertex_offsets.append(self.vertex_offsets[-1] + c)
        self.face_offsets_host = [0]
        for c in face_counts[:-1]:
            self.face_offsets_host.append(self.face_offsets_host[-1] + c)
        # packed on the device from per-mesh device copies (new tensors: the batch owns its snapshot)
        copies = [_on_device(m, device) for m in meshes]
        self.vertices = torch.cat([v for v, _ in copies]).contiguous()
        self.faces = torch.cat([f + off for (_, f), off in zip(copies, self.vertex_offsets[:-1])]).contiguous()
        index = torch.arange(len(meshes), dtype=torch.int32, device=device)
        self.vertex_object = torch.repeat_interleave(index, host_to_device(counts, torch.int64, device),
                                                     output_size=self.vertex_offsets[-1])
        self.face_object = torch.repeat_interleave(index, host_to_device(face_counts, torch.int64, device),
                                                   output_size=sum(face_counts))
        self.face_offsets = host_to_device(self.face_offsets_host, torch.int32, device)
        self.vertex_offsets_device = host_to_device(self.vertex_offsets, torch.int32, device)
        boxes = [m.cell_boxes() for m in meshes]
        self.box_offsets_host = [0]
        for bx in boxes:
            self.box_offsets_host.append(self.box_offsets_host[-1] + len(bx))
        self.boxes = host_to_device(np.concatenate(boxes), torch.float32, device)
        self.box_offsets = host_to_device(self.box_offsets_host, torch.int32, device)
        self.wp_vertices = wp_view(self.vertices, wp.vec3)
        self.wp_vertices_2d = wp_view(self.vertices)
        self.wp_faces = wp_view(self.faces, wp.vec3i)
        self.wp_vertex_object = wp_view(self.vertex_object)
        self.wp_boxes = wp_view(self.boxes.view(-1, 3), wp.vec3)
        self.wp_box_offsets = wp_view(self.box_offsets)
        self.wp_vertex_offsets = wp_view(self.vertex_offsets_device)
        self.wp_face_object = wp_view(self.face_object)

    @property
    def batch(self) -> int:
        """Number of objects B."""
        return len(self.meshes)

    @property
    def num_vertices(self) -> int:
        return self.vertex_offsets[-1]

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    def __len__(self) -> int:
        return len(self.meshes)

    def __repr__(self) -> str:
        names = ", ".join(m.name for m in self.meshes[:4]) + (", ..." if len(self.meshes) > 4 else "")
        return f"MeshBatch({self.batch} objects [{names}], {self.num_vertices} vertices, {self.num_faces} faces, {self.device})"

    def same_meshes(self, meshes) -> bool:
        """True if ``meshes`` (a Mesh or a list) are this batch's meshes, object for object."""
        meshes = [meshes] * self.batch if isinstance(meshes, Mesh) else list(meshes)
        if len(meshes) == 1 and self.batch > 1:
            meshes = meshes * self.batch
        return len(meshes) == self.batch and all(a is b for a, b in zip(meshes, self.meshes))


def as_mesh_batch(meshes, batch: int, device, cache: dict | None = None) -> MeshBatch:
    """``meshes`` (a MeshBatch, a Mesh or a list of 1 or B meshes) as a MeshBatch of ``batch`` objects on
    ``device``; ``cache`` (a dict owned by the caller) keeps built batches keyed by the mesh objects."""
    from . import _checks

    if isinstance(meshes, MeshBatch):
        if meshes.batch != batch:
            raise ValueError(f"meshes: a MeshBatch of {meshes.batch} objects for a batch of {batch} poses")
        if meshes.device != device:
            raise ValueError(f"meshes: MeshBatch is on {meshes.device}, expected {device}")
        return meshes
    meshes = _checks.as_mesh_list(meshes, batch)
    if cache is None:
        return MeshBatch(meshes, device)
    key = (tuple(meshes), str(device))  # the key holds the meshes: their ids cannot be reused while cached
    hit = cache.get(key)
    if hit is None:
        hit = cache[key] = MeshBatch(meshes, device)
        while len(cache) > 16:
            cache.pop(next(iter(cache)))
    return hit
