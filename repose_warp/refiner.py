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
import weakref
from dataclasses import dataclass

import torch
import warp as wp

from . import _checks
from ._warp import DeviceArray, on_stream, torch_stream, warp_session, wp_device, wp_view
from .batch import MeshBatch
from .kernels import gradient, normal_eqs, solve
from .kernels.solve import STEP_CLIPPED, STEP_EMPTY, STEP_OK, STEP_SINGULAR
from .lm import LMOptions, NormalEquations, image_cost, pyramid_levels, residual_and_count, unpack_normal_equations
from .render import RenderBuffers

logger = logging.getLogger("repose_warp.refine")

__all__ = ["Refiner", "RefineResult", "Linearization", "IterationBuffers", "STEP_OK", "STEP_EMPTY",
           "STEP_SINGULAR", "STEP_CLIPPED"]

BLOCK_DIM = 256  # threads per block of the normal-equation reduction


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
        gained: (T, B) bool, the proposed step was lengthened by ``LMOptions.coarse_gain`` (a coarse level
            before its first rejection, with a pixel rule that includes the silhouette).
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

    @property
    def failed(self) -> torch.Tensor:
        """(B,) bool: objects whose every step was empty or singular (pose left unchanged)."""
        return ((self.status == STEP_EMPTY) | (self.status == STEP_SINGULAR)).all(0)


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
class WorkBuffers:
    """The images one render computes: the render and the central-difference gradients (pixels, d)."""

    render: RenderBuffers
    grad_u: DeviceArray
    grad_v: DeviceArray


@dataclass
class IterationBuffers:
    """Warp views of what iteration ``i`` of a level reads and writes. ``work`` holds the candidate's render
    (shared by all iterations unless the refiner is differentiable)."""

    work: WorkBuffers
    pose_in: wp.array  # (B,) mat44, history[i]
    candidate: wp.array  # (B,) mat44, the pose the step proposes
    pose_out: wp.array  # (B,) mat44, history[i + 1]
    current_in: wp.array  # (B,) vec32, normal equations at history[i]
    reduced: wp.array  # (B,) vec32, normal equations at the candidate
    current_out: wp.array  # (B,) vec32, normal equations at history[i + 1]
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
    """(B, H, W, d) features and optional (B, H, W) bool mask averaged over ``factor x factor`` blocks (the mask
    keeps the blocks that are at least half inside)."""
    if factor == 1:
        return feature_map, target_mask
    f = torch.nn.functional.avg_pool2d(feature_map.permute(0, 3, 1, 2), factor).permute(0, 2, 3, 1).contiguous()
    m = None
    if target_mask is not None:
        m = torch.nn.functional.avg_pool2d(target_mask[:, None].float(), factor)[:, 0] >= 0.5
    return f, m


