"""``Refiner``: persistent buffers and the launch sequence of the unrolled LM loop for one batch layout.

A :class:`Refiner` is built for one :class:`~repose_warp.MeshBatch`, one image size, one feature width and one
:class:`~repose_warp.LMOptions`; calling it refines B poses against a feature map. Reuse it in a loop: its
buffers stay allocated and on CUDA the whole loop is captured once as a CUDA graph and replayed (inputs are
copied into the graph's buffers first). A Refiner is not shared between threads or streams: build one per
thread (its calls also hold a process-wide launch lock, see :mod:`repose_warp._warp`).

Per pyramid level (coarse levels pool the finest level's image inside the loop), a render and reduction at the
level's initial pose, then per iteration ``i`` (:class:`IterationBuffers`): the damped solve for a candidate pose,
its render (:class:`~repose_warp.render.RenderBuffers`) and reduced normal equations (the central-difference
image gradient computed inside the reduction), then the accept / reject step into ``history[i + 1]``,
``steps[i]``, ``status[i]`` (without the tape, each solve and accept runs at the end of the reduction before it:
:mod:`repose_warp.kernels.reduce_step`). The records of all levels share one set of buffers (:meth:`Refiner._allocate_records`),
so a call reads its :class:`RefineResult` with a few tensor operations and no host synchronisation.

``differentiable=True`` (training): every iteration gets its own render buffers, each float
buffer with a gradient buffer, so that Warp's tape replays the adjoints against the values each iteration
really used; a call whose inputs require grad runs as a ``torch.autograd.Function``.
"""

from __future__ import annotations

import logging
import math
import weakref
from contextlib import nullcontext
from dataclasses import dataclass

import torch
import warp as wp

from . import _checks
from ._warp import DeviceArray, on_stream, torch_stream, warp_session, wp_device, wp_view
from .batch import MeshBatch
from .kernels import normal_eqs, pyramid, rasterize, records, reduce_step, solve, validate
from .kernels.solve import STEP_CLIPPED, STEP_EMPTY, STEP_OK, STEP_SINGULAR
from .lm import (LMOptions, NormalEquations, mean_image_cost, pyramid_levels,
                 unpack_normal_equations)
from .render import RenderBuffers

logger = logging.getLogger("repose_warp.refine")

__all__ = ["Refiner", "RefineResult", "Linearization", "IterationBuffers", "STEP_OK", "STEP_EMPTY",
           "STEP_SINGULAR", "STEP_CLIPPED"]

BLOCK_DIM = 256  # threads per block of the normal-equation reduction
# pixels each thread of the reduction adds in registers before the block's shared-memory sum
# (normal_eqs.make_normal_equations_kernel). 2, from `repose-warp bench --pixels-per-thread 1 2 4 8` on an H200
# (BENCHMARKS.md, seventh session): best or within 2% at 256x256 crops, 23-25% faster than 1 on 640x480 frames
# with 5-10 objects; 4 and 8 help full frames a little more and cost 20-80% on crops.
PIXELS_PER_THREAD = 2


@dataclass
class RefineResult:
    """Outputs of a refinement (tensors on the inputs' device). T is the number of iterations (all levels).

    Attributes:
        poses: (B, 4, 4) refined object-to-camera poses.
        history: (T + 1, B, 4, 4) the pose before each iteration, then the final pose.
        residuals: (T, B) mean robust cost over the selected pixels (``|e|^2`` for plain least squares) at the
            pose each iteration started from. Costs of different pyramid levels are not comparable.
        pixels: (T, B) int number of selected pixels at that pose.
        status: (T, B) int step status: ``STEP_OK`` 0, ``STEP_EMPTY`` 1 (too few pixels, pose kept),
            ``STEP_SINGULAR`` 2 (too little information, pose kept), ``STEP_CLIPPED`` 3 (step shortened).
        steps: (T, B, 6) the increments proposed, ``(omega [rad], tau [m])``.
        accepted: (T, B) bool, the proposed step was taken (step control; always for taken steps without it).
        damping: (T, B) the Marquardt factor each iteration's solve used.
        costs: (T + 1, B) step control's objective at each pose of ``history``: the mean robust cost over the
            object's whole image (inside the target mask if given), on the level of the iteration that starts
            there (the last: on the finest level).
        converged: (B,) bool: a step was proposed at the end, and it was below the convergence thresholds, or the
            last accepted step changed the cost by less than ``converge_cost`` (see :class:`LMOptions`), or the
            last two steps were rejected (no nearby pose lowers the cost: a minimum).
        level: (T,) int, the pyramid scale factor of each iteration.
        gained: (T, B) bool, the proposed step was lengthened by ``LMOptions.coarse_gain`` (its depth part by
            ``coarse_gain_depth``; a coarse level before its first rejection, with a pixel rule that includes the
            silhouette).
        input_errors: (B,) int32 bit mask of the value checks made on the device (``validate="device"``; None
            otherwise): 0 for a valid object, else ``BAD_POSE`` 1, ``BAD_INTRINSICS`` 2, ``BAD_DAMPING`` 4,
            ``BAD_FEATURE_MAP`` 8, ``BAD_TEXTURE`` 16 (:mod:`repose_warp.kernels.validate`; and
            ``BAD_FRAME_INDEX`` 32 from :meth:`~repose_warp.models.RePOSE.refine_frames`; any bits of the call's
            ``input_flags``) or'd together. A
            flagged object keeps its initial pose (every row of ``history``) and is not converged; its other
            records are undefined. :meth:`check_inputs` raises for them.
    """

    poses: torch.Tensor
    history: torch.Tensor
    residuals: torch.Tensor
    pixels: torch.Tensor
    status: torch.Tensor
    steps: torch.Tensor
    accepted: torch.Tensor = None
    damping: torch.Tensor = None
    costs: torch.Tensor = None
    converged: torch.Tensor = None
    level: torch.Tensor = None
    gained: torch.Tensor = None
    input_errors: torch.Tensor = None

    def check_inputs(self) -> "RefineResult":
        """Raise ValueError naming the first object whose inputs failed the device-side value checks
        (``validate="device"``; one host synchronisation); returns self when all are valid (or when the call
        had ``validate=True``, which raises itself)."""
        if self.input_errors is not None:
            raise_for_flags(self.input_errors.cpu())
        return self

    @property
    def failed(self) -> torch.Tensor:
        """(B,) bool: objects whose every step was empty or singular (pose left unchanged)."""
        return ((self.status == STEP_EMPTY) | (self.status == STEP_SINGULAR)).all(0)


INPUT_ERROR_MESSAGES = (  # bit of kernels.validate -> what is wrong, worded like the host checks
    (int(validate.BAD_POSE), "poses_init[{b}]: contains NaN or infinite values, or is not a rigid transform "
                             "[R | t; 0 0 0 1] with R a rotation"),
    (int(validate.BAD_INTRINSICS), "K[{b}]: contains NaN or infinite values, or is not [[fx, s, cx], [0, fy, cy], "
                                   "[0, 0, 1]] with fx, fy > 0"),
    (int(validate.BAD_DAMPING), "damping[{b}]: must be finite and >= 0"),
    (int(validate.BAD_FEATURE_MAP), "feature_map[{b}]: contains NaN or infinite values"),
    (int(validate.BAD_TEXTURE), "vertex_features of object {b}: contains NaN or infinite values"),
    (validate.BAD_FRAME_INDEX, "frame_index[{b}]: not the index of one of the frames"),
)


def input_error_message(b: int, code: int) -> str:
    """The message of object ``b``'s input error bit mask (:attr:`RefineResult.input_errors`)."""
    parts = [text.format(b=b) for bit, text in INPUT_ERROR_MESSAGES if code & bit]
    return "; ".join(parts) or f"object {b}: input error code {code}"


def raise_for_flags(errors: torch.Tensor) -> None:
    """Raise ValueError naming the first object flagged in ``errors`` ((B,) int32 bit masks on the host, as
    :attr:`RefineResult.input_errors`); nothing where none is."""
    bad = torch.nonzero(errors).flatten()
    if len(bad):
        b = int(bad[0])
        raise ValueError(input_error_message(b, int(errors[b])) + (
            f" ({len(bad)} objects have invalid inputs)" if len(bad) > 1 else ""))


