"""Triangle meshes: loading (trimesh), validation, units. USD meshes: :func:`repose_warp.usd.load_usd_mesh`.

Units: vertices are metres after ``scale``; BOP/LineMOD meshes are in millimetres, load them with
``scale=0.001``. A :class:`Mesh` is immutable (frozen, read-only arrays): what a batch packed or a refiner
rendered stays what the mesh says; build a new mesh for new geometry.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field

import numpy as np

logger = logging.getLogger(__name__)

__all__ = ["Mesh", "load_mesh", "make_mesh"]


def _rebuild_mesh(vertices, faces, colors, name, host_cache):
    mesh = Mesh(vertices, faces, colors, name)
    mesh._device_cache.update(host_cache)
    return mesh


@dataclass(eq=False, frozen=True)
class Mesh:
    """A triangle mesh in its object frame (immutable: build one with :func:`make_mesh` or :func:`load_mesh`).

    Attributes:
        vertices: (N, 3) float32, metres, object frame (read-only).
        faces: (F, 3) int32 vertex indices, every face non-degenerate (read-only).
        colors: (N, 3) float32 RGB in [0, 1], or ``None`` when the source has no per-vertex colours.
        name: a label for logs and errors.
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None
    name: str = "mesh"
    _device_cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        # private read-only copies: an in-place write raises instead of silently diverging from packed copies
        for attr, dtype in (("vertices", np.float32), ("faces", np.int32), ("colors", np.float32)):
            value = getattr(self, attr)
            if value is not None:
                value = np.array(value, dtype=dtype, order="C", copy=True)
                value.flags.writeable = False
                object.__setattr__(self, attr, value)

    def __reduce__(self):
        # pickled (e.g. for a batch worker process) with its host arrays and its host-side cached values only:
        # device copies stay with the process that made them
        host = {k: v for k, v in self._device_cache.items() if isinstance(v, (float, int, np.ndarray))}
        return (_rebuild_mesh, (self.vertices, self.faces, self.colors, self.name, host))

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def diameter(self) -> float:
        """Largest distance between two vertices (metres), the LineMOD threshold's reference length."""
        if "diameter" not in self._device_cache:
            self._device_cache["diameter"] = _max_pairwise_distance(self.vertices)
        return self._device_cache["diameter"]

    @property
    def radius(self) -> float:
        """Largest distance of a vertex from the object frame's origin (metres)."""
        if "radius" not in self._device_cache:
            self._device_cache["radius"] = float(np.sqrt((self.vertices.astype(np.float64) ** 2).sum(1).max()))
        return self._device_cache["radius"]

    def vertices_on(self, device) -> "torch.Tensor":
        """(N, 3) float32 torch tensor of the vertices on ``device``, uploaded once and then cached."""
        import torch

        key = ("vertices", str(torch.device(device)))
        if key not in self._device_cache:
            self._device_cache[key] = torch.tensor(self.vertices, device=device)
        return self._device_cache[key]

    def cell_boxes(self, splits: int = 3) -> np.ndarray:
        """(C, 2, 3) float32 object-frame bounding boxes ``(lo, hi)`` (metres) of the vertices in each non-empty cell
        of the bounding box split ``splits`` times along each axis. Every vertex lies in one of them, so the
        projection of their corners bounds the mesh's image; 27 boxes follow a mesh more tightly than its one
        bounding box (the loop's pixel rectangles: :mod:`repose_warp.kernels.bounds`). Cached."""
        key = ("cell_boxes", int(splits))
        if key not in self._device_cache:
            v = self.vertices
            lo, extent = v.min(0), np.maximum(v.max(0) - v.min(0), 1e-12)
            cell = np.minimum(((v - lo) / extent * splits).astype(np.int64), splits - 1)
            index = (cell[:, 0] * splits + cell[:, 1]) * splits + cell[:, 2]
            self._device_cache[key] = np.stack([np.stack([v[index == k].min(0), v[index == k].max(0)])
                                                for k in np.unique(index)]).astype(np.float32)
        return self._device_cache[key]

    def normalized_coordinates(self) -> np.ndarray:
        """(N, 3) float32 vertex coordinates mapped into [0, 1] by the bounding box: a smooth texture."""
        lo = self.vertices.min(0)
        extent = np.maximum(self.vertices.max(0) - lo, 1e-12)
        return ((self.vertices - lo) / extent).astype(np.float32)


