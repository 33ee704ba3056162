"""Levenberg-Marquardt settings and the reduced normal equations, on the torch side.

* :data:`REGIONS` - the public table of pixel rules (which pixels enter the normal equations); the demo, the
  training options and the docs all read it.
* :class:`LMOptions` - every option of the refinement loop, with its default, in one frozen dataclass (also the
  key of a captured CUDA graph).
* :func:`unpack_normal_equations` - the per-object vectors the reduction kernel writes, as ``H``, ``g``,
  cost and pixel count (the layout constants live in :mod:`repose_warp.kernels.normal_eqs`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple

import torch

from .kernels import normal_eqs as _neq

__all__ = ["Region", "REGIONS", "LMOptions", "NormalEquations", "unpack_normal_equations"]


class Region(NamedTuple):
    """A pixel rule: its kernel code and what it selects."""

    code: int
    description: str


REGIONS: dict[str, Region] = {
    "interior": Region(int(_neq.REGION_INTERIOR), "pixels whose 5-point stencil lies inside the rendered mask "
                                                  "(default; converges on exact features)"),
    "mask": Region(int(_neq.REGION_MASK), "every pixel of the rendered mask (the paper's wording)"),
    "mask_ring": Region(int(_neq.REGION_MASK_RING), "the rendered mask and its 1-px ring (the published code)"),
}


def region_help() -> str:
    """One line per region rule, for ``--help`` texts."""
    return "; ".join(f"'{name}': {r.description}" for name, r in REGIONS.items())


def _number(name: str, value, integer: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (integer and not isinstance(value, int)):
        kind = "an int" if integer else "a number"
        raise TypeError(f"{name}: expected {kind}, got {type(value).__name__} {value!r}")
    return float(value)


@dataclass(frozen=True)
class LMOptions:
    """Options of the refinement loop (defaults in one place; frozen, hashable).

    Attributes:
        iterations: LM iterations (int >= 1).
        damping: default Marquardt factor ``lambda >= 0`` of ``(H + lambda diag(H)) xi = g`` (a call may pass a
            per-object tensor instead).
        region: pixel rule, a key of :data:`REGIONS`.
        max_rotation: trust region on each step's rotation, radians (> 0).
        max_translation: trust region on each step's translation, as a fraction of the object's depth (> 0).
        min_pixels: objects with fewer selected pixels keep their pose (>= 0).
        near: near plane of the renderer, metres (finite, > 0).

    Raises:
        TypeError / ValueError naming the field, for a wrong type or value.
    """

    iterations: int = 5
    damping: float = 1e-3
    region: str = "interior"
    max_rotation: float = 0.2
    max_translation: float = 0.03
    min_pixels: float = 16
    near: float = 0.01

    def __post_init__(self):
        if isinstance(self.iterations, bool) or not isinstance(self.iterations, int):
            raise TypeError(f"iterations: expected an int >= 1, got {type(self.iterations).__name__} {self.iterations!r}")
        if self.iterations < 1:
            raise ValueError(f"iterations: expected an int >= 1, got {self.iterations!r}")
        if not isinstance(self.region, str) or self.region not in REGIONS:
            raise ValueError(f"region: expected one of {sorted(REGIONS)}, got {self.region!r}")
        damping = _number("damping", self.damping)
        if not (0 <= damping < math.inf):
            raise ValueError(f"damping: must be finite and >= 0, got {self.damping!r}")
        for name in ("max_rotation", "max_translation", "near"):
            value = _number(name, getattr(self, name))
            if not (0 < value < math.inf):
                raise ValueError(f"{name}: must be a positive finite number, got {getattr(self, name)!r}")
        min_pixels = _number("min_pixels", self.min_pixels)
        if not (0 <= min_pixels < math.inf):
            raise ValueError(f"min_pixels: must be a finite number >= 0, got {self.min_pixels!r}")

    @property
    def region_code(self) -> int:
        return REGIONS[self.region].code

    def replace(self, **changes) -> "LMOptions":
        """A copy with ``changes`` applied (validated)."""
        return dataclasses.replace(self, **changes)

    def graph_key(self) -> tuple:
        """What a captured loop depends on (``damping`` is an input buffer, not part of the graph)."""
        return (self.iterations, self.region, float(self.max_rotation), float(self.max_translation),
                float(self.min_pixels), float(self.near))


class NormalEquations(NamedTuple):
    """Reduced normal equations of B objects (float64): ``H`` (B, 6, 6), ``g`` (B, 6), ``cost`` (B,) the sum of
    squared residuals, ``count`` (B,) int64 selected pixels."""

    H: torch.Tensor
    g: torch.Tensor
    cost: torch.Tensor
    count: torch.Tensor


def unpack_normal_equations(neq: torch.Tensor) -> NormalEquations:
    """(..., NORMAL_EQ_SIZE) reduced vectors -> :class:`NormalEquations` with a leading (...) batch shape."""
    n = neq.detach().double()
    g0, c, k = int(_neq.GRADIENT_OFFSET), int(_neq.COST_INDEX), int(_neq.COUNT_INDEX)
    iu = torch.triu_indices(6, 6, device=n.device)
    H = n.new_zeros(*n.shape[:-1], 6, 6)
    H[..., iu[0], iu[1]] = n[..., : int(_neq.HESSIAN_SIZE)]
    H = H + torch.triu(H, 1).transpose(-1, -2)
    return NormalEquations(H=H, g=n[..., g0 : g0 + 6], cost=n[..., c], count=n[..., k].round().long())


def residual_and_count(neq: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean squared residual over the selected pixels, pixel count) from the reduced vectors, float32 / int64."""
    count = neq[..., int(_neq.COUNT_INDEX)]
    return neq[..., int(_neq.COST_INDEX)] / count.clamp(min=1), count.round().to(torch.int64)