@dataclass
class Linearization:
    """The LM system at one pose, for inspection and tests (see :meth:`Refiner.linearize`).

    Attributes:
        H: (B, 6, 6) float64 ``sum w J^T J`` over the selected pixels, increment order ``(omega, tau)``.
        g: (B, 6) float64 ``sum w J^T e``.
        cost: (B,) float64 ``sum c(|e|)`` (robust cost; ``|e|^2`` for plain least squares); pixels: (B,) int64
            number of selected pixels; informative: (B,) int64 those with a non-vanishing image gradient.
        jacobian: (B, H, W, d, 6) float32 per-pixel ``J = dF_rend / dxi`` (zeros where not selected).
        residual: (B, H, W, d) float32 ``e = F_inp - F_rend`` (zeros where not selected).
        weight: (B, H, W) float32 robust weight ``w(|e|)`` (0 where not selected).
        selected: (B, H, W) bool, the pixels the region rule selected.
        image_cost: (B,) float64 mean robust cost over the whole image (inside the target mask if given): step
            control's objective at this pose (``RefineResult.costs``).
    """

    H: torch.Tensor
    g: torch.Tensor
    cost: torch.Tensor
    pixels: torch.Tensor
    informative: torch.Tensor
    jacobian: torch.Tensor
    residual: torch.Tensor
    weight: torch.Tensor
    selected: torch.Tensor
    image_cost: torch.Tensor = None


@dataclass
class IterationBuffers:
    """Warp views of what iteration ``i`` of a level reads and writes. ``work`` holds the candidate's render
    (shared by all iterations unless the refiner is differentiable)."""

    work: RenderBuffers
    pose_in: wp.array  # (B,) mat44, history[i]
    candidate: wp.array  # (B,) mat44, the pose the step proposes
    pose_out: wp.array  # (B,) mat44, history[i + 1]
    current_in: wp.array  # (B,) neq_vector, normal equations at history[i]
    reduced: wp.array  # (B,) neq_vector, normal equations at the candidate
    current_out: wp.array  # (B,) neq_vector, normal equations at history[i + 1]
    cost_in: wp.array  # (B, 2) float64 image cost (sum, count) at history[i]
    cost_reduced: wp.array  # (B, 2) float64, at the candidate
    cost_out: wp.array  # (B, 2) float64, at history[i + 1]
    damping_in: wp.array  # (B,) float
    damping_out: wp.array  # (B,) float
    steps: wp.array  # (B,) spatial_vector
    status: wp.array  # (B,) int32
    accepted: wp.array  # (B,) int32
    gained_before: wp.array  # (B,) int32, the previous iteration's step was lengthened (ones at the first)
    accepted_before: wp.array  # (B,) int32, the previous iteration's step was accepted (ones at the first)
    gained: wp.array  # (B,) int32, this iteration's step was lengthened (LMOptions.coarse_gain)


def scale_intrinsics(K: torch.Tensor, factor: int) -> torch.Tensor:
    """K of an image average-pooled by ``factor`` (pooled pixel ``(0, 0)`` covers the full-resolution pixels
    ``0 .. factor - 1``, whose centre is at ``(factor - 1) / 2``): ``u_f = (u - (factor - 1) / 2) / factor``."""
    if factor == 1:
        return K
    Kf = K.clone()
    Kf[..., :2, :] /= factor
    Kf[..., 0, 2] -= (factor - 1) / (2 * factor)
    Kf[..., 1, 2] -= (factor - 1) / (2 * factor)
    return Kf


def pool_level(feature_map: torch.Tensor, target_mask, factor: int):
    """(B, H, W, d) features and optional (B, H, W) bool mask averaged over ``factor x factor`` blocks: what
    :mod:`repose_warp.kernels.pyramid` computes inside the loop, in torch (for tests and inspection). With a
    mask, a block's features average its pixels inside the mask (all of them where none is) and the pooled mask
    keeps the blocks that are more than half inside."""
    if factor == 1:
        return feature_map, target_mask
    f = torch.nn.functional.avg_pool2d(feature_map.permute(0, 3, 1, 2), factor)
    m = None
    if target_mask is not None:
        inside = torch.nn.functional.avg_pool2d(target_mask[:, None].to(feature_map.dtype), factor)
        masked = torch.nn.functional.avg_pool2d(feature_map.permute(0, 3, 1, 2) * target_mask[:, None], factor)
        f = torch.where(inside > 0, masked / inside.clamp_min(1e-12), f)
        m = inside[:, 0] > 0.5
    return f.permute(0, 2, 3, 1).contiguous(), m