def _max_pairwise_distance(points: np.ndarray, chunk: int = 2048) -> float:
    """Exact diameter of a point set, max |p_i - p_j| (float64).

    A lower bound ``D`` from the extreme points along 256 directions prunes the set: a pair longer than ``D``
    needs both points farther than ``D - R`` from the centroid (``R``: the largest such distance); the rest is
    an exact blocked Gram-matrix search.
    """
    p = points.astype(np.float64)
    p = p - p.mean(0)
    dirs = np.random.default_rng(0).standard_normal((256, 3))
    proj = p @ dirs.T
    cand = p[np.unique(np.concatenate([proj.argmax(0), proj.argmin(0)]))]
    lower = float(np.sqrt(((cand[:, None] - cand[None]) ** 2).sum(-1).max()))
    radius = np.linalg.norm(p, axis=1)
    keep = np.unique(p[radius >= lower - radius.max() - 1e-12], axis=0)
    sq = (keep * keep).sum(1)
    best = lower * lower
    for s in range(0, len(keep), chunk):
        block = sq[s : s + chunk, None] + sq[None, :] - 2.0 * (keep[s : s + chunk] @ keep.T)
        best = max(best, float(block.max()))
    return float(np.sqrt(max(best, 0.0)))


def make_mesh(vertices, faces, colors=None, name: str = "mesh", scale: float = 1.0) -> Mesh:
    """Validate arrays and build a :class:`Mesh`.

    Args:
        vertices: (N, 3) real array (any float dtype), multiplied by ``scale`` to give metres.
        faces: (F, 3) integer array of vertex indices (triangles only).
        colors: optional (N, 3) or (N, 4) per-vertex colours, uint8 in [0, 255] or float in [0, 1].
        name: label used in errors and logs.
        scale: factor to metres (0.001 for millimetre meshes).

    Raises:
        ValueError: empty mesh, non-triangle faces, non-finite vertices, indices out of range, or no face
        left after dropping degenerate ones. Degenerate faces (repeated index or zero area) are dropped with a
        warning.
    """
    if isinstance(scale, bool) or not isinstance(scale, (int, float, np.integer, np.floating)):
        raise TypeError(f"scale: expected a number (factor to metres), got {type(scale).__name__} {scale!r}")
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"scale: must be a positive finite number, got {scale!r} (mesh {name})")
    vertices = np.asarray(vertices)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or vertices.shape[0] == 0:
        raise ValueError(f"{name}: vertices must be a non-empty (N, 3) array, got shape {vertices.shape}")
    if not np.issubdtype(vertices.dtype, np.number):
        raise ValueError(f"{name}: vertices must be numeric, got dtype {vertices.dtype}")
    if faces.size == 0:
        raise ValueError(f"{name}: the mesh has no faces")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"{name}: faces must be triangles, an (F, 3) array; got shape {faces.shape}")
    if not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"{name}: faces must be integer vertex indices, got dtype {faces.dtype}")
    vertices = vertices.astype(np.float64) * scale
    if not np.isfinite(vertices).all():
        bad = int((~np.isfinite(vertices)).any(1).sum())
        raise ValueError(f"{name}: {bad} vertices are NaN or infinite")
    with np.errstate(over="ignore"):
        too_large = ~np.isfinite(vertices.astype(np.float32))
    if too_large.any():
        raise ValueError(f"{name}: {int(too_large.any(1).sum())} vertices exceed float32's range (|x| > 3.4e38 "
                         f"after scale {scale}): check the units")
    if faces.min() < 0 or faces.max() >= vertices.shape[0]:
        raise ValueError(
            f"{name}: face indices must lie in [0, {vertices.shape[0] - 1}], found [{faces.min()}, {faces.max()}]"
        )
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    area2 = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    extent = float(np.ptp(vertices, axis=0).max()) or 1.0
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    degenerate = repeated | (area2 <= 1e-12 * extent * extent)
    if degenerate.any():
        logger.warning("%s: dropping %d degenerate face(s) of %d", name, int(degenerate.sum()), faces.shape[0])
        faces = faces[~degenerate]
        if faces.shape[0] == 0:
            raise ValueError(f"{name}: every face is degenerate")
    if colors is not None:
        colors = np.asarray(colors)
        if colors.ndim != 2 or colors.shape[0] != vertices.shape[0] or colors.shape[1] not in (3, 4):
            raise ValueError(f"{name}: colors must be (N, 3) or (N, 4) with N = {vertices.shape[0]}, got {colors.shape}")
        colors = colors[:, :3]
        colors = colors.astype(np.float32) / 255.0 if np.issubdtype(colors.dtype, np.integer) else colors.astype(np.float32)
    return Mesh(
        vertices=np.ascontiguousarray(vertices, dtype=np.float32),
        faces=np.ascontiguousarray(faces, dtype=np.int32),
        colors=None if colors is None else np.ascontiguousarray(colors, dtype=np.float32),
        name=name,
    )