class _Level:
    """Buffers and launches of one pyramid level (one image size, its iterations)."""

    def __init__(self, refiner: "Refiner", factor: int, iterations: int):
        # a weak reference: a cycle level <-> refiner would keep the buffers alive until a full garbage collection
        r = self.refiner = weakref.proxy(refiner)
        batch, dev, d = r.batch, r.batch.device, r.channels
        self.factor, self.iterations = factor, iterations
        self.position = "single"  # or "coarse" / "finest" of a pyramid (set by the refiner)
        self.height, self.width = r.height // factor, r.width // factor
        B, n, T, diff = batch.batch, batch.batch * self.height * self.width, iterations, r.differentiable

        def array(shape, **kw):
            return DeviceArray(shape, dev, differentiable=diff, **kw)

        self.target = array((n, d))
        self.target_mask = array((n,), dtype=torch.uint8, fill=1)
        self.intrinsics = array((B, 3, 3), wp_dtype=wp.mat33)
        self.history = torch.zeros(T + 1, B, 4, 4, dtype=torch.float32, device=dev)
        self.candidates = torch.zeros(T, B, 4, 4, dtype=torch.float32, device=dev)
        self.reduced = torch.zeros(T + 1, B, normal_eqs.NORMAL_EQ_SIZE, dtype=torch.float32, device=dev)
        self.current = torch.zeros(T, B, normal_eqs.NORMAL_EQ_SIZE, dtype=torch.float32, device=dev)
        self.damping = torch.zeros(T + 1, B, dtype=torch.float32, device=dev)
        self.steps = torch.zeros(T, B, 6, dtype=torch.float32, device=dev)
        self.status = torch.zeros(T, B, dtype=torch.int32, device=dev)
        self.accepted = torch.zeros(T, B, dtype=torch.int32, device=dev)
        self.gained = torch.zeros(T, B, dtype=torch.int32, device=dev)
        self._ones = torch.ones(B, dtype=torch.int32, device=dev)  # "before" the level's first iteration
        self.grads = {name: torch.zeros_like(getattr(self, name)) if diff else None
                      for name in ("history", "candidates", "reduced", "current", "damping")}
        self.pixels_padded = int(math.ceil(self.height * self.width / BLOCK_DIM) * BLOCK_DIM)

        def view(name, k, dtype=None):
            g = self.grads[name]
            return wp_view(getattr(self, name)[k], dtype, None if g is None else g[k])

        def work():
            return WorkBuffers(RenderBuffers(batch, self.height, self.width, d, diff), array((n, d)), array((n, d)))

        works = [work() for _ in range(T + 1 if diff else 1)]
        self.initial_work = works[0]
        self.initial_pose = view("history", 0, wp.mat44)
        self.initial_reduced = view("reduced", 0, normal_eqs.vec32)
        self.initial_damping = view("damping", 0)
        # normal equations at history[k]: the initial reduction for k = 0, then what each accept kernel kept
        current_out = [view("current", k, normal_eqs.vec32) for k in range(T)]
        current_in = [self.initial_reduced] + current_out[:-1]
        self.iterations_buffers = [
            IterationBuffers(
                work=works[k + 1 if diff else 0], pose_in=view("history", k, wp.mat44),
                candidate=view("candidates", k, wp.mat44), pose_out=view("history", k + 1, wp.mat44),
                current_in=current_in[k], reduced=view("reduced", k + 1, normal_eqs.vec32), current_out=current_out[k],
                damping_in=view("damping", k), damping_out=view("damping", k + 1),
                steps=wp_view(self.steps[k], wp.spatial_vector), status=wp_view(self.status[k]),
                accepted=wp_view(self.accepted[k]),
                gained_before=wp_view(self.gained[k - 1] if k else self._ones),
                accepted_before=wp_view(self.accepted[k - 1] if k else self._ones), gained=wp_view(self.gained[k]))
            for k in range(T)]

    def arrays(self) -> list[DeviceArray]:
        out = [self.target, self.target_mask, self.intrinsics]
        works = {id(it.work): it.work for it in self.iterations_buffers}
        works[id(self.initial_work)] = self.initial_work
        for w in works.values():
            out += w.render.arrays() + [w.grad_u, w.grad_v]
        return out

    def zero_grads(self):
        for a in self.arrays():
            a.zero_grad()
        for g in self.grads.values():
            if g is not None:
                g.zero_()

    def current_costs(self) -> torch.Tensor:
        """(T + 1, B, NORMAL_EQ_SIZE): the normal equations at each pose of this level's history."""
        return torch.cat([self.reduced[:1], self.current])

    # -------------------------------------------------------------------------------------------- launches
    def rule(self, use_mask: bool):
        """This level's pixel rule and M-estimator (:meth:`LMOptions.level_rule`)."""
        return self.refiner.options.level_rule(use_mask, self.position)

    def _render_and_reduce(self, work: WorkBuffers, pose: wp.array, out: wp.array, use_mask: bool):
        r, opt = self.refiner, self.refiner.options
        rule = self.rule(use_mask)
        dev = wp_device(r.batch.device)
        ren = work.render
        ren.launch(pose, self.intrinsics.w, r.vertex_features.w, float(opt.near), 0.0)
        wp.launch(gradient.central_differences, dim=(ren.num_pixels, r.channels), device=dev,
                  inputs=[ren.features.w, self.height, self.width, int(opt.border == "replicate"), work.grad_u.w,
                          work.grad_v.w])
        out.zero_()
        wp.launch(r.accumulate, dim=r.batch.batch * self.pixels_padded, block_dim=BLOCK_DIM, device=dev,
                  inputs=[ren.face_id.w, self.target_mask.w, int(use_mask), rule.region_code, ren.points.w,
                          ren.features.w, self.target.w, work.grad_u.w, work.grad_v.w, pose, self.intrinsics.w,
                          self.height, self.width, self.pixels_padded, rule.robust_code, rule.robust_scale,
                          float(opt.min_gradient), out])

    def launch(self, use_mask: bool):
        """Initial reduction, then per iteration: solve, render and reduce the candidate, accept or reject."""
        r, opt = self.refiner, self.refiner.options
        dev, B = wp_device(r.batch.device), r.batch.batch
        self._render_and_reduce(self.initial_work, self.initial_pose, self.initial_reduced, use_mask)
        silhouette = self.rule(use_mask).silhouette
        for it in self.iterations_buffers:
            # the finest level, and pixel rules without the silhouette, take the plain step (LMOptions.coarse_gain)
            gain = float(opt.coarse_gain) if self.factor > 1 and silhouette else 1.0
            wp.launch(solve.solve_step, dim=B, device=dev,
                      inputs=[it.current_in, it.damping_in, float(opt.min_pixels), float(opt.min_rcond),
                              float(opt.max_rotation), float(opt.max_translation), gain, it.gained_before,
                              it.accepted_before, it.pose_in, it.candidate, it.steps, it.status, it.gained])
            self._render_and_reduce(it.work, it.candidate, it.reduced, use_mask)
            wp.launch(solve.accept_step, dim=B, device=dev,
                      inputs=[it.current_in, it.reduced, it.pose_in, it.candidate, it.damping_in, it.status,
                              int(opt.step_control), float(opt.min_pixels), float(opt.damping_factor),
                              DAMPING_MIN, DAMPING_MAX, it.pose_out, it.current_out, it.damping_out, it.accepted])


