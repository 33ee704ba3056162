"""repose-warp: fast, learned 6D object pose refinement (RePOSE) on NVIDIA Warp and PyTorch.

Conventions (metres; OpenCV camera x right, y down, z forward; pixel centre of the top-left pixel at (0, 0);
poses are 4x4 object-to-camera transforms ``X_cam = R X_obj + t``; images row-major, channels last).

Public surface, in pipeline order:

* meshes: :func:`load_mesh`, :func:`make_mesh`, :class:`Mesh`, :func:`load_usd_mesh`; :class:`MeshBatch` packs B
  meshes on a device;
* rendering: :func:`render` -> :class:`RenderResult`, :func:`interpolate_features`;
* refinement: :class:`LMOptions`, :data:`REGIONS`, :class:`Refiner` (persistent buffers, CUDA graph),
  :func:`refine` (one-call wrapper) -> :class:`RefineResult`, :func:`linearize` -> :class:`Linearization`;
* helpers: :mod:`repose_warp.geometry` (SE(3), cameras, crops, pose sampling), :mod:`repose_warp.metrics`,
  :mod:`repose_warp.usd` (scenes in and out); learned parts in :mod:`repose_warp.models`, training in
  :mod:`repose_warp.training`.

Warp's own messages are hidden during repose-warp's calls unless :func:`set_verbose` or ``REPOSE_WARP_VERBOSE=1``.
"""

from . import geometry
from ._warp import set_verbose
from .batch import MeshBatch
from .lm import REGIONS, LMOptions
from .mesh import Mesh, load_mesh, make_mesh
from .refine import linearize, refine
from .refiner import (
    STEP_CLIPPED, STEP_EMPTY, STEP_OK, STEP_SINGULAR, Linearization, Refiner, RefineResult,
)
from .render import RenderResult, interpolate_features, render
from .usd import load_usd_mesh  # pxr is imported on first use


__version__ = "0.2.0"

__all__ = [
    "Mesh", "load_mesh", "load_usd_mesh", "make_mesh", "MeshBatch", "render", "RenderResult",
    "interpolate_features", "LMOptions", "REGIONS", "Refiner", "refine", "RefineResult", "linearize",
    "Linearization", "STEP_OK", "STEP_EMPTY", "STEP_SINGULAR", "STEP_CLIPPED", "geometry", "set_verbose",
]
