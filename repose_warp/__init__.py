"""repose-warp: fast, learned 6D object pose refinement (RePOSE) on NVIDIA Warp and PyTorch.

Conventions (metres; OpenCV camera x right, y down, z forward; pixel centre of the top-left pixel at (0, 0);
poses are 4x4 object-to-camera transforms ``X_cam = R X_obj + t``; images row-major, channels last).

Public surface: :func:`load_mesh`, :func:`load_usd_mesh`, :func:`make_mesh`, :class:`Mesh`,
:func:`render`, :func:`refine`, and the helpers in :mod:`repose_warp.geometry`.
"""

import importlib.util as _ilu
import os as _os
import sys as _sys


def _map_source_kernels():
    """Make ``repose_warp.kernels`` importable from a source checkout.

    Installed (editable or not), setuptools maps the top-level ``kernels/`` folder to ``repose_warp.kernels``.
    When this package is imported straight from the repository root (tests, examples), the source folder
    shadows the installed one and the mapping is not seen, so the sibling folder is registered by hand.
    """
    if _ilu.find_spec(__name__ + ".kernels") is not None:
        return
    folder = _os.path.join(_os.path.dirname(_os.path.dirname(_os.path.abspath(__file__))), "kernels")
    init = _os.path.join(folder, "__init__.py")
    if not _os.path.isfile(init):
        raise ImportError("repose_warp.kernels not found: reinstall repose-warp")
    spec = _ilu.spec_from_file_location(__name__ + ".kernels", init, submodule_search_locations=[folder])
    module = _ilu.module_from_spec(spec)
    _sys.modules[spec.name] = module
    spec.loader.exec_module(module)


_map_source_kernels()

from . import geometry  # noqa: E402
from .mesh import Mesh, load_mesh, load_usd_mesh, make_mesh  # noqa: E402
from .refine import (  # noqa: E402
    STEP_CLIPPED, STEP_EMPTY, STEP_OK, STEP_SINGULAR, Linearization, RefineResult, linearize, refine,
)
from .render import RenderResult, interpolate_features, render  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "Mesh", "load_mesh", "load_usd_mesh", "make_mesh", "render", "RenderResult", "refine", "RefineResult",
    "linearize", "Linearization", "interpolate_features",
    "STEP_OK", "STEP_EMPTY", "STEP_SINGULAR", "STEP_CLIPPED", "geometry",
]
