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

from .kernels import robust as _robust

__all__ = ["Region", "REGIONS", "ROBUST_LOSSES", "PYRAMID_SPLITS", "LMOptions", "LevelRule", "NormalEquations",
           "unpack_normal_equations", "pyramid_levels"]


class Region(NamedTuple):
    """A pixel rule: its kernel code and what it selects."""

    code: int
    description: str


REGIONS: dict[str, Region] = {
    "auto": Region(-1, "pyramid: 'mask_ring' on the coarser levels, 'interior' (Tukey weights) on the finest; "
                       "one level: 'interior' with a target mask, 'mask_ring' without (the default: measured best)"),
    "interior": Region(int(_neq.REGION_INTERIOR), "pixels whose 5-point stencil lies inside the rendered mask and "
                                                  "on one surface (see max_stencil_gap)"),
    "mask": Region(int(_neq.REGION_MASK), "every pixel of the rendered mask (the paper's wording)"),
    "mask_ring": Region(int(_neq.REGION_MASK_RING), "the rendered mask and its 1-px ring (the published code)"),
}


ROBUST_LOSSES: dict[str, int] = {"none": int(_robust.ROBUST_NONE), "huber": int(_robust.ROBUST_HUBER),
                                 "cauchy": int(_robust.ROBUST_CAUCHY), "tukey": int(_robust.ROBUST_TUKEY)}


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
        iterations: LM iterations in all (int >= 1), split over the ``pyramid`` levels.
        damping: initial Marquardt factor ``lambda >= 0`` of ``(H + lambda diag(H)) xi = g`` (a call may pass
            a per-object tensor instead; with ``step_control`` it then adapts per object).
        region: pixel rule, a key of :data:`REGIONS`. ``"auto"`` (the default) on a pyramid: ``"mask_ring"`` on the
            coarse levels (the silhouette's residuals pull the pose into the basin), ``"interior"`` on the
            finest (the texture's interior then aligns exactly; see ``finest_region``); on a single level:
            ``"interior"`` with a target mask, whose pixels are then clean object pixels, ``"mask_ring"``
            without, where the silhouette's ring must do the matching. Measured: BENCHMARKS.md, "Robust loop".
        robust: M-estimator on each pixel's residual norm on every level but the finest of a pyramid (see
            ``finest_robust``), a key of :data:`ROBUST_LOSSES` ("none": plain least squares, the default); see
            :mod:`repose_warp.kernels.robust`. Measured on exact features (BENCHMARKS.md, "Robust loop"), on
            levels that see the silhouette every estimator lost to plain least squares: the largest residuals
            there are the silhouette's, which is what moves the pose.
        robust_scale: its scale ``s`` in feature units (residual norms well below it count as plain least
            squares).
        step_control: Levenberg-Marquardt step acceptance: a step is taken only where it lowers the object's
            mean robust cost; a rejected step keeps the pose and multiplies the damping by ``damping_factor``,
            an accepted one divides it. False: every step is taken (plain damped Gauss-Newton).
        damping_factor: the factor of ``step_control`` (> 1).
        pyramid: image scale factors of the coarse-to-fine levels, coarsest first and ending with 1 (default
            ``(8, 4, 2, 1)``, the measured best): each level refines against the average-pooled feature map (and
            mask) at scaled intrinsics; the iterations are split by ``pyramid_split`` (:func:`pyramid_levels`);
            levels whose image would be under 16 pixels are skipped.
        pyramid_split: how the iterations are shared out over the levels (:func:`pyramid_levels`):
            ``"finest_half"`` (the default: half of them, rounded up, on the finest level; 10 iterations over
            (8, 4, 2, 1): 1, 2, 2, 5), ``"finest_double"`` (the finest level gets twice the share of each coarser
            one: 2, 2, 2, 4) or ``"even"``. With the finest level's own rule (``finest_region``) half on the
            finest level measured best (BENCHMARKS.md, "Robust loop").
        coarse_gain: the proposed step's rotation and its translation across the line of sight to the object
            are multiplied by this on every level but the finest (before the trust region clips it; > 0; 1: the
            plain LM step; default 3, measured with both of those splits; see ``coarse_gain_depth``), where the
            pixel rule includes the silhouette (``"mask_ring"``, ``"mask"``; ``"auto"``'s coarse levels).
            Far from the optimum a Gauss-Newton step on silhouette residuals undershoots (a pixel's residual
            stops growing once the edge has passed it, the linear model does not), so coarse levels crawl; step
            control rejects a lengthened step that overshoots, and from a level's first rejection on its steps
            are plain (``RefineResult.gained`` says which steps were lengthened). The finest level keeps the
            plain step (its precision), and so does ``"interior"`` (no silhouette residuals: its steps do not
            undershoot, and lengthening them was measured to hurt).
        coarse_gain_depth: the factor of the same steps' translation along the line of sight to the object (the
            ray through its origin; > 0, capped at ``coarse_gain``; None, the default: ``coarse_gain``, the whole
            step lengthened alike; see :attr:`depth_gain`). A coarse image barely shows depth (a 3% change of
            scale moves the edges of a 16-pixel-wide silhouette by a quarter of a pixel): traced, a depth step
            lengthened 3 times hit the trust region, and the finest level then crawled back from the depth
            error. Measured (BENCHMARKS.md, "Depth steps on the coarse levels"): 1 or 2 helped the harder
            starts (1 most) and cost some of the LineMOD-like starts with a target mask, so the default is
            unchanged.
        max_stencil_gap: the ``"interior"`` rule's one-surface test, in pixel footprints (the pixel's camera depth
            over the focal length ``fx``; > 0, ``math.inf``: off): a pixel is selected only where its four
            stencil neighbours' surface points lie within this distance of its own. Farther, the stencil straddles
            a self-occlusion edge (a cup's handle in front of its body), whose central difference is a jump
            between two surfaces rather than a gradient: such pixels inflated ``H`` and shortened every step, and
            the finest level crawled (traced: 4-6 mm of depth per iteration). 3 (the default) still keeps
            surfaces seen at up to about 70 degrees from head-on. Measured: BENCHMARKS.md, "One surface per
            stencil".
        max_rotation: trust region on each step's rotation, radians (> 0).
        max_translation: trust region on each step's translation, as a fraction of the object's depth (> 0).
        min_pixels: objects with fewer selected (or informative) pixels keep their pose (>= 0).
        min_gradient: an interior pixel (its stencil away from the silhouette) is informative when its image
            gradient norm (all channels, feature units per pixel) exceeds this; fewer than ``min_pixels`` of them
            (a featureless texture, whatever its silhouette) is ``STEP_SINGULAR``.
        min_rcond: smallest squared Cholesky pivot of the undamped Jacobi-scaled ``H`` (unit diagonal) below which
            the system counts as ill-conditioned (``STEP_SINGULAR``); 0 disables the check.
        converge_rotation / converge_translation: an object has converged when its last proposed step is below
            these (radians; fraction of the depth), or its last accepted step changed the cost by less than
            ``converge_cost`` (relative).
        border: the image gradient at the image border: ``"replicate"`` (the border pixel repeats; a crop's edge
            is not the object's) or ``"zero"`` (zero padding, the published code's rule).
        near: near plane of the renderer, metres (finite, > 0).
        finest_region: pixel rule of the finest level of a pyramid (more than one level): ``"auto"`` (the
            default): ``"interior"`` where ``region`` is ``"auto"``, otherwise ``region``; ``"same"``: ``region``
            as resolved for a single level; or a key of :data:`REGIONS` other than ``"auto"``. A single-level
            loop (``pyramid=(1,)``) and :meth:`Refiner.linearize` use ``region``.
        finest_robust: M-estimator of that level: ``"auto"`` (the default): ``"tukey"`` where ``finest_region``
            ``"auto"`` chose ``"interior"`` (pixels whose texture disagrees by more than
            ``finest_robust_scale`` stop counting: the silhouette's misfit once the coarse levels have matched
            it, an occluder), otherwise ``robust``; ``"same"``: ``robust``; or a key of :data:`ROBUST_LOSSES`.
        finest_robust_scale: the scale of ``finest_robust`` where it applies (> 0, feature units).

    Raises:
        TypeError / ValueError naming the field, for a wrong type or value.
    """

    iterations: int = 5
    damping: float = 1e-3
    region: str = "auto"
    robust: str = "none"
    robust_scale: float = 0.1
    step_control: bool = True
    damping_factor: float = 10.0
    pyramid: tuple = (8, 4, 2, 1)
    pyramid_split: str = "finest_half"
    coarse_gain: float = 3.0
    coarse_gain_depth: float | None = None
    max_stencil_gap: float = 3.0
    max_rotation: float = 0.2
    max_translation: float = 0.03
    min_pixels: float = 16
    min_gradient: float = 1e-4
    min_rcond: float = 1e-10
    converge_rotation: float = 1e-3
    converge_translation: float = 1e-3
    converge_cost: float = 1e-4
    border: str = "replicate"
    near: float = 0.01
    finest_region: str = "auto"
    finest_robust: str = "auto"
    finest_robust_scale: float = 0.3

    def __post_init__(self):
        if isinstance(self.iterations, bool) or not isinstance(self.iterations, int):
            raise TypeError(f"iterations: expected an int >= 1, got {type(self.iterations).__name__} {self.iterations!r}")
        if self.iterations < 1:
            raise ValueError(f"iterations: expected an int >= 1, got {self.iterations!r}")
        if not isinstance(self.region, str) or self.region not in REGIONS:
            raise ValueError(f"region: expected one of {sorted(REGIONS)}, got {self.region!r}")
        if not isinstance(self.robust, str) or self.robust not in ROBUST_LOSSES:
            raise ValueError(f"robust: expected one of {sorted(ROBUST_LOSSES)}, got {self.robust!r}")
        if not isinstance(self.finest_region, str) or self.finest_region not in FINEST_REGIONS:
            raise ValueError(f"finest_region: expected one of {list(FINEST_REGIONS)}, got {self.finest_region!r}")
        if not isinstance(self.finest_robust, str) or self.finest_robust not in FINEST_ROBUST:
            raise ValueError(f"finest_robust: expected one of {list(FINEST_ROBUST)}, got {self.finest_robust!r}")
        if not (0 < _number("finest_robust_scale", self.finest_robust_scale) < math.inf):
            raise ValueError(f"finest_robust_scale: must be a positive finite number, got {self.finest_robust_scale!r}")
        if self.border not in ("replicate", "zero"):
            raise ValueError(f"border: expected 'replicate' or 'zero', got {self.border!r}")
        if not isinstance(self.step_control, bool):
            raise TypeError(f"step_control: expected a bool, got {type(self.step_control).__name__}")
        damping = _number("damping", self.damping)
        if not (0 <= damping < math.inf):
            raise ValueError(f"damping: must be finite and >= 0, got {self.damping!r}")
        for name in ("max_rotation", "max_translation", "near", "robust_scale", "converge_rotation",
                     "converge_translation", "converge_cost", "coarse_gain"):
            value = _number(name, getattr(self, name))
            if not (0 < value < math.inf):
                raise ValueError(f"{name}: must be a positive finite number, got {getattr(self, name)!r}")
        if not (0 < _number("max_stencil_gap", self.max_stencil_gap)):  # NaN fails too; inf: the test is off
            raise ValueError(f"max_stencil_gap: must be a positive number (inf: off), got {self.max_stencil_gap!r}")
        depth_gain = self.coarse_gain_depth
        if depth_gain is not None and not (0 < _number("coarse_gain_depth", depth_gain) < math.inf):
            raise ValueError(f"coarse_gain_depth: must be None or a positive finite number, got {depth_gain!r}")
        if self.pyramid_split not in PYRAMID_SPLITS:
            raise ValueError(f"pyramid_split: expected one of {list(PYRAMID_SPLITS)}, got {self.pyramid_split!r}")
        if not (1 < _number("damping_factor", self.damping_factor) < math.inf):
            raise ValueError(f"damping_factor: must be a finite number > 1, got {self.damping_factor!r}")
        for name in ("min_pixels", "min_gradient", "min_rcond"):
            value = _number(name, getattr(self, name))
            if not (0 <= value < math.inf):
                raise ValueError(f"{name}: must be a finite number >= 0, got {getattr(self, name)!r}")
        pyramid = self.pyramid
        if isinstance(pyramid, list):
            object.__setattr__(self, "pyramid", tuple(pyramid))
            pyramid = self.pyramid
        if (not isinstance(pyramid, tuple) or not pyramid or pyramid[-1] != 1
                or any(isinstance(f, bool) or not isinstance(f, int) or f < 1 for f in pyramid)
                or any(a <= b for a, b in zip(pyramid, pyramid[1:]))):
            raise ValueError(f"pyramid: expected decreasing integer scale factors ending with 1, e.g. (4, 2, 1); "
                             f"got {self.pyramid!r}")

    @property
    def depth_gain(self) -> float:
        """The factor a lengthened coarse step's depth part takes: ``coarse_gain`` where ``coarse_gain_depth`` is
        None, else ``min(coarse_gain_depth, coarse_gain)``."""
        if self.coarse_gain_depth is None:
            return float(self.coarse_gain)
        return min(float(self.coarse_gain_depth), float(self.coarse_gain))

    def resolved_region(self, use_target_mask: bool) -> str:
        """``region`` on a single level (``"auto"``: ``"interior"`` with a target mask, ``"mask_ring"`` without)."""
        if self.region != "auto":
            return self.region
        return "interior" if use_target_mask else "mask_ring"

    def level_rule(self, use_target_mask: bool, position: str = "single") -> "LevelRule":
        """The pixel rule and M-estimator of one level. ``position``: ``"single"`` (a loop of one level),
        ``"coarse"`` (a pyramid level above the finest) or ``"finest"`` (the finest level of a pyramid).

        ``region="auto"`` resolves to ``"mask_ring"`` on coarse levels, to ``finest_region`` (``"auto"``:
        ``"interior"``) on the finest one, and on a single level to ``"interior"`` with a target mask,
        ``"mask_ring"`` without. The finest level weighs its pixels by ``finest_robust`` (``"auto"``: Tukey where
        ``"auto"`` chose its interior rule, otherwise ``robust``); every other level by ``robust``."""
        if position not in ("single", "coarse", "finest"):
            raise ValueError(f"position: expected 'single', 'coarse' or 'finest', got {position!r}")
        plain = (self.robust, float(self.robust_scale))
        if position == "single":
            return LevelRule(self.resolved_region(use_target_mask), *plain)
        if position == "coarse":
            return LevelRule("mask_ring" if self.region == "auto" else self.region, *plain)
        switched = self.region == "auto" and self.finest_region == "auto"  # the finest level: the texture
        if switched:
            region = "interior"
        elif self.finest_region in ("auto", "same"):
            region = self.resolved_region(use_target_mask)
        else:
            region = self.finest_region
        if self.finest_robust == "same" or (self.finest_robust == "auto" and not switched):
            return LevelRule(region, *plain)
        robust = "tukey" if self.finest_robust == "auto" else self.finest_robust
        return LevelRule(region, robust, float(self.finest_robust_scale))

    def replace(self, **changes) -> "LMOptions":
        """A copy with ``changes`` applied (validated)."""
        return dataclasses.replace(self, **changes)

    def graph_key(self) -> tuple:
        """What a captured loop depends on (``damping`` is an input buffer, not part of the graph); computed once
        per instance (it is frozen), since :func:`~repose_warp.refine` asks for it on every call."""
        key = self.__dict__.get("_graph_key")
        if key is None:
            key = tuple(getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "damping")
            object.__setattr__(self, "_graph_key", key)
        return key

    def parse_overrides(self, items) -> dict:
        """``{field: value}`` from ``"FIELD=VALUE"`` strings (command lines' ``--set``), each value read as the
        type of this instance's field (tuples: comma-separated ints, booleans: 1/true/yes or 0/false/no).
        Raises ValueError naming the item for an unknown field or an unreadable value."""
        names = {f.name for f in dataclasses.fields(self)}
        out = {}
        for item in items:
            key, sep, value = str(item).partition("=")
            key = key.strip()
            if not sep or key not in names:
                raise ValueError(f"--set {item!r}: expected FIELD=VALUE with FIELD one of {sorted(names)}")
            current = getattr(self, key)
            try:
                if isinstance(current, bool):
                    low = value.strip().lower()
                    if low not in ("1", "true", "yes", "0", "false", "no"):
                        raise ValueError(value)
                    out[key] = low in ("1", "true", "yes")
                elif isinstance(current, tuple):
                    out[key] = tuple(int(v) for v in value.split(","))
                elif current is None:  # an optional number
                    out[key] = None if value.strip().lower() == "none" else float(value)
                else:
                    out[key] = type(current)(value)
            except ValueError:
                raise ValueError(f"--set {item!r}: {value!r} is not a valid {type(current).__name__} "
                                 f"(like {current!r})") from None
        return out

    @classmethod
    def published(cls, **changes) -> "LMOptions":
        """The published code's loop, for ablations: plain damped Gauss-Newton steps (no step control, plain least
        squares, no pyramid) over the mask and its ring."""
        return cls(**{**dict(region="mask_ring", robust="none", step_control=False, pyramid=(1,), border="zero",
                             coarse_gain=1.0, finest_region="same", finest_robust="same"), **changes})


FINEST_REGIONS = ("auto", "same") + tuple(k for k in REGIONS if k != "auto")
FINEST_ROBUST = ("auto", "same") + tuple(ROBUST_LOSSES)


class LevelRule(NamedTuple):
    """Which pixels one pyramid level uses and how it weighs them (:meth:`LMOptions.level_rule`)."""

    region: str
    robust: str
    robust_scale: float

    @property
    def region_code(self) -> int:
        return REGIONS[self.region].code

    @property
    def robust_code(self) -> int:
        return ROBUST_LOSSES[self.robust]

    @property
    def silhouette(self) -> bool:
        """The rule includes the silhouette's pixels (every rule but ``"interior"``)."""
        return self.region != "interior"


PYRAMID_SPLITS = ("finest_half", "finest_double", "even")


def pyramid_levels(iterations: int, pyramid: tuple, split: str = "finest_half") -> list[tuple[int, int]]:
    """``[(factor, iterations), ...]`` coarsest first. ``split`` says how the iterations are shared out:
    ``"finest_half"``: the finest level gets half of them (rounded up), the coarser levels share the rest
    evenly; ``"finest_double"``: the finest level gets twice the share of each coarser level (10 over four
    levels: 2, 2, 2, 4); ``"even"``: the same share for every level. Remainders go to the finer levels; levels
    left without an iteration are dropped, coarsest first."""
    if split not in PYRAMID_SPLITS:
        raise ValueError(f"split: expected one of {list(PYRAMID_SPLITS)}, got {split!r}")
    n = len(pyramid)
    if n == 1:
        return [(pyramid[0], iterations)]
    if split == "finest_half":
        finest = (iterations + 1) // 2
        base, extra = divmod(iterations - finest, n - 1)
        counts = [base + (1 if k >= n - 1 - extra else 0) for k in range(n - 1)] + [finest]
    else:
        weights = [1] * (n - 1) + [2 if split == "finest_double" else 1]
        unit, extra = divmod(iterations, sum(weights))
        counts = [unit * w for w in weights]
        for k in range(extra):  # the remainder one by one, finest level first
            counts[n - 1 - k % n] += 1
    return [(f, t) for f, t in zip(pyramid, counts) if t > 0]


class NormalEquations(NamedTuple):
    """Reduced normal equations of B objects (float64): ``H`` (B, 6, 6), ``g`` (B, 6), ``cost`` (B,) the sum of
    robust costs (squared residuals for plain least squares), ``count`` (B,) int64 selected pixels,
    ``informative`` (B,) int64 selected pixels with a non-vanishing image gradient."""

    H: torch.Tensor
    g: torch.Tensor
    cost: torch.Tensor
    count: torch.Tensor
    informative: torch.Tensor


def unpack_normal_equations(neq: torch.Tensor) -> NormalEquations:
    """(..., NORMAL_EQ_SIZE) reduced vectors -> :class:`NormalEquations` with a leading (...) batch shape."""
    n = neq.detach().double()
    g0, c, k = int(_neq.GRADIENT_OFFSET), int(_neq.COST_INDEX), int(_neq.COUNT_INDEX)
    iu = torch.triu_indices(6, 6, device=n.device)
    H = n.new_zeros(*n.shape[:-1], 6, 6)
    H[..., iu[0], iu[1]] = n[..., : int(_neq.HESSIAN_SIZE)]
    H = H + torch.triu(H, 1).transpose(-1, -2)
    return NormalEquations(H=H, g=n[..., g0 : g0 + 6], cost=n[..., c], count=n[..., k].round().long(),
                           informative=n[..., int(_neq.INFORMATIVE_INDEX)].round().long())


def residual_and_count(neq: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean squared residual over the selected pixels, pixel count) from the reduced vectors, float32 / int64."""
    count = neq[..., int(_neq.COUNT_INDEX)]
    return neq[..., int(_neq.COST_INDEX)] / count.clamp(min=1), count.round().to(torch.int64)


def mean_image_cost(costs: torch.Tensor) -> torch.Tensor:
    """Mean robust cost over each object's whole image (inside the target mask if used): step control's
    objective, float64, from (..., 2) image cost rows ``(sum, pixel count)`` (:mod:`repose_warp.kernels.normal_eqs`;
    the sum's float64 rounding can leave a converged cost a hair below zero: clamped at 0)."""
    return (costs[..., 0] / costs[..., 1].clamp(min=1)).clamp(min=0)