class _Level:
    """Buffers and launches of one pyramid level (one image size, its iterations).

    The loop's per-iteration records (poses, normal equations, damping, steps, status) live in the refiner's
    buffers, laid out over all levels (see :class:`Refiner`); a level holds views of its rows, its images (the
    target, the mask, the renders) and its candidates."""

    def __init__(self, refiner: "Refiner", index: int, factor: int, iterations: int, start: int):
        # a weak reference: a cycle level <-> refiner would keep the buffers alive until a full garbage collection
        r = self.refiner = weakref.proxy(refiner)
        batch, dev, d = r.batch, r.batch.device, r.channels
        self.index, self.factor, self.iterations, self.start = index, factor, iterations, start
        self.position = "single"  # or "coarse" / "finest" of a pyramid (set by the refiner)
        self.height, self.width = r.height // factor, r.width // factor
        B, n, T, diff = batch.batch, batch.batch * self.height * self.width, iterations, r.differentiable

        def array(shape, **kw):
            return DeviceArray(shape, dev, differentiable=diff, **kw)

        self.target = array((n, d))
        self.target_mask = array((n,), dtype=torch.uint8, fill=1)
        self.intrinsics = wp_view(r.intrinsics[index], wp.mat33, r.intrinsics_grad[index] if diff else None)
        self.candidates = torch.zeros(T, B, 4, 4, dtype=torch.float32, device=dev)
        self.candidates_grad = torch.zeros_like(self.candidates) if diff else None
        self._ones = torch.ones(B, dtype=torch.int32, device=dev)  # "before" the level's first iteration
        # threads per object of the image baseline (the whole image) and of the reduction (its rectangle; a
        # refiner without the tape goes over rectangles larger than PASS_PIXELS in passes: Refiner.accumulate)
        pixels = self.height * self.width
        self.baseline_threads = normal_eqs.reduction_threads(pixels, BLOCK_DIM, r.pixels_per_thread)
        self.reduce_threads = normal_eqs.reduction_threads(pixels, BLOCK_DIM, r.pixels_per_thread,
                                                           None if diff else rasterize.PASS_PIXELS)

        def row(name, k, dtype=None):
            t, g = getattr(r, name), getattr(r, name + "_grad", None)
            return wp_view(t[k], dtype, None if g is None else g[k])

        def candidate(k):
            grad = None if self.candidates_grad is None else self.candidates_grad[k]
            return wp_view(self.candidates[k], wp.mat44, grad)

        works = [RenderBuffers(batch, self.height, self.width, d, diff, bounded=True)
                 for _ in range(T + 1 if diff else 1)]
        # rows of the refiner's buffers (Refiner._allocate_records): the level's first row of accumulated normal
        # equations (at its initial pose, then one per candidate) and of damping (before each iteration, then
        # after the last) is start + index; the kept normal equations after each iteration start at kept
        acc = damp = start + index
        kept = r.kept_rows + start
        self.initial_work = works[0]
        self.initial_pose = row("history", start, wp.mat44)
        self.initial_reduced = row("neq", acc, normal_eqs.neq_vector)
        self.initial_cost = wp_view(r.image_costs[acc])
        # the level's accumulated image costs (at its initial pose, then each candidate), for the image baseline
        self.accumulated_costs = wp_view(r.image_costs[acc: acc + T + 1])
        current_out = [row("neq", kept + k, normal_eqs.neq_vector) for k in range(T)]
        current_in = [self.initial_reduced] + current_out[:-1]
        cost_out = [wp_view(r.image_costs[kept + k]) for k in range(T)]
        cost_in = [self.initial_cost] + cost_out[:-1]
        self.iterations_buffers = [
            IterationBuffers(
                work=works[k + 1 if diff else 0], pose_in=row("history", start + k, wp.mat44),
                candidate=candidate(k), pose_out=row("history", start + k + 1, wp.mat44),
                current_in=current_in[k], reduced=row("neq", acc + 1 + k, normal_eqs.neq_vector),
                current_out=current_out[k], cost_in=cost_in[k], cost_reduced=wp_view(r.image_costs[acc + 1 + k]),
                cost_out=cost_out[k], damping_in=row("damping_rows", damp + k),
                damping_out=row("damping_rows", damp + k + 1),
                steps=wp_view(r.steps[start + k], wp.spatial_vector), status=wp_view(r.status[start + k]),
                accepted=wp_view(r.accepted[start + k]),
                gained_before=wp_view(r.gained[start + k - 1] if k else self._ones),
                accepted_before=wp_view(r.accepted[start + k - 1] if k else self._ones),
                gained=wp_view(r.gained[start + k]))
            for k in range(T)]
        self._works = works

    def arrays(self) -> list[DeviceArray]:
        out = [self.target, self.target_mask]
        for w in self._works:
            out += w.arrays()
        return out

    def gradient_buffers(self) -> list[torch.Tensor]:
        """This level's gradient tensors under the tape (none for a refiner that is not differentiable)."""
        out = [a.grad for a in self.arrays() if a.grad is not None]
        return out + ([self.candidates_grad] if self.candidates_grad is not None else [])

    # -------------------------------------------------------------------------------------------- launches
    def rule(self, use_mask: bool):
        """This level's pixel rule and M-estimator (:meth:`LMOptions.level_rule`)."""
        return self.refiner.options.level_rule(use_mask, self.position)

    def pool_from(self, finest: "_Level", use_mask: bool):
        """This level's target (and mask) average-pooled from the finest level's (a coarse level only)."""
        r = self.refiner
        wp.launch(pyramid.make_pool_kernel(self.factor, r.channels), dim=self.target.t.shape[0],
                  device=wp_device(r.batch.device),
                  inputs=[finest.target.w, finest.target_mask.w, int(use_mask), finest.height, finest.width,
                          self.target.w, self.target_mask.w])

    def add_image_baseline(self, rows: wp.array, use_mask: bool):
        """Add the image cost of an empty render (and the pixel count) into ``rows`` ((R, B, 2) float64 image
        costs, zeroed beforehand): the part of every reduction's image cost that the pose does not change."""
        r, rule = self.refiner, self.rule(use_mask)
        wp.launch(r.image_baseline, dim=r.batch.batch * self.baseline_threads, block_dim=BLOCK_DIM,
                  device=wp_device(r.batch.device), record_tape=False,
                  inputs=[self.target.w, self.target_mask.w, int(use_mask), self.height * self.width,
                          self.baseline_threads, BLOCK_DIM, rule.robust_code, rule.robust_scale, rows])

    def _render_and_reduce(self, work: RenderBuffers, pose: wp.array, out: wp.array, cost: wp.array,
                           use_mask: bool, side: "_SideStreams | None" = None, ready=None, step=None):
        """Render at ``pose`` and add its normal equations into ``out`` (zeroed beforehand) and its image cost's
        change into ``cost`` (zeroed, then given the image baseline by :meth:`add_image_baseline`). ``side``: the
        render's rectangles on its side stream; ``ready``: an event the reduction waits for (this level's target
        and image baseline, made on the side stream); ``step``: the reduction is
        :func:`~repose_warp.kernels.reduce_step.make_reduce_and_step_kernel`'s, with these step arguments after
        its own (:meth:`_step_inputs`)."""
        r, opt = self.refiner, self.refiner.options
        rule = self.rule(use_mask)
        work.launch(pose, self.intrinsics, r.vertex_features.w, float(opt.near), 0.0,
                    rect_stream=None if side is None else side.rects)
        if ready is not None:
            wp.get_stream(wp_device(r.batch.device)).wait_event(ready)
        wp.launch(r.accumulate if step is None else r.reduce_and_step, dim=r.batch.batch * self.reduce_threads,
                  block_dim=BLOCK_DIM, device=wp_device(r.batch.device),
                  inputs=[work.face_id.w, self.target_mask.w, int(use_mask), rule.region_code,
                          float(opt.max_stencil_gap), work.points.w,
                          work.features.w, self.target.w, pose, self.intrinsics, work.rects.w, self.height,
                          self.width, int(opt.border == "replicate"), self.reduce_threads, BLOCK_DIM,
                          rule.robust_code, rule.robust_scale, float(opt.min_gradient), out, cost]
                  + ([] if step is None else step))

    def _limits(self, use_mask: bool) -> list:
        """The solve's settings after ``min_pixels``: ``min_rcond``, the trust region, the step gains (the finest
        level, and pixel rules without the silhouette, take the plain step: :attr:`LMOptions.coarse_gain`)."""
        opt = self.refiner.options
        gained = self.factor > 1 and self.rule(use_mask).silhouette
        gain, gain_depth = (float(opt.coarse_gain), float(opt.depth_gain)) if gained else (1.0, 1.0)
        return [float(opt.min_rcond), float(opt.max_rotation), float(opt.max_translation), gain, gain_depth]

    def _accept_inputs(self, it: IterationBuffers) -> list:
        """:func:`~repose_warp.kernels.solve.accept_step`'s arguments for iteration ``it``."""
        opt = self.refiner.options
        return [it.current_in, it.reduced, it.cost_in, it.cost_reduced, it.pose_in, it.candidate, it.damping_in,
                it.status, int(opt.step_control), float(opt.min_pixels), float(opt.damping_factor), DAMPING_MIN,
                DAMPING_MAX, it.pose_out, it.current_out, it.cost_out, it.damping_out, it.accepted]

    def _solve_inputs(self, it: IterationBuffers, use_mask: bool) -> list:
        """:func:`~repose_warp.kernels.solve.solve_step`'s arguments for iteration ``it``."""
        return [it.current_in, it.damping_in, float(self.refiner.options.min_pixels), *self._limits(use_mask),
                it.gained_before, it.accepted_before, it.pose_in, it.candidate, it.steps, it.status, it.gained]

    def _step_inputs(self, tail: int, it: IterationBuffers, nxt: IterationBuffers | None, use_mask: bool) -> list:
        """The step arguments of :func:`~repose_warp.kernels.reduce_step.make_reduce_and_step_kernel` after the
        reduction of ``it``'s candidate (``TAIL_ACCEPT``, ``TAIL_ACCEPT_SOLVE`` with ``nxt``, the next iteration)
        or of the level's initial pose (``TAIL_SOLVE``: ``it`` is the first iteration). A step the tail does not
        run gets ``it``'s arrays, which it does not read."""
        accept = self._accept_inputs(it)
        accept = accept[:1] + accept[2:3] + accept[4:]  # less the candidate's normal equations and image cost
        # the next iteration's solve reads what this accept writes: nxt's inputs are views of it's outputs
        solve = self._solve_inputs(it if nxt is None else nxt, use_mask)
        solve = solve[:2] + solve[3:]  # less min_pixels (the accept's)
        return [int(tail), self.refiner._arrivals_w] + accept + solve

    def launch(self, use_mask: bool, side: "_SideStreams | None" = None):
        """Image baseline, initial reduction, then per iteration: solve, render and reduce the candidate, accept
        or reject. Without the tape the solves and accepts are the tails of the reductions before them
        (:mod:`repose_warp.kernels.reduce_step`: per render, rasterisation, resolve and the reduction with its step
        on the chain, the rectangles beside them);
        under it they are the kernels of :mod:`repose_warp.kernels.solve`, whose adjoints it records. With
        ``side`` the image baseline (and the pooling) were launched on its setup stream
        (:meth:`Refiner._launch_all`), which the initial reduction waits for, and each render's rectangles run
        on its rectangle stream."""
        r = self.refiner
        dev, B = wp_device(r.batch.device), r.batch.batch
        if side is None:
            self.add_image_baseline(self.accumulated_costs, use_mask)
        its = self.iterations_buffers
        fused = r._steps_in_reduction and len(its) > 0
        ready = None if side is None else side.level_ready[self.index]
        step = self._step_inputs(reduce_step.TAIL_SOLVE, its[0], None, use_mask) if fused else None
        self._render_and_reduce(self.initial_work, self.initial_pose, self.initial_reduced, self.initial_cost,
                                use_mask, side, ready, step)
        for k, it in enumerate(its):
            if not fused:
                wp.launch(solve.solve_step, dim=B, device=dev, inputs=self._solve_inputs(it, use_mask))
                self._render_and_reduce(it.work, it.candidate, it.reduced, it.cost_reduced, use_mask, side)
                wp.launch(solve.accept_step, dim=B, device=dev, inputs=self._accept_inputs(it))
                continue
            nxt = its[k + 1] if k + 1 < len(its) else None
            tail = reduce_step.TAIL_ACCEPT if nxt is None else reduce_step.TAIL_ACCEPT_SOLVE
            self._render_and_reduce(it.work, it.candidate, it.reduced, it.cost_reduced, use_mask, side,
                                    step=self._step_inputs(tail, it, nxt, use_mask))


