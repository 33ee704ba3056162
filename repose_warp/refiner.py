"""``Refiner``: persistent buffers and the launch sequence of the unrolled LM loop for one batch layout.

A :class:`Refiner` is built for one :class:`~repose_warp.MeshBatch`, one image size, one feature width and one
:class:`~repose_warp.LMOptions`; calling it refines B poses against a feature map. Reuse it in a loop: its
buffers stay allocated and on CUDA the whole loop is captured once as a CUDA graph and replayed (inputs are
copied into the graph's buffers first). A Refiner is not shared between threads or streams: build one per
thread (its calls also hold a process-wide launch lock, see :mod:`repose_warp._warp`).

Per iteration ``i`` (:class:`IterationBuffers`): render at ``history[i]`` (:class:`~repose_warp.render.RenderBuffers`),
central-difference gradients (``grad_u``, ``grad_v``), reduced normal equations (``normal_eqs[i]``), then the
damped solve and pose update into ``history[i + 1]``, ``steps[i]``, ``status[i]``.

``differentiable=True`` (training): every iteration gets its own render and gradient buffers, each float
buffer with a gradient buffer, so that Warp's tape replays the adjoints against the values each iteration
really used; a call whose inputs require grad runs as a ``torch.autograd.Function``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import torch
import warp as wp

from . import _checks
from ._warp import DeviceArray, on_stream, torch_stream, warp_session, wp_device, wp_view
from .batch import MeshBatch
from .kernels import gradient, normal_eqs, solve
from .kernels.solve import STEP_CLIPPED, STEP_EMPTY, STEP_OK, STEP_SINGULAR
from .lm import LMOptions, NormalEquations, residual_and_count, unpack_normal_equations
from .render import RenderBuffers

logger = logging.getLogger("repose_warp.refine")

__all__ = ["Refiner", "RefineResult", "Linearization", "IterationBuffers", "STEP_OK", "STEP_EMPTY",
           "STEP_SINGULAR", "STEP_CLIPPED"]

BLOCK_DIM = 256  # threads per block of the normal-equation reduction


@dataclass
class RefineResult:
    """Outputs of a refinement (tensors on the inputs' device).

    Attributes:
        poses: (B, 4, 4) refined object-to-camera poses.
        history: (iterations + 1, B, 4, 4) the pose before each iteration, then the final pose.
        residuals: (iterations, B) mean squared feature residual ``|F_inp - F_rend|^2`` (summed over
            channels) over the selected pixels, at the pose each iteration started from.
        pixels: (iterations, B) int number of selected pixels per iteration.
        status: (iterations, B) int step status: ``STEP_OK`` 0, ``STEP_EMPTY`` 1 (too few pixels, pose kept),
            ``STEP_SINGULAR`` 2 (singular system, pose kept), ``STEP_CLIPPED`` 3 (step shortened).
        steps: (iterations, B, 6) the increments taken, ``(omega [rad], tau [m])``.
    """

    poses: torch.Tensor
    history: torch.Tensor
    residuals: torch.Tensor
    pixels: torch.Tensor
    status: torch.Tensor
    steps: torch.Tensor

    @property
    def failed(self) -> torch.Tensor:
        """(B,) bool: objects whose every step was empty or singular (pose left unchanged)."""
        return ((self.status == STEP_EMPTY) | (self.status == STEP_SINGULAR)).all(0)


@dataclass
class Linearization:
    """The LM system at one pose, for inspection and tests (see :meth:`Refiner.linearize`).

    Attributes:
        H: (B, 6, 6) float64 ``sum J^T J`` over the selected pixels, increment order ``(omega, tau)``.
        g: (B, 6) float64 ``sum J^T e``.
        cost: (B,) float64 ``sum |e|^2``; pixels: (B,) int64 number of selected pixels.
        jacobian: (B, H, W, d, 6) float32 per-pixel ``J = dF_rend / dxi`` (zeros where not selected).
        residual: (B, H, W, d) float32 ``e = F_inp - F_rend`` (zeros where not selected).
        selected: (B, H, W) bool, the pixels the region rule selected.
    """

    H: torch.Tensor
    g: torch.Tensor
    cost: torch.Tensor
    pixels: torch.Tensor
    jacobian: torch.Tensor
    residual: torch.Tensor
    selected: torch.Tensor


@dataclass
class WorkBuffers:
    """The images one iteration computes: the render and the central-difference gradients (pixels, d)."""

    render: RenderBuffers
    grad_u: DeviceArray
    grad_v: DeviceArray


@dataclass
class IterationBuffers:
    """Warp views of what iteration ``i`` reads and writes (``work`` is shared by all iterations unless the
    refiner is differentiable)."""

    work: WorkBuffers
    pose_in: wp.array  # (B,) mat44, history[i]
    pose_out: wp.array  # (B,) mat44, history[i + 1]
    normal_eqs: wp.array  # (B,) vec29
    steps: wp.array  # (B,) spatial_vector
    status: wp.array  # (B,) int32


class Refiner:
    """The unrolled LM refinement of a fixed batch layout, reusable in a loop.

    Args:
        meshes: a :class:`~repose_warp.MeshBatch` (its device is used) or a Mesh / list of meshes, packed on
            ``device``.
        image_size: (H, W) of the feature maps it will be called with.
        channels: feature width d.
        options: :class:`~repose_warp.LMOptions` (iterations, region, trust region, ...).
        device: torch device when ``meshes`` is not a MeshBatch (default: cpu).
        differentiable: keep per-iteration buffers and gradients for autograd (training).
        use_graph: capture and replay the loop as a CUDA graph (default: True on CUDA; ignored on the CPU).

    Call: ``refiner(feature_map, vertex_features, poses_init, K, damping=None, target_mask=None)`` with the
    shapes of :func:`repose_warp.refine`; returns a :class:`RefineResult` whose tensors are fresh copies.
    """

    def __init__(self, meshes, image_size, channels: int, options: LMOptions | None = None, device=None,
                 differentiable: bool = False, use_graph: bool | None = None):
        if isinstance(meshes, MeshBatch):
            if device is not None and torch.device(device) != meshes.device:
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
        B, n, iters = batch.batch, batch.batch * H * W, self.options.iterations

        def array(shape, **kw):
            return DeviceArray(shape, dev, differentiable=self.differentiable, **kw)

        self.target = array((n, channels))
        self.target_mask = array((n,), dtype=torch.uint8, fill=1)
        self.vertex_features = array((batch.num_vertices, channels))
        self.intrinsics = array((B, 3, 3), wp_dtype=wp.mat33)
        self.damping = array((B,))
        self.history = torch.empty(iters + 1, B, 4, 4, dtype=torch.float32, device=dev)
        self.history_grad = torch.zeros_like(self.history) if self.differentiable else None
        self.normal_eqs = torch.zeros(iters, B, normal_eqs.NORMAL_EQ_SIZE, dtype=torch.float32, device=dev)
        self.normal_eqs_grad = torch.zeros_like(self.normal_eqs) if self.differentiable else None
        self.steps = torch.zeros(iters, B, 6, dtype=torch.float32, device=dev)
        self.status = torch.zeros(iters, B, dtype=torch.int32, device=dev)
        self.pixels_padded = int(math.ceil(H * W / BLOCK_DIM) * BLOCK_DIM)
        self.accumulate = normal_eqs.make_normal_equations_kernel(channels)

        def work():
            return WorkBuffers(RenderBuffers(batch, H, W, channels, self.differentiable),
                               array((n, channels)), array((n, channels)))

        def grad(g, i):
            return None if g is None else g[i]

        works = [work() for _ in range(iters if self.differentiable else 1)]
        pose_views = [wp_view(self.history[i], wp.mat44, grad(self.history_grad, i)) for i in range(iters + 1)]
        self.iteration_buffers = [
            IterationBuffers(
                work=works[i if self.differentiable else 0], pose_in=pose_views[i], pose_out=pose_views[i + 1],
                normal_eqs=wp_view(self.normal_eqs[i], normal_eqs.vec29, grad(self.normal_eqs_grad, i)),
                steps=wp_view(self.steps[i], wp.spatial_vector), status=wp_view(self.status[i]))
            for i in range(iters)]
        self._graphs = {}  # use_target_mask -> captured graph
        self._stream = None
        self._generation = 0  # counts differentiable forwards, so a stale backward is detected
        self._awaiting_backward = False

    @property
    def busy(self) -> bool:
        """True while a differentiable call's tape awaits its backward (its buffers must not be reused yet)."""
        return self._awaiting_backward

    def __repr__(self) -> str:
        return (f"Refiner({self.batch.batch} objects, {self.height}x{self.width}x{self.channels}, {self.options}, "
                f"{self.batch.device}{', differentiable' if self.differentiable else ''})")

    # ----------------------------------------------------------------------------------------------- calls
    def __call__(self, feature_map, vertex_features, poses_init, K, damping=None, target_mask=None) -> RefineResult:
        feats, K, damping = self.check_inputs(feature_map, vertex_features, poses_init, K, damping, target_mask)
        use_mask = target_mask is not None
        differentiable = self.differentiable and torch.is_grad_enabled() and any(
            t.requires_grad for t in (feature_map, feats, damping, poses_init))
        if differentiable:
            history = _RefineFunction.apply(feature_map, feats, damping, poses_init, target_mask, K, self)
        else:
            with torch.no_grad():
                self._copy_inputs(feature_map, feats, damping, poses_init, target_mask, K)
            self.run(use_mask)
            history = self.history.clone()
        return self._result(history)

    def check_inputs(self, feature_map, vertex_features, poses_init, K, damping=None, target_mask=None):
        """Validate a call's inputs against this refiner; returns (concatenated features, (B,3,3) K, (B,) damping).

        Raises ValueError / TypeError naming the argument. Value checks (finite, rigid poses, intrinsics form)
        are decided with one host synchronisation."""
        B, H, W, d = self.batch.batch, self.height, self.width, self.channels
        device = self.batch.device
        pending = _checks.Pending()
        _checks.check_tensor(feature_map, "feature_map", 4, dtype=torch.float32, device=device, pending=pending)
        if tuple(feature_map.shape) != (B, H, W, d):
            raise ValueError(f"feature_map: expected shape {(B, H, W, d)} for this refiner, got {tuple(feature_map.shape)}")
        _checks.check_poses(poses_init, device=device, arg="poses_init", pending=pending)
        if poses_init.shape[0] != B:
            raise ValueError(f"poses_init: {poses_init.shape[0]} poses for a batch of {B}")
        feats = _checks.as_feature_list(vertex_features, list(self.batch.meshes), device, pending=pending)
        if feats[0].shape[1] != d:
            raise ValueError(f"vertex_features: width {feats[0].shape[1]} does not match feature_map's d = {d}")
        feats = torch.cat(list(feats)) if len(feats) > 1 else feats[0]
        K = _checks.check_intrinsics(K, B, device=device, pending=pending).detach()
        damping = _checks.check_damping(self.options.damping if damping is None else damping, B, device, pending)
        if target_mask is not None:
            _checks.check_tensor(target_mask, "target_mask", 3, dtype=torch.bool, device=device)
            if tuple(target_mask.shape) != (B, H, W):
                raise ValueError(f"target_mask: expected shape {(B, H, W)}, got {tuple(target_mask.shape)}")
        pending.flush()
        return feats, K, damping

    def linearize(self, feature_map, vertex_features, poses, K, target_mask=None) -> Linearization:
        """Render at ``poses`` and return the Gauss-Newton system of the first iteration, pixel by pixel too
        (the production reduction for ``H``, ``g`` and its per-pixel twin for ``jacobian``, ``residual``)."""
        feats, K, damping = self.check_inputs(feature_map, vertex_features, poses, K, None, target_mask)
        B, H, W, d = self.batch.batch, self.height, self.width, self.channels
        dev = self.batch.device
        jac = torch.zeros(B * H * W, d, 6, dtype=torch.float32, device=dev)
        resid = torch.zeros(B * H * W, d, dtype=torch.float32, device=dev)
        sel = torch.zeros(B * H * W, dtype=torch.int32, device=dev)
        use_mask = target_mask is not None
        with torch.no_grad():
            self._copy_inputs(feature_map, feats, damping, poses, target_mask, K)
        with warp_session(), on_stream(dev):
            it = self.iteration_buffers[0]
            self._launch_iteration(0, use_mask)
            r = it.work.render
            wp.launch(normal_eqs.pixel_jacobians, dim=(B * H * W, d), device=wp_device(dev),
                      inputs=[r.face_id.w, self.target_mask.w, int(use_mask), self.options.region_code, r.points.w,
                              r.features.w, self.target.w, it.work.grad_u.w, it.work.grad_v.w, it.pose_in,
                              self.intrinsics.w, H, W],
                      outputs=[wp_view(jac), wp_view(resid), wp_view(sel)])
        neq: NormalEquations = unpack_normal_equations(self.normal_eqs[0])
        return Linearization(H=neq.H, g=neq.g, cost=neq.cost, pixels=neq.count, jacobian=jac.view(B, H, W, d, 6),
                             residual=resid.view(B, H, W, d), selected=sel.view(B, H, W) > 0)

    # ------------------------------------------------------------------------------------------ internals
    def _result(self, history: torch.Tensor) -> RefineResult:
        residuals, pixels = residual_and_count(self.normal_eqs.detach())
        result = RefineResult(poses=history[-1], history=history, residuals=residuals.clone(), pixels=pixels,
                              status=self.status.clone().to(torch.int64), steps=self.steps.clone())
        if logger.isEnabledFor(logging.INFO):
            failed = result.failed
            if bool(failed.any()):
                logger.info("refine: objects %s kept their initial pose (empty or singular system)",
                            torch.nonzero(failed).flatten().tolist())
        return result

    def _copy_inputs(self, feature_map, vertex_features, damping, poses_init, target_mask, K):
        B, H, W, d = feature_map.shape
        self.target.t.copy_(feature_map.reshape(B * H * W, d))
        if target_mask is not None:
            self.target_mask.t.copy_(target_mask.reshape(-1))
        self.vertex_features.t.copy_(vertex_features)
        self.intrinsics.t.copy_(K)
        self.damping.t.copy_(damping)
        self.history[0].copy_(poses_init)

    def _arrays(self) -> list[DeviceArray]:
        arrays = [self.target, self.target_mask, self.vertex_features, self.intrinsics, self.damping]
        for work in {id(it.work): it.work for it in self.iteration_buffers}.values():
            arrays += work.render.arrays() + [work.grad_u, work.grad_v]
        return arrays

    def _zero_grads(self):
        for a in self._arrays():
            a.zero_grad()
        self.history_grad.zero_()
        self.normal_eqs_grad.zero_()

    def _launch_iteration(self, i: int, use_mask: bool):
        opt, it, dev = self.options, self.iteration_buffers[i], wp_device(self.batch.device)
        r = it.work.render
        r.launch(it.pose_in, self.intrinsics.w, self.vertex_features.w, float(opt.near), 0.0)
        wp.launch(gradient.central_differences, dim=(r.num_pixels, self.channels), device=dev,
                  inputs=[r.features.w, self.height, self.width, it.work.grad_u.w, it.work.grad_v.w])
        it.normal_eqs.zero_()
        wp.launch(self.accumulate, dim=self.batch.batch * self.pixels_padded, block_dim=BLOCK_DIM, device=dev,
                  inputs=[r.face_id.w, self.target_mask.w, int(use_mask), opt.region_code, r.points.w,
                          r.features.w, self.target.w, it.work.grad_u.w, it.work.grad_v.w, it.pose_in,
                          self.intrinsics.w, self.height, self.width, self.pixels_padded, it.normal_eqs])
        wp.launch(solve.solve_and_update, dim=self.batch.batch, device=dev,
                  inputs=[it.normal_eqs, self.damping.w, float(opt.min_pixels), float(opt.max_rotation),
                          float(opt.max_translation), it.pose_in, it.pose_out, it.steps, it.status])

    def _launch_all(self, use_mask: bool):
        for i in range(len(self.iteration_buffers)):
            self._launch_iteration(i, use_mask)

    def run(self, use_mask: bool = False):
        """Launch the loop on the buffers as they are (inputs already copied): on the CPU directly, on CUDA
        on torch's current stream, or as the captured graph on the refiner's own stream (ordered after the
        caller's stream and before its later work)."""
        device = self.batch.device
        with warp_session():
            if device.type != "cuda" or not self.use_graph:
                with on_stream(device):
                    self._launch_all(use_mask)
                return
            caller = torch_stream(device)
            graph = self._graphs.get(use_mask)
            if graph is None:
                if self._stream is None:
                    self._stream = wp.Stream(wp_device(device))
                self._stream.wait_stream(caller)
                with on_stream(device, self._stream):
                    self._launch_all(use_mask)  # warm-up: loads modules outside the capture
                    with wp.ScopedCapture(device=wp_device(device), stream=self._stream) as capture:
                        self._launch_all(use_mask)
                graph = self._graphs[use_mask] = capture.graph
            self._stream.wait_stream(caller)
            wp.capture_launch(graph, stream=self._stream)
            caller.wait_stream(self._stream)

    def _run_recorded(self, use_mask: bool) -> wp.Tape:
        """Launch all iterations under a Warp tape (differentiable refiners only), on torch's stream."""
        tape = wp.Tape()
        with warp_session(), on_stream(self.batch.device), tape:
            self._launch_all(use_mask)
        return tape

    def _backward(self, tape: wp.Tape):
        with warp_session(), on_stream(self.batch.device):
            tape.backward()


class _RefineFunction(torch.autograd.Function):
    """The unrolled refinement as a torch op: forward records Warp's tape, backward replays its adjoints.

    Inputs: feature_map (B,H,W,d), vertex_features (V,d) (all objects concatenated), damping (B,),
    poses_init (B,4,4); output: the pose history (iterations+1, B, 4, 4). Gradients flow to all four.
    """

    @staticmethod
    def forward(ctx, feature_map, vertex_features, damping, poses_init, target_mask, K, refiner):
        refiner._copy_inputs(feature_map, vertex_features, damping, poses_init, target_mask, K)
        refiner._zero_grads()
        refiner._generation += 1
        refiner._awaiting_backward = True
        ctx.generation = refiner._generation
        ctx.tape = refiner._run_recorded(target_mask is not None)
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
        return (r.target.grad.view(ctx.shape).clone(), r.vertex_features.grad.clone(), r.damping.grad.clone(),
                r.history_grad[0].clone(), None, None, None)