def load_mesh(path: str | os.PathLike, scale: float = 1.0) -> Mesh:
    """Load a triangle mesh with trimesh (PLY, OBJ, STL, GLB, ...).

    Args:
        path: mesh file. Polygons are triangulated; a scene is flattened into one mesh.
        scale: factor from file units to metres (``0.001`` for BOP/LineMOD millimetre models).

    Returns:
        :class:`Mesh` with float32 vertices in metres, int32 faces and per-vertex colours when the file has
        them (BOP PLYs do).

    Raises:
        FileNotFoundError: no such file. ValueError: unreadable file or invalid geometry (see :func:`make_mesh`).
    """
    import trimesh

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"mesh file not found: {path}")
    name = os.path.basename(path)
    declared = _ply_element_counts(path) if path.lower().endswith(".ply") else {}
    quiet = logging.getLogger("trimesh")  # e.g. a texture image named by the file but absent: not needed here
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        loaded = trimesh.load(path, process=False, force="mesh")
    except Exception as exc:  # trimesh raises many types for bad files
        raise ValueError(f"{name}: could not read mesh: {exc}") from exc
    finally:
        quiet.setLevel(level)
    if not isinstance(loaded, trimesh.Trimesh):
        raise ValueError(f"{name}: file holds no triangle mesh (got {type(loaded).__name__})")
    # a file cut short can load without an error but with fewer elements than its header declares
    for element, got in (("vertex", len(loaded.vertices)), ("face", len(loaded.faces))):
        if element in declared and got < declared[element]:
            raise ValueError(f"{name}: the header declares {declared[element]} {element} elements but only {got} "
                             f"were read: the file is truncated or malformed")
    colors = None
    visual = getattr(loaded, "visual", None)
    if visual is not None and getattr(visual, "kind", None) == "vertex":
        vc = np.asarray(visual.vertex_colors)
        if vc.shape[0] == len(loaded.vertices):
            colors = vc
    return make_mesh(np.asarray(loaded.vertices), np.asarray(loaded.faces), colors, name=name, scale=scale)


def _ply_element_counts(path: str) -> dict:
    """``{element: count}`` from a PLY header (empty if the file is not a PLY; the loader reports that)."""
    counts = {}
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            return {}
        for _ in range(1000):
            line = f.readline()
            if not line or line.strip() == b"end_header":
                break
            parts = line.split()
            if len(parts) == 3 and parts[0] == b"element" and parts[2].isdigit():
                counts[parts[1].decode("ascii", "replace")] = int(parts[2])
    return counts