class _SideStreams:
    """Streams beside the one a captured loop runs on, for launches that the next ones do not need (CUDA graphs
    of refiners without the tape; :meth:`Refiner._launch_all`). Captured, the forks and joins between them become
    edges of the graph, so independent kernels run side by side instead of one after the other.

    * ``setup``: the memsets of the accumulated rows, the coarse levels' pooling, every level's image baseline,
      the ``validate="device"`` checks;
      ``level_ready[k]`` is recorded after level ``k``'s baseline, and the level's first reduction waits for it;
    * ``rects``: each render's rectangles (:func:`repose_warp.kernels.bounds.object_rects`), beside its
      rasterisation; the resolve pass waits for them (:meth:`repose_warp.render.RenderBuffers.launch`)."""

    def __init__(self, device: str, levels: int):
        self.setup, self.rects = wp.Stream(device), wp.Stream(device)
        self.level_ready = [wp.Event(device) for _ in range(levels)]


DAMPING_MIN, DAMPING_MAX = 1e-6, 1e6  # range of the adapted Marquardt factor
MIN_LEVEL_SIZE = 16  # pixels: coarser pyramid levels are skipped


def _record_shapes(T: int, B: int) -> tuple:
    """The records a result copies (T iterations, B objects): (name, shape, dtype), in the buffer's order."""
    return (("history", (T + 1, B, 4, 4), torch.float32), ("steps", (T, B, 6), torch.float32),
            ("floats", (3 * T + 1, B), torch.float32), ("input_errors", (B,), torch.int32),
            ("counts", (2 * T, B), torch.int64), ("level", (T,), torch.int64),
            ("flags", (2 * T + 1, B), torch.uint8))