DAMPING_MIN, DAMPING_MAX = 1e-6, 1e6  # range of the adapted Marquardt factor
MIN_LEVEL_SIZE = 16  # pixels: coarser pyramid levels are skipped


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

    Call: ``refiner(feature_map, vertex_features, poses_init, K, damping=None, target_mask=None)`` with the
    shapes of :func:`repose_warp.refine`; returns a :class:`RefineResult` whose tensors are fresh copies.

    Per pyramid level the loop reduces the normal equations at the initial pose, then each iteration solves the
    damped system for a candidate, renders and reduces at the candidate, and keeps or takes it
    (:func:`repose_warp.kernels.solve.accept_step`); an accepted candidate's normal equations serve the next
    iteration, so every iteration costs one render.
    """

    def __init__(self, meshes, image_size, channels: int, options: LMOptions | None = None, device=None,
                 differentiable: bool = False, use_graph: bool | None = None):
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
        self.damping = DeviceArray((batch.batch,), dev, differentiable=self.differentiable)
        self.accumulate = normal_eqs.make_normal_equations_kernel(channels)
        # levels whose image would be smaller than MIN_LEVEL_SIZE pixels are skipped (their iterations go to the others)
        factors = tuple(f for f in self.options.pyramid if min(H, W) // f >= MIN_LEVEL_SIZE) or (1,)
        self.levels = [_Level(self, f, t) for f, t in pyramid_levels(self.options.iterations, factors,
                                                                          self.options.pyramid_split)]
        if len(self.levels) > 1:  # LMOptions.level_rule: which pixels each level uses
            for lv in self.levels[:-1]:
                lv.position = "coarse"
            self.levels[-1].position = "finest"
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
    def __call__(self, feature_map, vertex_features, poses_init, K, damping=None, target_mask=None,
                 validate: bool = True) -> RefineResult:
        """Refine (see the class docstring). ``validate=False`` skips the value checks (finite inputs, rigid
        poses, the intrinsics' form, damping >= 0) and with them the call's one host synchronisation: for a
        refiner replayed in a loop on inputs known to be valid (invalid ones then give undefined results);
        shapes, dtypes and devices are checked either way."""
        feats, K, damping = self.check_inputs(feature_map, vertex_features, poses_init, K, damping, target_mask,
                                              validate)
        use_mask = target_mask is not None
        differentiable = self.differentiable and torch.is_grad_enabled() and any(
            t.requires_grad for t in (feature_map, feats, damping, poses_init))
        if differentiable:
            targets, masks = self._level_inputs(feature_map, target_mask)
            history = _RefineFunction.apply(feats, damping, poses_init, masks, K, self, *targets)
        else:
            with torch.no_grad():
                self._copy_inputs(*self._level_inputs(feature_map, target_mask), feats, damping, poses_init, K)
            self.run(use_mask)
            history = self._history()
        return self._result(history)

    def check_inputs(self, feature_map, vertex_features, poses_init, K, damping=None, target_mask=None,
                     validate: bool = True):
        """Validate a call's inputs against this refiner; returns (concatenated features, (B,3,3) K, (B,) damping).

        Raises ValueError / TypeError naming the argument. Value checks (finite, rigid poses, intrinsics form)
        are decided with one host synchronisation."""
        B, H, W, d = self.batch.batch, self.height, self.width, self.channels
        device = self.batch.device
        pending = _checks.Pending(enabled=validate)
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
            self._copy_inputs([feature_map], [target_mask], feats, damping, poses, K)
        with warp_session(), on_stream(dev):
            lv._render_and_reduce(lv.initial_work, lv.initial_pose, lv.initial_reduced, use_mask)
            work = lv.initial_work
            r, rule = work.render, lv.rule(use_mask)
            wp.launch(normal_eqs.pixel_jacobians, dim=B * H * W, device=wp_device(dev),
                      inputs=[r.face_id.w, lv.target_mask.w, int(use_mask), rule.region_code, r.points.w,
                              r.features.w, lv.target.w, work.grad_u.w, work.grad_v.w, lv.initial_pose,
                              lv.intrinsics.w, H, W, d, rule.robust_code, rule.robust_scale],
                      outputs=[wp_view(jac), wp_view(resid), wp_view(weight)])
        neq: NormalEquations = unpack_normal_equations(lv.reduced[0])
        selected = weight.view(B, H, W) >= 0
        return Linearization(H=neq.H, g=neq.g, cost=neq.cost, pixels=neq.count, informative=neq.informative,
                             jacobian=jac.view(B, H, W, d, 6), residual=resid.view(B, H, W, d),
                             weight=weight.view(B, H, W).clamp(min=0), selected=selected,
                             image_cost=neq.image_cost)

    # ------------------------------------------------------------------------------------------ internals
    def _history(self) -> torch.Tensor:
        return torch.cat([self.levels[0].history[:1]] + [lv.history[1:] for lv in self.levels]).clone()

    def _result(self, history: torch.Tensor) -> RefineResult:
        opt = self.options
        with torch.no_grad():
            per_level = [lv.current_costs() for lv in self.levels]
            # at the pose each iteration started from, on that iteration's level; then the final pose
            starts = torch.cat([c[:-1] for c in per_level])  # (T, B, NORMAL_EQ_SIZE)
            costs = torch.cat([starts, per_level[-1][-1:]])  # (T + 1, B, NORMAL_EQ_SIZE)
            residuals, pixels = residual_and_count(starts)
            mean_costs = image_cost(costs)
            status = torch.cat([lv.status for lv in self.levels]).to(torch.int64)
            steps = torch.cat([lv.steps for lv in self.levels])
            accepted = torch.cat([lv.accepted for lv in self.levels]).bool()
            gained = torch.cat([lv.gained for lv in self.levels]).bool()
            damping = torch.cat([lv.damping[:-1] for lv in self.levels])
            level = torch.cat([torch.full((lv.iterations,), lv.factor, dtype=torch.int64) for lv in self.levels])
            # convergence on the finest level: a small last proposed step, or a small relative cost change
            last = self.levels[-1]
            depth = last.history[-2, :, 2, 3].abs()
            small_step = ((last.steps[-1, :, :3].norm(dim=-1) < opt.converge_rotation)
                          & (last.steps[-1, :, 3:].norm(dim=-1) < opt.converge_translation * depth))
            lc = image_cost(last.current_costs())
            change = (lc[-2] - lc[-1]).abs() / lc[-2].abs().clamp(min=1e-30)
            small_change = last.accepted[-1].bool() & (change < opt.converge_cost)
            taken = (last.status[-1] == STEP_OK) | (last.status[-1] == STEP_CLIPPED)
            # or no step near the pose lowers the cost: the last two were rejected (damping raised in between)
            stuck = (~last.accepted[-2:].bool()).all(0) if last.iterations >= 2 else torch.zeros_like(taken)
            converged = taken & (small_step | small_change | stuck)
        result = RefineResult(poses=history[-1], history=history, residuals=residuals.clone(), pixels=pixels,
                              status=status, steps=steps, accepted=accepted, damping=damping, costs=mean_costs,
                              converged=converged, level=level.to(history.device), gained=gained)
        if logger.isEnabledFor(logging.INFO):
            failed = result.failed
            if bool(failed.any()):
                logger.info("refine: objects %s kept their initial pose (empty or singular system)",
                            torch.nonzero(failed).flatten().tolist())
        return result

    def _level_inputs(self, feature_map, target_mask) -> tuple[list, list]:
        """The feature map and mask of every level (average-pooled; the finest level's are the inputs)."""
        pooled = [pool_level(feature_map, target_mask, lv.factor) for lv in self.levels]
        return [p[0] for p in pooled], [p[1] for p in pooled]

    def _copy_inputs(self, targets, masks, vertex_features, damping, poses_init, K):
        B = self.batch.batch
        self.vertex_features.t.copy_(vertex_features)
        self.damping.t.copy_(damping)
        self.levels[0].history[0].copy_(poses_init)
        for lv, fmap, mask in zip(self.levels, targets, masks):
            lv.target.t.copy_(fmap.reshape(-1, self.channels))
            if mask is not None:
                lv.target_mask.t.copy_(mask.reshape(-1))
            lv.intrinsics.t.copy_(scale_intrinsics(K, lv.factor).expand(B, 3, 3))

    def _arrays(self) -> list[DeviceArray]:
        return [self.vertex_features, self.damping] + [a for lv in self.levels for a in lv.arrays()]

    def _zero_grads(self):
        self.vertex_features.zero_grad()
        self.damping.zero_grad()
        for lv in self.levels:
            lv.zero_grads()

    def _launch_all(self, use_mask: bool):
        dev = wp_device(self.batch.device)
        B = self.batch.batch
        for k, lv in enumerate(self.levels):
            # each level starts from the previous level's final pose and from the input damping
            source = self.levels[k - 1].iterations_buffers[-1].pose_out if k else None
            if source is not None:
                wp.launch(solve.copy_poses, dim=B, device=dev, inputs=[source], outputs=[lv.initial_pose])
            wp.launch(solve.copy_floats, dim=B, device=dev, inputs=[self.damping.w], outputs=[lv.initial_damping])
            lv.launch(use_mask)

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

    Inputs: vertex_features (V,d) (all objects concatenated), damping (B,), poses_init (B,4,4), and the feature
    map of every pyramid level (B,H_l,W_l,d) (average-pooled by torch, so their gradients reach the input
    map); output: the pose history (T+1, B, 4, 4). Gradients flow to all of them: through each accepted step,
    and through the kept pose of each rejected one (a rejected candidate's render gets none).
    """

    @staticmethod
    def forward(ctx, vertex_features, damping, poses_init, masks, K, refiner, *targets):
        refiner._copy_inputs(targets, masks, vertex_features, damping, poses_init, K)
        refiner._zero_grads()
        refiner._generation += 1
        refiner._awaiting_backward = True
        ctx.generation = refiner._generation
        ctx.tape = refiner._run_recorded(masks[0] is not None)
        ctx.refiner = refiner
        ctx.shapes = [t.shape for t in targets]
        return refiner._history()

    @staticmethod
    def backward(ctx, grad_history):
        r = ctx.refiner
        if ctx.generation != r._generation:
            raise RuntimeError("Refiner: its buffers were reused by a later differentiable call before this "
                               "backward; use one Refiner per refinement in a graph (repose_warp.refine does)")
        r._zero_grads()
        # the concatenated history: level 0's poses, then each level's iterates
        r.levels[0].grads["history"][0].copy_(grad_history[0])
        k = 1
        for lv in r.levels:
            lv.grads["history"][1:].add_(grad_history[k : k + lv.iterations])
            k += lv.iterations
        r._backward(ctx.tape)
        r._awaiting_backward = False
        targets = [lv.target.grad.view(shape).clone() for lv, shape in zip(r.levels, ctx.shapes)]
        return (r.vertex_features.grad.clone(), r.damping.grad.clone(), r.levels[0].grads["history"][0].clone(),
                None, None, None, *targets)