def _packed_layout(fields) -> tuple:
    """``(name, shape, dtype, first element)`` of each of ``fields`` ((name, shape, dtype)) in a byte buffer where
    each field starts on a 16-byte boundary (the first element counted in the field's dtype), and its size."""
    layout, offset = [], 0
    for name, shape, dtype in fields:
        layout.append((name, tuple(shape), dtype, offset // dtype.itemsize))
        offset += -(-math.prod(shape) * dtype.itemsize // 16) * 16
    return tuple(layout), offset


def _packed_views(buffer: torch.Tensor, layout) -> dict:
    """Views ``{name: tensor}`` of a uint8 ``buffer`` laid out by ``layout`` (:func:`_packed_layout`)."""
    return {name: buffer.view(dtype)[first: first + math.prod(shape)].view(shape)
            for name, shape, dtype, first in layout}


def _packed_records(fields, device) -> tuple[torch.Tensor, tuple, dict]:
    """A zeroed uint8 buffer on ``device`` holding ``fields``, its layout and its views (:func:`_packed_views`)."""
    layout, total = _packed_layout(fields)
    buffer = torch.zeros(total, dtype=torch.uint8, device=device)
    return buffer, layout, _packed_views(buffer, layout)


def _result_fields(views: dict, T: int) -> dict:
    """The :class:`RefineResult` fields as views of the records' views (``_record_shapes``' names)."""
    floats, counts, flags = views["floats"], views["counts"], views["flags"].view(torch.bool)
    history = views["history"]
    return dict(poses=history[-1], history=history, residuals=floats[:T], pixels=counts[:T], status=counts[T:],
                steps=views["steps"], accepted=flags[:T], damping=floats[2 * T + 1:], costs=floats[T: 2 * T + 1],
                converged=flags[2 * T], level=views["level"], gained=flags[T: 2 * T],
                input_errors=views["input_errors"])


def _strided_layout(buffer: torch.Tensor, fields: dict) -> tuple:
    """``(name, dtype, size, stride, storage offset)`` of each of ``fields`` (views of the uint8 ``buffer``), so
    that the same views of a copy of the buffer take one ``as_strided`` each."""
    out = []
    for name, t in fields.items():
        offset = t.storage_offset() * t.element_size() - buffer.storage_offset()
        out.append((name, t.dtype, tuple(t.shape), t.stride(), offset // t.element_size()))
    return tuple(out)


def _strided_views(buffer: torch.Tensor, layout) -> dict:
    """The views :func:`_strided_layout` describes, of ``buffer`` (a copy of the records)."""
    typed, out = {}, {}
    for name, dtype, size, stride, offset in layout:
        whole = typed.get(dtype)
        if whole is None:
            whole = typed[dtype] = buffer.view(dtype)
        out[name] = whole.as_strided(size, stride, offset)
    return out


class Refiner:
    """The unrolled LM refinement of a fixed batch layout, reusable in a loop.

    Args:
        meshes: a :class:`~repose_warp.MeshBatch` (its device is used) or a Mesh / list of meshes, packed on
            ``device``.
        image_size: (H, W) of the feature maps it will be called with.
        channels: feature width d.
        options: :class:`~repose_warp.LMOptions` (iterations, region, robust cost, step control, pyramid, ...).
        device: torch device when ``meshes`` is not a MeshBatch (default: cpu).
        differentiable: keep per-iteration buffers and gradients for autograd (training).
        use_graph: capture and replay the loop as a CUDA graph (default: True on CUDA; ignored on the CPU).
        graph_tape: differentiable calls on CUDA capture the taped loop and, at their first backward, the tape's
            backward as two CUDA graphs (from a refiner's second differentiable call on; the first runs eagerly
            and loads the kernels), replayed by later calls: the same gradients, fewer launches from the host
            (default False; ``repose-warp train --lm-graph``).
        pixels_per_thread: pixels each thread of the normal-equation reduction adds before the block's sum
            (default :data:`PIXELS_PER_THREAD`); the results are the same to float rounding, only the speed
            differs (``repose-warp bench --pixels-per-thread`` times it).

    Call: ``refiner(feature_map, vertex_features, poses_init, K, damping=None, target_mask=None)`` with the
    shapes of :func:`repose_warp.refine`; returns a :class:`RefineResult` whose tensors are fresh copies. The inputs
    are copied into the refiner's buffers, except textures it was given by the last call (the same tensors, not
    changed in place since: their version counters), which a refiner without the tape keeps.

    Per pyramid level the loop reduces the normal equations at the initial pose, then each iteration solves the
    damped system for a candidate, renders and reduces at the candidate, and keeps or takes it
    (:func:`repose_warp.kernels.solve.accept_step`); an accepted candidate's normal equations serve the next
    iteration, so every iteration costs one render.
    """

    def __init__(self, meshes, image_size, channels: int, options: LMOptions | None = None, device=None,
                 differentiable: bool = False, use_graph: bool | None = None,
                 pixels_per_thread: int | None = None, graph_tape: bool = False):
        if isinstance(meshes, MeshBatch):
            if device is not None and _checks.resolve_device(device) != meshes.device:
                raise ValueError(f"device: {device} differs from the MeshBatch's {meshes.device}")
            batch = meshes
        else:
            batch = MeshBatch(meshes, "cpu" if device is None else device)
        self.options = options if options is not None else LMOptions()
        if not isinstance(self.options, LMOptions):
            raise TypeError(f"options: expected an LMOptions, got {type(self.options).__name__}")
        H, W = _checks.check_image_size(image_size)
        if isinstance(channels, bool) or not isinstance(channels, int) or channels < 1:
            raise ValueError(f"channels: expected an int >= 1, got {channels!r}")
        dev = batch.device
        wp_device(dev)  # rejects devices Warp cannot run on
        self.batch, self.height, self.width, self.channels = batch, H, W, channels
        self.differentiable = bool(differentiable)
        self.use_graph = dev.type == "cuda" if use_graph is None else bool(use_graph) and dev.type == "cuda"
        self.vertex_features = DeviceArray((batch.num_vertices, channels), dev, differentiable=self.differentiable)
        self.pixels_per_thread = PIXELS_PER_THREAD if pixels_per_thread is None else pixels_per_thread
        if isinstance(self.pixels_per_thread, bool) or not isinstance(self.pixels_per_thread, int) \
                or self.pixels_per_thread < 1:
            raise ValueError(f"pixels_per_thread: expected an int >= 1, got {self.pixels_per_thread!r}")
        # without the tape the reduction's threads per object cover at most rasterize.PASS_PIXELS of the
        # rectangle at once (_Level.reduce_threads), so large images with small objects start fewer idle blocks
        self.accumulate = normal_eqs.make_normal_equations_kernel(channels, self.pixels_per_thread,
                                                                  strided=not self.differentiable)
        self.image_baseline = normal_eqs.make_image_baseline_kernel(channels, self.pixels_per_thread)
        # without the tape each reduction's last block per object runs the step after it (kernels/reduce_step.py;
        # tests turn it off before the first call to compare with the step kernels); arrivals counts each object's
        # blocks done (every launch leaves it zero)
        self._steps_in_reduction = not self.differentiable
        self.reduce_and_step = (reduce_step.make_reduce_and_step_kernel(channels, self.pixels_per_thread)
                                if self._steps_in_reduction else None)
        self.arrivals = torch.zeros(batch.batch, dtype=torch.int32, device=dev)
        self._arrivals_w = wp_view(self.arrivals)
        # levels whose image would be smaller than MIN_LEVEL_SIZE pixels are skipped (their iterations go to the others)
        factors = tuple(f for f in self.options.pyramid if min(H, W) // f >= MIN_LEVEL_SIZE) or (1,)
        self.level_plan = pyramid_levels(self.options.iterations, factors, self.options.pyramid_split)
        self._allocate_records()
        self.levels = [_Level(self, k, f, t, start)
                       for k, ((f, t), start) in enumerate(zip(self.level_plan, self._level_starts))]
        finest = self.levels[-1]
        self._input_views = (self.history[0], finest.target.t.view(batch.batch, H, W, channels),
                             finest.target_mask.t.view(batch.batch, H, W))
        if len(self.levels) > 1:  # LMOptions.level_rule: which pixels each level uses
            for lv in self.levels[:-1]:
                lv.position = "coarse"
            self.levels[-1].position = "finest"
        self._graphs = {}  # (use_target_mask, device_checks) -> captured graph
        self.graph_tape = bool(graph_tape) and self.differentiable and dev.type == "cuda"
        self._tape_graphs = {}  # use_target_mask -> [tape, forward graph, backward graph or None]
        self._eager_tapes = set()  # use_target_mask values whose kernels an eager taped call has loaded
        self._stream = None
        self._held_textures = None  # (tensor, version) of the textures in vertex_features (_copy_inputs)
        self._side = None  # _SideStreams of the captured loop (CUDA graphs without the tape; made on first use)
        self._generation = 0  # counts differentiable forwards, so a stale backward is detected
        self._awaiting_backward = False
        self._gradients = None  # the tape's gradient buffers, listed on first use (_zero_grads)

    def _allocate_records(self):
        """The loop's records, laid out over all levels (T iterations in all, L levels, level k starting at
        iteration s_k with T_k iterations), so that a call reads its results without gathering them:

        * ``history`` (T + 1, B, 4, 4): row s_k is level k's initial pose, which is level k - 1's final pose;
        * ``neq`` (2T + L, B, NORMAL_EQ_SIZE): rows s_k + k .. s_k + k + T_k are level k's accumulated normal
          equations (at its initial pose, then at each candidate; zeroed once per call by one memset), rows
          T + L + s_k + j the ones kept after its iteration j;
        * ``image_costs`` (2T + L, B, 2) float64: the image cost (sum, pixel count) of each row of ``neq``;
        * ``damping_rows`` (T + L, B): rows s_k + k .. s_k + k + T_k, the damping before each of level k's
          iterations and after its last (each level starts from the call's damping);
        * ``steps``, ``status``, ``accepted``, ``gained`` (T, B, ...): one row per iteration;
        * ``intrinsics`` (L, B, 3, 3): each level's K, written by one operation per call.
        """
        B, dev, diff = self.batch.batch, self.batch.device, self.differentiable
        plan, T, L = self.level_plan, self.options.iterations, len(self.level_plan)
        self.kept_rows = T + L

        def zeros(*shape, dtype=torch.float32, grad=False):
            t = torch.zeros(*shape, dtype=dtype, device=dev)
            return t, (torch.zeros_like(t) if grad and diff else None)

        # the records a result copies live in one buffer (_record_shapes), so that a call's result is one copy
        self._records, _, records = _packed_records(_record_shapes(T, B), dev)
        self._result_layout = _strided_layout(self._records, _result_fields(records, T))
        self.history = records["history"]
        self.history_grad = torch.zeros_like(self.history) if diff else None
        self.neq, self.neq_grad = zeros(2 * T + L, B, normal_eqs.NORMAL_EQ_SIZE, grad=True)
        self.image_costs = zeros(2 * T + L, B, normal_eqs.IMAGE_COST_SIZE, dtype=torch.float64)[0]
        self.damping_rows, self.damping_rows_grad = zeros(T + L, B, grad=True)
        self._damping_filled = None  # the float damping in the levels' first rows (_copy_inputs), None: none
        self.intrinsics, self.intrinsics_grad = zeros(L, B, 3, 3, grad=True)
        self.steps = records["steps"]
        self.status, self.accepted, self.gained = (zeros(T, B, dtype=torch.int32)[0] for _ in range(3))
        self.converged = zeros(B, dtype=torch.int32)[0]
        self.input_errors = records["input_errors"]  # validate="device": kernels.validate's flags
        # validate="device": the caller's own flags (input_flags), the checks' starting value; zero unless given
        self._caller_flags = zeros(B, dtype=torch.int32)[0]
        self._caller_flags_set = False
        self._accumulated = wp_view(self.neq[: T + L])  # zeroed at the start of every loop
        self._accumulated_costs = wp_view(self.image_costs[: T + L])  # zeroed, then given the image baselines
        starts = self._level_starts = [sum(t for _, t in plan[:k]) for k in range(L)]
        # where the result reads its rows: the normal equations at the pose each iteration starts from (on its
        # level), then at the final pose; the damping each iteration's solve used; each level's first damping row
        rows = []
        for k, (_, t) in enumerate(plan):
            rows += [starts[k] + k] + [self.kept_rows + starts[k] + j - 1 for j in range(1, t)]
        rows.append(self.kept_rows + T - 1)
        self._result_rows = torch.tensor(rows, dtype=torch.int64, device=dev)
        self._damping_used = torch.tensor([starts[k] + k + j for k, (_, t) in enumerate(plan) for j in range(t)],
                                          dtype=torch.int64, device=dev)
        self._damping_starts = torch.tensor([starts[k] + k for k in range(L)], dtype=torch.int64, device=dev)
        self._level_factors = records["level"]
        self._level_factors.copy_(torch.tensor([f for f, t in plan for _ in range(t)], dtype=torch.int64))
        # the result's records in its own dtypes, written by one kernel at the end of the loop (kernels.records)
        self._result_floats, self._result_counts = records["floats"], records["counts"]
        self._result_flags = records["flags"]
        self._records_inputs = [wp_view(self.input_errors), wp_view(self.history, wp.mat44),
                                wp_view(self.neq), wp_view(self.image_costs), wp_view(self.damping_rows),
                                wp_view(self._result_rows), wp_view(self._damping_used), wp_view(self.status),
                                wp_view(self.accepted), wp_view(self.gained)]
        self._records_outputs = [wp_view(self.converged), wp_view(self._result_floats), wp_view(self._result_counts),
                                 wp_view(self._result_flags)]
        # K of level k = K * scale_k + shift_k: scale_intrinsics (affine in K) as one operation for all levels
        shift = torch.stack([scale_intrinsics(torch.zeros(3, 3), f) for f, _ in plan])[:, None]
        scale = torch.stack([scale_intrinsics(torch.ones(3, 3), f) for f, _ in plan])[:, None] - shift
        self._k_scale, self._k_shift = scale.to(dev), shift.to(dev)

    @property
    def busy(self) -> bool:
        """True while a differentiable call's tape awaits its backward (its buffers must not be reused yet)."""
        return self._awaiting_backward

    def __repr__(self) -> str:
        return (f"Refiner({self.batch.batch} objects, {self.height}x{self.width}x{self.channels}, {self.options}, "
                f"{self.batch.device}{', differentiable' if self.differentiable else ''})")

    # ----------------------------------------------------------------------------------------------- calls
    def __call__(self, feature_map, vertex_features, poses_init, K, damping=None, target_mask=None,
                 validate: bool | str = True, input_flags: torch.Tensor | None = None) -> RefineResult:
        """Refine (see the class docstring). The value checks (finite inputs, rigid poses, the intrinsics'
        form, damping >= 0; shapes, dtypes and devices are checked in every mode):

        * ``validate=True``: a bad value raises ValueError naming the argument, and no result is returned (one
          host synchronisation). Without autograd the checks are the loop's device-side ones, read back once
          after the loop (no host-side checking operators on the way in; on a flag the inputs are checked again
          on the host for the message); under autograd the host checks them before refining.
        * ``validate="device"``: by kernels inside the loop (and its CUDA graph), no host synchronisation: an
          invalid object keeps its initial pose and is flagged in ``RefineResult.input_errors``;
          :meth:`RefineResult.check_inputs` raises for it. Not for calls under autograd.
        * ``validate=False``: skipped, for inputs known to be valid (invalid ones give undefined results).

        ``input_flags`` (``validate="device"`` only): optional (B,) int32 flags of the caller's own checks, on the
        refiner's device, ORed into ``RefineResult.input_errors`` (use bits above ``BAD_TEXTURE``, e.g.
        ``BAD_FRAME_INDEX``); an object with a nonzero flag keeps its initial pose, as one the device checks
        flag. One copy into the loop's buffer, no synchronisation."""
        if validate is not True and validate is not False and validate != "device":
            raise ValueError(f"validate: expected True, False or 'device', got {validate!r}")
        if input_flags is not None:
            if validate != "device":
                raise ValueError("input_flags: only with validate='device'")
            B = self.batch.batch
            if (not isinstance(input_flags, torch.Tensor) or tuple(input_flags.shape) != (B,)
                    or input_flags.dtype != torch.int32 or input_flags.device != self.batch.device):
                got = (f"{tuple(input_flags.shape)} {input_flags.dtype} on {input_flags.device}"
                       if isinstance(input_flags, torch.Tensor) else type(input_flags).__name__)
                raise ValueError(f"input_flags: expected a ({B},) int32 tensor on {self.batch.device}, got {got}")
        args = (feature_map, vertex_features, poses_init, K, damping, target_mask)
        # shapes, dtypes and devices; the textures are None where the buffer holds them already (the same tensors,
        # unchanged since), a float damping stays a float
        feats, K, damping, listed = self._checked_inputs(*args, validate=False, reuse=True)
        use_mask = target_mask is not None
        differentiable = self.differentiable and torch.is_grad_enabled() and any(
            isinstance(t, torch.Tensor) and t.requires_grad for t in (feature_map, feats, damping, poses_init))
        if differentiable:
            if validate == "device":
                raise ValueError("validate='device' is for calls without autograd; use validate=True")
            if validate is True:
                self.check_inputs(*args, validate=True)
            history = _RefineFunction.apply(feats, damping, poses_init, target_mask, K, self, feature_map)
        else:
            with torch.no_grad():
                self._copy_inputs(feature_map, target_mask, feats, damping, poses_init, K, listed)
                if input_flags is not None:
                    self._caller_flags.copy_(input_flags)
                    self._caller_flags_set = True
                elif self._caller_flags_set:
                    self._caller_flags.zero_()
                    self._caller_flags_set = False
            self.run(use_mask, device_checks=validate is not False)
            history = None  # the result's copy of the records holds it
        # the result's copy is queued behind the loop before the host waits for its flags, so that its host time
        # overlaps the loop's GPU time
        result = self._result(history, input_errors=validate == "device")
        if validate is True and not differentiable:
            self._raise_for_input_errors(args)
        return result

    def _raise_for_input_errors(self, args):
        """``validate=True`` without autograd: read the device-side checks' flags (the call's one host
        synchronisation) and, where one is set, raise the host checks' ValueError for ``args`` (the call's
        inputs), or the flag's own message should the host checks pass."""
        errors = self.input_errors.cpu()
        if bool(errors.any()):
            self.check_inputs(*args, validate=True)
            raise_for_flags(errors)

    def check_inputs(self, feature_map, vertex_features, poses_init, K, damping=None, target_mask=None,
                     validate: bool = True):
        """Validate a call's inputs against this refiner; returns (concatenated features, (B,3,3) K, (B,) damping).

        Raises ValueError / TypeError naming the argument. Value checks (finite, rigid poses, intrinsics form)
        are decided with one host synchronisation."""
        return self._checked_inputs(feature_map, vertex_features, poses_init, K, damping, target_mask,
                                    validate=validate)[:3]

    def _checked_inputs(self, feature_map, vertex_features, poses_init, K, damping=None, target_mask=None,
                        validate: bool = True, reuse: bool = False):
        """:meth:`check_inputs`, plus the list of the textures' tensors. ``reuse`` (a call without value checks
        on the host, of a refiner without the tape): the textures come back as None where the refiner's buffer
        holds them already (the same tensors, not modified in place since: their version counters), and a float
        damping as a float, which saves the call its concatenation, its copy and the damping's tensor."""
        B, H, W, d = self.batch.batch, self.height, self.width, self.channels
        device = self.batch.device
        pending = _checks.Pending(enabled=validate)
        _checks.check_tensor(feature_map, "feature_map", 4, dtype=torch.float32, device=device, pending=pending)
        if tuple(feature_map.shape) != (B, H, W, d):
            raise ValueError(f"feature_map: expected shape {(B, H, W, d)} for this refiner, got {tuple(feature_map.shape)}")
        _checks.check_poses(poses_init, device=device, arg="poses_init", pending=pending)
        if poses_init.shape[0] != B:
            raise ValueError(f"poses_init: {poses_init.shape[0]} poses for a batch of {B}")
        reuse = reuse and not pending.enabled and not self.differentiable
        held = self._held_textures
        listed = self._held_list(vertex_features) if reuse and held is not None else None
        if listed is not None:  # the tensors of the last call, unchanged: checked then, held in the buffer
            feats = None
        else:
            listed = _checks.as_feature_list(vertex_features, list(self.batch.meshes), device, finite=False)
            if listed[0].shape[1] != d:
                raise ValueError(f"vertex_features: width {listed[0].shape[1]} does not match feature_map's d = {d}")
            feats = torch.cat(list(listed)) if len(listed) > 1 else listed[0]
        if pending.enabled:  # one finiteness check of the concatenated textures; the message names the culprit
            pending.add(torch.isfinite(feats).all(), lambda: _checks.first_nonfinite(listed, "vertex_features"))
        K = _checks.check_intrinsics(K, B, device=device, pending=pending)
        if K.requires_grad:
            K = K.detach()
        damping = self.options.damping if damping is None else damping
        if reuse and not isinstance(damping, torch.Tensor):
            damping = _checks.damping_value(damping)
        else:
            damping = _checks.check_damping(damping, B, device, pending)
        if target_mask is not None:
            _checks.check_tensor(target_mask, "target_mask", 3, dtype=torch.bool, device=device)
            if tuple(target_mask.shape) != (B, H, W):
                raise ValueError(f"target_mask: expected shape {(B, H, W)}, got {tuple(target_mask.shape)}")
        pending.flush()
        return feats, K, damping, listed

    def _held_list(self, vertex_features) -> list | None:
        """``vertex_features`` as the list of the textures the buffer holds (:meth:`_copy_inputs`), when it gives
        the same tensors as the call that copied them, none changed in place since (their version counters;
        shapes, dtypes and devices cannot change otherwise); else None."""
        held = self._held_textures
        if isinstance(vertex_features, torch.Tensor):
            listed = [vertex_features] * len(held)
        elif isinstance(vertex_features, (list, tuple)):
            listed = list(vertex_features) * len(held) if len(vertex_features) == 1 else list(vertex_features)
        else:
            return None
        if len(listed) != len(held) or not all(t is h and t._version == v for t, (h, v) in zip(listed, held)):
            return None
        return listed

    def linearize(self, feature_map, vertex_features, poses, K, target_mask=None) -> Linearization:
        """Render at ``poses`` and return the Gauss-Newton system there, pixel by pixel too (the production
        reduction for ``H``, ``g``, ``cost`` and its per-pixel twin for ``jacobian``, ``residual``, ``weight``).
        Needs a single-level refiner (``pyramid=(1,)``)."""
        if len(self.levels) != 1 or self.levels[0].factor != 1:
            raise ValueError("linearize: needs a refiner without pyramid (options.pyramid == (1,))")
        feats, K, damping = self.check_inputs(feature_map, vertex_features, poses, K, None, target_mask)
        B, H, W, d = self.batch.batch, self.height, self.width, self.channels
        dev, lv, opt = self.batch.device, self.levels[0], self.options
        jac = torch.zeros(B * H * W, d, 6, dtype=torch.float32, device=dev)
        resid = torch.zeros(B * H * W, d, dtype=torch.float32, device=dev)
        weight = torch.zeros(B * H * W, dtype=torch.float32, device=dev)
        use_mask = target_mask is not None
        with torch.no_grad():
            self._copy_inputs(feature_map, target_mask, feats, damping, poses, K)
        with warp_session(), on_stream(dev):
            lv.initial_reduced.zero_()
            lv.initial_cost.zero_()
            lv.add_image_baseline(wp_view(self.image_costs[:1]), use_mask)
            lv._render_and_reduce(lv.initial_work, lv.initial_pose, lv.initial_reduced, lv.initial_cost, use_mask)
            r, rule = lv.initial_work, lv.rule(use_mask)
            wp.launch(normal_eqs.pixel_jacobians, dim=B * H * W, device=wp_device(dev),
                      inputs=[r.face_id.w, lv.target_mask.w, int(use_mask), rule.region_code,
                              float(opt.max_stencil_gap), r.points.w,
                              r.features.w, lv.target.w, lv.initial_pose, lv.intrinsics, H, W,
                              int(opt.border == "replicate"), d, rule.robust_code, rule.robust_scale],
                      outputs=[wp_view(jac), wp_view(resid), wp_view(weight)])
        neq: NormalEquations = unpack_normal_equations(self.neq[0])
        selected = weight.view(B, H, W) >= 0
        return Linearization(H=neq.H, g=neq.g, cost=neq.cost, pixels=neq.count, informative=neq.informative,
                             jacobian=jac.view(B, H, W, d, 6), residual=resid.view(B, H, W, d),
                             weight=weight.view(B, H, W).clamp(min=0), selected=selected,
                             image_cost=mean_image_cost(self.image_costs[0]))

    # ------------------------------------------------------------------------------------------ internals
    def _result(self, history: torch.Tensor | None = None, input_errors: bool = False) -> RefineResult:
        """The call's :class:`RefineResult`: views of one copy of the records buffer, which the loop's last kernel
        filled (fresh tensors, one device copy, no host synchronisation). ``history``: the autograd op's output
        (a differentiable call), else the copy's; ``input_errors``: the result carries the device checks' flags."""
        with torch.no_grad():
            fields = _strided_views(self._records.clone(), self._result_layout)
        if history is not None:
            fields["history"], fields["poses"] = history, history[-1]  # the poses carry its autograd graph
        if not input_errors:
            fields["input_errors"] = None
        return RefineResult(**fields)

    def _copy_inputs(self, feature_map, target_mask, vertex_features, damping, poses_init, K, listed=None):
        """Write a call's inputs into the loop's buffers (the finest level's; the coarser levels pool them inside
        the loop): a handful of copies, whatever the number of levels. ``vertex_features`` None: the buffer holds
        them already (:meth:`_checked_inputs`); ``listed``: the tensors they were concatenated from, remembered
        for that test (a refiner without the tape); ``damping``: a (B,) tensor or a float."""
        finest = self.levels[-1]
        if vertex_features is not None:
            self.vertex_features.t.copy_(vertex_features)
            keep = listed is not None and not self.differentiable
            # the tensors themselves (compared by identity) and their version counters (bumped by every in-place
            # change)
            self._held_textures = [(t, t._version) for t in listed] if keep else None
        # each level's first damping row, which the loop only reads: a float damping is filled in when it
        # differs from the one the rows hold
        if isinstance(damping, float):
            if damping != self._damping_filled:
                self.damping_rows.index_fill_(0, self._damping_starts, damping)
                self._damping_filled = damping
        else:
            self.damping_rows.index_copy_(0, self._damping_starts, damping.expand(len(self.levels), -1))
            self._damping_filled = None
        initial, target, mask = self._input_views  # views made once: each view is a host operation per call
        initial.copy_(poses_init)
        target.copy_(feature_map)
        if target_mask is not None:
            mask.copy_(target_mask)
        torch.addcmul(self._k_shift, K, self._k_scale, out=self.intrinsics)  # (L, 1, 3, 3) x (B, 3, 3)

    def _zero_grads(self):
        """Zero every gradient buffer of the tape: one multi-tensor operation (a few fused kernels on CUDA)
        instead of one per buffer."""
        if self._gradients is None:
            grads = [self.vertex_features.grad, self.history_grad, self.neq_grad, self.damping_rows_grad,
                     self.intrinsics_grad] + [g for lv in self.levels for g in lv.gradient_buffers()]
            self._gradients = [g for g in grads if g is not None]
        torch._foreach_zero_(self._gradients)

    def _check_inputs_on_device(self):
        """``validate="device"``: per-object error flags of the inputs as copied into the buffers (the initial
        pose, the finest level's K and target, the damping of the first level, the vertex features)."""
        dev = wp_device(self.batch.device)
        B, finest = self.batch.batch, self.levels[-1]
        errors = wp_view(self.input_errors)
        wp.copy(errors, wp_view(self._caller_flags))  # the caller's flags (zero unless given), then the checks'
        wp.launch(validate.check_object_inputs, dim=B, device=dev, record_tape=False,
                  inputs=[self.levels[0].initial_pose, finest.intrinsics, wp_view(self.damping_rows[0]), errors])
        wp.launch(validate.check_finite_rows, dim=finest.target.t.shape[0], device=dev, record_tape=False,
                  inputs=[finest.target.w, finest.height * finest.width, self.batch.wp_vertex_object,
                          int(validate.BAD_FEATURE_MAP), errors])
        wp.launch(validate.check_finite_rows, dim=self.batch.num_vertices, device=dev, record_tape=False,
                  inputs=[self.vertex_features.w, 0, self.batch.wp_vertex_object, int(validate.BAD_TEXTURE),
                          errors])

    def _launch_all(self, use_mask: bool, device_checks: bool = False, side: _SideStreams | None = None):
        """The whole loop: memsets of the accumulated normal equations and image costs, the coarse levels' images
        pooled from the finest level's, each level's iterations (level k starts where level k - 1 ended: the same
        row of ``history``), then :func:`repose_warp.kernels.records.finish_loop` (convergence flags, records);
        with ``device_checks`` the inputs' value checks first and the initial pose given back to the objects they
        flag last.

        ``side`` (:class:`_SideStreams`, CUDA): the memsets, the pooling, the image baselines and the checks run on
        its setup stream and each render's rectangles on its rectangle stream, beside the loop; the loop waits for
        each level's baseline before that level's first reduction and for the setup stream before its last
        kernel. The launches and their arguments are the same, so are the results."""
        dev = wp_device(self.batch.device)
        B, finest = self.batch.batch, self.levels[-1]
        # on the setup stream after the inputs' copies: the memsets too, since the first reduction, which waits for
        # level_ready[0], is the first write into the accumulated rows
        with nullcontext() if side is None else wp.ScopedStream(side.setup, sync_enter=True):
            self._accumulated.zero_()
            self._accumulated_costs.zero_()
            for lv in self.levels:
                if lv is not finest:
                    lv.pool_from(finest, use_mask)
                if side is not None:  # without side streams each level adds its baseline itself (_Level.launch)
                    lv.add_image_baseline(lv.accumulated_costs, use_mask)
                    side.setup.record_event(side.level_ready[lv.index])
            if device_checks:
                self._check_inputs_on_device()
        for lv in self.levels:
            lv.launch(use_mask, side)
        if side is not None:
            # the join: the checks' flags (and every fork) before the last kernel
            wp.get_stream(dev).wait_stream(side.setup)
        last, before = finest.iterations_buffers[-1], finest.iterations_buffers[-2:][0]
        opt = self.options
        # one launch: the convergence flags, the initial pose given back to the objects the checks flagged, the
        # result's records
        wp.launch(records.finish_loop, dim=B, device=dev, record_tape=False,
                  inputs=[last.steps, last.status, last.accepted, before.accepted, int(finest.iterations > 1),
                          last.cost_in, last.cost_out, last.pose_in, float(opt.converge_rotation),
                          float(opt.converge_translation), float(opt.converge_cost), int(device_checks)]
                  + self._records_inputs,
                  outputs=self._records_outputs)

    def run(self, use_mask: bool = False, device_checks: bool = False):
        """Launch the loop on the buffers as they are (inputs already copied): on the CPU directly, on CUDA
        on torch's current stream, or as the captured graph on the refiner's own stream (ordered after the
        caller's stream and before its later work). ``device_checks``: with the value checks of
        ``validate="device"`` (their flags in ``input_errors``)."""
        device = self.batch.device
        with warp_session():
            if device.type != "cuda" or not self.use_graph:
                with on_stream(device):
                    self._launch_all(use_mask, device_checks)
                return
            key = (bool(use_mask), bool(device_checks))
            graph = self._graphs.get(key)
            if graph is None:
                stream = self._own_stream()
                stream.wait_stream(torch_stream(device))
                side = self._side_streams()
                with on_stream(device, stream):
                    self._launch_all(use_mask, device_checks, side)  # warm-up: loads modules outside the capture
                    with wp.ScopedCapture(device=wp_device(device), stream=stream) as capture:
                        self._launch_all(use_mask, device_checks, side)
                graph = self._graphs[key] = capture.graph
            self._replay(graph)

    def _run_recorded(self, use_mask: bool):
        """Launch all iterations under a Warp tape (differentiable refiners only), on torch's stream; returns
        what :meth:`_backward` takes. With ``graph_tape``, from the second call for a mask setting on, the tape
        is recorded once under a CUDA graph capture and the graph replayed."""
        device = self.batch.device
        key = bool(use_mask)
        if not self.graph_tape or key not in self._eager_tapes:
            tape = wp.Tape()
            with warp_session(), on_stream(device), tape:
                self._launch_all(use_mask)
            self._eager_tapes.add(key)
            return tape
        with warp_session():
            entry = self._tape_graphs.get(key)
            if entry is None:
                stream = self._own_stream()
                tape = wp.Tape()
                with on_stream(device, stream):
                    with wp.ScopedCapture(device=wp_device(device), stream=stream) as capture, tape:
                        self._launch_all(use_mask)
                entry = self._tape_graphs[key] = [tape, capture.graph, None]
            self._replay(entry[1])
        return entry

    def _side_streams(self) -> _SideStreams | None:
        """The captured loop's :class:`_SideStreams` (made on first use); None for a differentiable refiner,
        whose taped launches stay on one stream."""
        if self.differentiable:
            return None
        if self._side is None:
            self._side = _SideStreams(wp_device(self.batch.device), len(self.levels))
        return self._side

    def _own_stream(self):
        """The refiner's own Warp stream, on which its graphs are captured and replayed (made on first use)."""
        if self._stream is None:
            self._stream = wp.Stream(wp_device(self.batch.device))
        return self._stream

    def _replay(self, graph):
        """Launch a captured graph on the refiner's stream, ordered after torch's current stream's work and
        before its later work."""
        caller = torch_stream(self.batch.device)
        self._stream.wait_stream(caller)
        wp.capture_launch(graph, stream=self._stream)
        caller.wait_stream(self._stream)

    def _backward(self, recorded):
        device = self.batch.device
        with warp_session():
            if isinstance(recorded, wp.Tape):
                with on_stream(device):
                    recorded.backward()
                return
            if recorded[2] is None:  # the tape's adjoint launches, captured once
                with on_stream(device, self._stream):
                    with wp.ScopedCapture(device=wp_device(device), stream=self._stream) as capture:
                        recorded[0].backward()
                recorded[2] = capture.graph
            self._replay(recorded[2])


class _RefineFunction(torch.autograd.Function):
    """The unrolled refinement as a torch op: forward records Warp's tape, backward replays its adjoints.

    Inputs: vertex_features (V,d) (all objects concatenated), damping (B,), poses_init (B,4,4), the target mask
    (or None), K and the feature map (B,H,W,d) (the coarse levels pool it inside the loop, under the tape, so
    their gradients reach it); output: the pose history (T+1, B, 4, 4). Gradients flow to all of them: through
    each accepted step, and through the kept pose of each rejected one (a rejected candidate's render gets none).
    """

    @staticmethod
    def forward(ctx, vertex_features, damping, poses_init, mask, K, refiner, feature_map):
        refiner._copy_inputs(feature_map, mask, vertex_features, damping, poses_init, K)
        refiner._zero_grads()
        refiner._generation += 1
        refiner._awaiting_backward = True
        ctx.generation = refiner._generation
        ctx.tape = refiner._run_recorded(mask is not None)
        ctx.refiner = refiner
        ctx.shape = feature_map.shape
        return refiner.history.clone()

    @staticmethod
    def backward(ctx, grad_history):
        r = ctx.refiner
        if ctx.generation != r._generation:
            raise RuntimeError("Refiner: its buffers were reused by a later differentiable call before this "
                               "backward; use one Refiner per refinement in a graph (repose_warp.refine does)")
        r._zero_grads()
        r.history_grad.copy_(grad_history)
        r._backward(ctx.tape)
        r._awaiting_backward = False
        # each level starts from the call's damping: its gradient is the sum over the levels' first rows
        damping = r.damping_rows_grad.index_select(0, r._damping_starts).sum(0)
        return (r.vertex_features.grad.clone(), damping, r.history_grad[0].clone(), None, None, None,
                r.levels[-1].target.grad.view(ctx.shape).clone())
