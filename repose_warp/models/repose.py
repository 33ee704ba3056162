"""The RePOSE module: image -> F_inp once, deep textures -> F_rend, unrolled LM refinement."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..batch import MeshBatch
from ..kernels.validate import BAD_FRAME_INDEX
from ..lm import LMOptions
from ..mesh import Mesh
from ..refiner import Refiner, raise_for_flags
from .damping import LearnedDamping
from .depth_head import VIEWS, DepthHead, depth_head_inputs, input_channels, move_along_ray
from .step_gain import apply_step_gain
from .texture import TextureNet
from .unet import InferenceUNet, UNet

MASK_MODES = ("soft", "hard", "none")
# what the textures start as (minus 0.5): the normalised object coordinates, or the meshes' vertex colours (the
# U-Net then regresses the object's unshaded colour, a local task; BENCHMARKS.md, "Colour textures")
TEXTURE_INITS = ("coordinates", "colors")


def _check_window(window) -> int:
    """``window`` as an int: 0 (the whole crop) or a side of 16 pixels or more."""
    if isinstance(window, bool) or not isinstance(window, int) or (window != 0 and window < 16):
        raise ValueError(f"depth_head_window: expected 0 (the whole crop) or an int >= 16 pixels, got {window!r}")
    return window


def _check_views(views) -> int:
    """``views`` as an int of :data:`.depth_head.VIEWS`."""
    if isinstance(views, bool) or not isinstance(views, int) or views not in VIEWS:
        raise ValueError(f"depth_head_views: expected one of {VIEWS}, got {views!r}")
    return views


def initial_texture(mesh: Mesh, texture_init: str) -> torch.Tensor:
    """(N, 3) float32 starting texture of ``mesh`` for ``texture_init`` (a key of :data:`TEXTURE_INITS`), in
    [-0.5, 0.5]: normalised coordinates or vertex colours (grey where the mesh has none), minus 0.5."""
    import numpy as np

    if texture_init == "coordinates":
        base = mesh.normalized_coordinates()
    elif texture_init == "colors":
        base = mesh.colors if mesh.colors is not None else np.full((mesh.num_vertices, 3), 0.6, np.float32)
    else:
        raise ValueError(f"texture_init: expected one of {TEXTURE_INITS}, got {texture_init!r}")
    return torch.from_numpy(np.array(base, dtype=np.float32)) - 0.5
# The LM sees the object at this level above the renderer's zero background: textures and F_inp are offset by it
# (textures start at the normalised coordinates - 0.5, so the object's centre would otherwise look like background)
OBJECT_LEVEL = 1.0


@dataclass
class RePOSEOutput:
    """poses (B,4,4) refined (the LM's poses fused with the initial ones by the model's step gains, see
    :meth:`RePOSE.set_step_gain`; the LM's own where the gains are 1); lm_poses (B,4,4) the LM's refined poses;
    history (iterations+1,B,4,4) the LM's iterates; feature_map (B,H,W,d) F_inp; mask_logits (B,H,W)
    of the mask head (> 0: the object); target_mask (B,H,W) bool, the LM's target mask ("hard" mode; None
    otherwise); vertex_features: list of B (N_b, d) textures used; damping (B,); refine: the RefineResult;
    depth_percent (B,) the depth head's prediction (percent, see :mod:`.depth_head`), depth_applied (B,) bool
    whether it was followed (the inputs' agreement at least the head's ``min_agreement``) and
    poses_before_depth (B,4,4) the poses before it (all None where no depth head ran)."""

    poses: torch.Tensor
    history: torch.Tensor
    feature_map: torch.Tensor
    mask_logits: torch.Tensor
    target_mask: torch.Tensor | None
    vertex_features: list
    damping: torch.Tensor
    refine: object
    lm_poses: torch.Tensor | None = None
    crop_K: torch.Tensor | None = None  # (B,3,3) intrinsics of the crops refined (refine_frames only)
    crop_offsets: torch.Tensor | None = None  # (B,2) int64 (x0, y0) of each crop in its frame (refine_frames only)
    depth_percent: torch.Tensor | None = None
    depth_applied: torch.Tensor | None = None
    poses_before_depth: torch.Tensor | None = None


class _ModuleCall(nn.Module):
    """Calls ``module`` (a submodule, so that its parameters are this wrapper's): what
    :func:`torch.cuda.make_graphed_callables` graphs in :meth:`RePOSE.features`, leaving ``module`` itself as it is."""

    def __init__(self, module: nn.Module):
        super().__init__()
        self.module = module

    def forward(self, x):
        return self.module(x)


class RePOSE(nn.Module):
    """RePOSE refiner for a fixed set of objects.

    Args:
        meshes: ``{name: Mesh}`` of the objects this model refines (one TextureNet each).
        channels: feature width d. iterations: LM iterations unrolled in ``forward``.
        width: channel width of the ResNet-18 encoder (64: ResNet-18 itself, whose torchvision weights load
            with :meth:`load_encoder_weights`).
        texture_init: what the textures start as, a key of :data:`TEXTURE_INITS` (:func:`initial_texture`):
            ``"colors"`` (the meshes' vertex colours, the default: the U-Net's task is then local, and with step
            gains it measured best, BENCHMARKS.md "Step gains") or ``"coordinates"`` (the normalised object
            coordinates).
        amp: on CUDA, run the U-Net in bf16 autocast with channels-last tensors (the refinement stays float32).
        refine_options: fields of :class:`repose_warp.LMOptions` (region, trust region, ...); by default the
            robust loop of :class:`~repose_warp.LMOptions` (``region="auto"``: silhouette on the coarse levels,
            texture on the finest) with ``pyramid_split="finest_half"``. With step gains ``auto`` measured better
            than ``interior`` (BENCHMARKS.md, "Step gains"), as it does on perfect features ("What the learned loop
            reaches with a perfect U-Net"); without them ``interior`` did on the models trained so far.
        depth_head: give the model a :class:`~repose_warp.models.depth_head.DepthHead` (None by default; see
            :meth:`add_depth_head`).
        depth_head_window: the side in pixels of the square part of each crop the head reads, centred on the
            refined pose's projected origin and kept inside the crop (0, the default: the whole crop; a window
            as large as the crop or larger also reads the whole crop). A large crop with a small object (the
            GPU model's 256 px) holds the object in a smaller window at full resolution, at a fraction of the
            head's memory and time.
        depth_head_views: 1 (the default): the head's prediction for its inputs as they are; 8: the mean of its
            predictions for the 8 flips and quarter turns of the inputs (:func:`.depth_head.dihedral_views`; 8
            times the head's network, not its render). ``repose-warp train-depth`` chooses it on validation
            samples; the shipped models record theirs in their architecture.

    **Step gains.** ``step_gain`` (a buffer, (objects, iterations, 6), ones by default: the LM's pose as it is) holds
    per object, iteration count (row ``k - 1`` for ``k`` iterations; counts beyond the model's use its last row) and
    axis how far the LM's step is followed (:mod:`.step_gain`): ``forward`` returns the initial pose moved by the
    gains times the LM's step, axis by axis in the camera frame. ``repose-warp train`` fits them at the end of
    a run on samples of its own error preset (:func:`repose_warp.training.calibrate`); they describe how the
    refined poses' errors compare with the initial ones' of that preset, so a user whose initial poses come from
    another estimator refits them on their own data (:meth:`set_step_gain`).

    Inside the LM, textures and F_inp are offset by ``OBJECT_LEVEL`` (1.0), so that every object pixel differs
    from the renderer's zero background, and F_inp is weighted by the mask head (see :meth:`forward`): a
    render that spills over the object's predicted silhouette then pays for it.

    ``forward`` refines through :class:`repose_warp.Refiner` objects that the model keeps per batch layout
    (object names, image size, iterations, device) and reuses from call to call; a refiner whose
    differentiable call still awaits its backward is never reused (a fresh one is built instead).

    **Depth head.** A model with a ``depth_head`` (:mod:`.depth_head`, trained by ``repose-warp train-depth``)
    moves its refined poses along their viewing rays by the head's gain times its predicted depth correction,
    read from F_inp, the mask head, the RGB crop and the textures rendered at the refined pose (one more render
    per call), where the predicted mask and that render agree (:func:`.depth_head.agreement`, at least the head's
    ``min_agreement``; elsewhere the pose stays). It runs in :meth:`forward` and :meth:`refine_frames` (which
    have the images) in eval mode, after one or more iterations, while ``depth_head_enabled`` is True (an
    attribute; ``repose-warp eval --no-depth-head`` clears it); not in training mode (it is trained on its own,
    after the rest of the model, and its batch-norm statistics stay those it was trained with) and not in
    :meth:`refine_features` called on its own.
    """

    def __init__(self, meshes: dict[str, Mesh], channels: int = 3, iterations: int = 5, width: int = 64,
                 amp: bool = False, texture_init: str = "colors", depth_head: bool = False,
                 depth_head_window: int = 0, depth_head_views: int = 1, **refine_options):
        super().__init__()
        if not meshes:
            raise ValueError("meshes: at least one object is needed")
        self.meshes = dict(meshes)
        if texture_init not in TEXTURE_INITS:
            raise ValueError(f"texture_init: expected one of {TEXTURE_INITS}, got {texture_init!r}")
        self.channels, self.iterations, self.width, self.amp = channels, iterations, width, bool(amp)
        self.texture_init = texture_init
        self.unet = UNet(channels, width=width)
        # latents start as a texture on which the LM already converges geometrically (random latents work too,
        # but train slower)
        self.textures = nn.ModuleDict({
            name: TextureNet(m.num_vertices, channels, init=initial_texture(m, texture_init))
            for name, m in self.meshes.items()})
        self.damping = LearnedDamping(initial=1.0)  # heavy at first: untrained features must not move poses far
        self.refine_options = dict(refine_options)
        self.refine_options.setdefault("region", "auto")
        self.refine_options.setdefault("pyramid_split", "finest_half")
        self.lm_options = LMOptions(iterations=iterations, **self.refine_options)
        self._refiners = {}  # (names, H, W, d, iterations, device) -> Refiner
        self.unet_graph = False  # see features(): replay the U-Net as a CUDA graph in eval-mode inference
        self.unet_train_graph = False  # see features(): the U-Net's forward and backward as CUDA graphs in training
        self.lm_graph = False  # the refiners' graph_tape: differentiable LM calls replayed as CUDA graphs (CUDA)
        self._unet_train_graphs = {}  # (shape, dtype, device, weights) -> graphed U-Net (make_graphed_callables)
        self._texture_cache = {}  # name -> (weights' versions, texture), for inference (see vertex_features)
        self._damping_cache = None  # (key, damping, its version), for inference (see _damping)
        self._unet_graphs = {}  # (shape, dtype, device, weights) -> (graph, input buffer, outputs)
        self._inference_unet = None  # (U-Net, its tensors, their versions' key, InferenceUNet): see _unet
        # the crops the model was trained on (side in pixels, scale of the LineMOD camera): set from the training
        # config by repose_warp.pretrained and read by the demo, eval and calibrate; refine any size you like
        self.input_crop, self.input_image_scale = 256, 1.0
        self.object_names = list(self.meshes)  # row order of step_gain
        self.register_buffer("step_gain", torch.ones(len(self.object_names), max(int(iterations), 1), 6))
        self._gain_state = None  # (buffer version, any gain != 1), so that forward skips the fusion without a sync
        self._gain_rows = {}  # (names, device) -> rows of step_gain
        self.depth_head = None
        self.depth_head_enabled = True
        self.depth_head_window = _check_window(depth_head_window)
        self.depth_head_views = _check_views(depth_head_views)
        if depth_head:
            self.add_depth_head()

    def add_depth_head(self, window: int | None = None, views: int | None = None) -> DepthHead:
        """Give the model a fresh (untrained, gain 0: it moves nothing) :class:`DepthHead` on the model's device,
        replacing any it had, reading a ``window`` x ``window`` part of each crop (None: the model's
        ``depth_head_window`` as it is; see the class's arguments), with ``views`` (None: the model's
        ``depth_head_views`` as it is); returns it."""
        if window is not None:
            self.depth_head_window = _check_window(window)
        if views is not None:
            self.depth_head_views = _check_views(views)
        device = self.step_gain.device
        self.depth_head = DepthHead(input_channels(self.channels)).to(device)
        return self.depth_head

    def set_step_gain(self, name: str, gain, iterations: int | None = None) -> None:
        """Set the six step gains (rotation x, y, z, translation x, y, z; camera frame) of object ``name`` for
        refinements of ``iterations`` iterations (1 .. ``self.iterations``; None: every count); ones restore the
        LM's own poses."""
        self._check_names([name])
        gain = torch.as_tensor(gain, dtype=torch.float32).flatten()
        if gain.numel() != 6 or not bool(torch.isfinite(gain).all()) or bool((gain < 0).any()):
            raise ValueError(f"gain: expected 6 finite values >= 0, got {gain.tolist()}")
        rows = self.step_gain.shape[1]
        if iterations is not None and not (isinstance(iterations, int) and 1 <= iterations <= rows):
            raise ValueError(f"iterations: expected an int in [1, {rows}] or None, got {iterations!r}")
        with torch.no_grad():
            target = self.step_gain[self.object_names.index(name)]
            target[slice(None) if iterations is None else iterations - 1] = gain.to(self.step_gain.device)

    def step_gains(self) -> dict:
        """``{name: [[6 gains] for 1 .. iterations iterations]}`` (plain floats)."""
        return {n: [[round(float(v), 4) for v in row] for row in rows]
                for n, rows in zip(self.object_names, self.step_gain.cpu())}

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # checkpoints written before the step gains existed load with gains of 1 (the LM's poses)
        state_dict.setdefault(prefix + "step_gain", torch.ones_like(self.step_gain))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _gains_active(self) -> bool:
        key = (self.step_gain.data_ptr(), self.step_gain._version)
        if self._gain_state is None or self._gain_state[0] != key:
            self._gain_state = (key, bool((self.step_gain != 1).any()))
        return self._gain_state[1]

    def refiner(self, names: list[str], image_size, iterations: int, device) -> Refiner:
        """The model's :class:`~repose_warp.Refiner` for this batch layout (built on first use, reused while it
        is not awaiting a backward). With autograd enabled a differentiable one (training); without (inference,
        evaluation) one without the tape's buffers, whose captured loop runs its independent launches side by side
        and keeps the textures it already holds."""
        differentiable = torch.is_grad_enabled()
        key = (tuple(names), tuple(image_size), self.channels, iterations, str(device), bool(self.lm_graph),
               differentiable)
        hit = self._refiners.pop(key, None)
        if hit is None or hit.busy:
            # the packed meshes are an immutable snapshot: the training and the inference refiner of a layout share
            twin = self._refiners.get(key[:-1] + (not differentiable,))
            batch = (hit.batch if hit is not None else twin.batch if twin is not None
                     else MeshBatch([self.meshes[n] for n in names], device))
            hit = Refiner(batch, image_size, self.channels, self.lm_options.replace(iterations=iterations),
                          differentiable=differentiable, graph_tape=bool(self.lm_graph) and differentiable)
        self._refiners[key] = hit
        while len(self._refiners) > 8:
            self._refiners.pop(next(iter(self._refiners)))
        return hit

    def set_refine_options_from(self, items) -> None:
        """:meth:`set_refine_options` from command-line ``"FIELD=VALUE"`` strings (``--set``), each read as the
        field's type (:meth:`repose_warp.LMOptions.parse_overrides`); ValueError or TypeError for a bad item."""
        overrides = self.lm_options.parse_overrides(items)
        if overrides:
            self.set_refine_options(**overrides)

    def set_refine_options(self, **changes) -> None:
        """Change fields of the loop's :class:`~repose_warp.LMOptions` (e.g. ``region="auto"``) for the calls that
        follow; validated, and the cached refiners are dropped. ``iterations`` is the model's own attribute."""
        if "iterations" in changes:
            raise ValueError("iterations: pass it to forward (or set model.iterations), not as a refine option")
        options = {**self.refine_options, **changes}
        self.lm_options = LMOptions(iterations=self.iterations, **options)
        self.refine_options = options
        self._refiners = {}

    def architecture(self) -> dict:
        """What building this model again takes (plain types): objects with their vertex counts, channels,
        iterations, width, texture initialisation, refine options."""
        arch = {"objects": {n: int(m.num_vertices) for n, m in self.meshes.items()}, "channels": self.channels,
                "iterations": self.iterations, "width": self.width, "texture_init": self.texture_init,
                "refine_options": dict(self.refine_options)}
        if self.depth_head is not None:
            arch["depth_head"] = True
            if self.depth_head_window:
                arch["depth_head_window"] = self.depth_head_window
            if self.depth_head_views != 1:
                arch["depth_head_views"] = self.depth_head_views
        return arch

    def load_encoder_weights(self, source) -> list:
        """Initialise the encoder from a torchvision-format ResNet-18 state dict (path or dict); returns the
        ignored keys. See :func:`repose_warp.models.unet.load_encoder_weights`."""
        from .unet import load_encoder_weights

        return load_encoder_weights(self.unet.encoder, source)

    def features(self, images: torch.Tensor):
        """(F_inp (B,H,W,d) float32, mask logits (B,H,W) float32) of images (B,3,H,W) in [0, 1].

        An eval-mode call on CUDA without autograd runs an :class:`~repose_warp.models.unet.InferenceUNet`, a
        copy of the U-Net with its batch norms folded and its heads merged (the same outputs to float rounding),
        made again whenever the U-Net's weights or statistics change (their version counters). With
        ``unet_graph`` set (an attribute, False by default), an eval-mode call on CUDA without autograd replays
        a CUDA graph of the U-Net captured for that image shape (fewer launches from the host); the outputs are
        fresh tensors either way. With ``unet_train_graph`` set (False by default; ``repose-warp train
        --unet-graph``), a training-mode call on CUDA under autograd runs the U-Net's forward and its backward as
        two CUDA graphs captured for that image shape (:func:`torch.cuda.make_graphed_callables`); the
        parameters' gradients are the eager ones to float rounding."""
        return self._features(images, fresh=True)

    def _features(self, images: torch.Tensor, fresh: bool):
        """:meth:`features`; ``fresh=False`` (:meth:`refine_frames`, which only reads windows of them into new
        tensors): a U-Net graph's outputs are given as they are (no copies of whole frames), valid until the next
        replay."""
        if images.is_cuda and torch.is_grad_enabled() and self.training and self.unet_train_graph:
            return self._train_graphed_features(images)
        if (self.unet_graph and images.is_cuda and not self.training and not torch.is_grad_enabled()):
            return self._graphed_features(images, fresh)
        return self._unet(images)

    def _train_graphed_features(self, images: torch.Tensor):
        # make_graphed_callables patches the forward of the module it is given: give it a wrapper of the U-Net
        # (kept in a dict, not as a submodule, so that the state dict is unchanged), for the last image shape
        key = (tuple(images.shape), images.dtype, images.device, next(self.unet.parameters()).data_ptr())
        graphed = self._unet_train_graphs.get(key)
        x = images.contiguous(memory_format=torch.channels_last) if self.amp else images
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=self.amp, cache_enabled=False):
            if graphed is None:
                graphed = torch.cuda.make_graphed_callables(_ModuleCall(self.unet), (x.detach(),))
                self._unet_train_graphs = {key: graphed}  # training batches keep one shape: keep one graph
            return graphed(x)

    def _unet(self, images: torch.Tensor, cache: bool = True):
        unet = self.unet
        if images.is_cuda and not self.training and not torch.is_grad_enabled():
            unet = self._inference_copy()
        if self.amp and images.is_cuda:
            with torch.autocast("cuda", dtype=torch.bfloat16, cache_enabled=cache):
                return unet(images.contiguous(memory_format=torch.channels_last))
        return unet(images)

    def _inference_copy(self) -> InferenceUNet:
        """The :class:`InferenceUNet` of the U-Net as it is now: made again (and the U-Net graphs, which read its
        weights, dropped) when the U-Net module, where its weights live, or any of their version counters (bumped
        by every in-place change: optimiser steps, loads, batch-norm statistics) differ from the copy's."""
        unet, held = self.unet, self._inference_unet
        tensors = held[1] if held is not None and held[0] is unet else (list(unet.parameters())
                                                                        + list(unet.buffers()))
        key = (tensors[0].data_ptr(), sum(t._version for t in tensors))
        if held is None or held[0] is not unet or held[2] != key:
            # with amp the calls run under bf16 autocast: weights stored in bf16 are not cast on every call
            copy = InferenceUNet(unet, torch.bfloat16 if self.amp else None)
            if self.amp:
                copy = copy.to(memory_format=torch.channels_last)
            self._unet_graphs.clear()
            held = self._inference_unet = (unet, tensors, key, copy)
        return held[3]

    def _graphed_features(self, images: torch.Tensor, fresh: bool):
        # keyed by the shape and by the inference copy whose weights the graph reads (a new copy clears them)
        key = (tuple(images.shape), images.dtype, images.device, id(self._inference_copy()))
        entry = self._unet_graphs.get(key)
        if entry is None:
            static = images.clone()
            side = torch.cuda.Stream(images.device)
            side.wait_stream(torch.cuda.current_stream(images.device))
            with torch.cuda.stream(side):
                for _ in range(2):  # warm-up outside the capture (cuDNN picks its algorithms)
                    self._unet(static, cache=False)
            torch.cuda.current_stream(images.device).wait_stream(side)
            graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(graph):
                outputs = self._unet(static, cache=False)
            entry = self._unet_graphs[key] = (graph, static, outputs)
            while len(self._unet_graphs) > 4:
                self._unet_graphs.pop(next(iter(self._unet_graphs)))
        graph, static, outputs = entry
        static.copy_(images)
        graph.replay()
        return (outputs[0].clone(), outputs[1].clone()) if fresh else outputs

    def vertex_features(self, names: list[str]) -> list[torch.Tensor]:
        """The textures (N_b, d) of ``names``. Without autograd (inference) each object's texture is kept until
        its weights change (an optimiser step or a load bumps their version), so that repeated calls skip the
        texture networks."""
        if torch.is_grad_enabled():
            cache = {n: self.textures[n]() for n in set(names)}
            return [cache[n] for n in names]
        return [self._cached_texture(n)[0] for n in names]

    def _cached_texture(self, name: str) -> tuple[torch.Tensor, torch.Tensor]:
        """Inference: ``(texture, texture + OBJECT_LEVEL)`` of ``name``, computed again only when its weights
        change (their storage or version counters). The LM's shifted copy is the same tensor from call to call,
        so that a :class:`~repose_warp.Refiner` keeps it in its buffer instead of copying it again."""
        params = list(self.textures[name].parameters())
        key = tuple((p.data_ptr(), p._version) for p in params)
        hit = self._texture_cache.get(name)
        if hit is None or hit[0] != key:
            texture = self.textures[name]()
            hit = self._texture_cache[name] = (key, texture, texture + OBJECT_LEVEL)
        return hit[1], hit[2]

    def _damping(self, batch: int) -> torch.Tensor:
        """``self.damping(batch)``; without autograd the same tensor from call to call while the damping's weight
        (its storage and version) and the tensor itself (its version) stay unchanged."""
        if torch.is_grad_enabled():
            return self.damping(batch)
        raw = self.damping.raw
        key = (raw.data_ptr(), raw._version, raw.device, batch)
        hit = self._damping_cache
        if hit is None or hit[0] != key or hit[1]._version != hit[2]:
            damping = self.damping(batch)
            hit = self._damping_cache = (key, damping, damping._version)
        return hit[1]

    def lm_textures(self, names: list[str], feats: list[torch.Tensor]) -> list[torch.Tensor]:
        """The textures of the LM (``feats + OBJECT_LEVEL``, see the class docstring) for ``names`` and their
        textures ``feats`` (:meth:`vertex_features`); without autograd the cached tensors of
        :meth:`_cached_texture`, the same objects from call to call while the weights stay."""
        if torch.is_grad_enabled():
            return [f + OBJECT_LEVEL for f in feats]
        return [self._cached_texture(n)[1] for n in names]

    def forward(self, images: torch.Tensor, names: list[str], poses_init: torch.Tensor, K: torch.Tensor,
                iterations: int | None = None, target_mask: torch.Tensor | None = None,
                mask: str = "soft", features_only: bool = False, validate: bool | str = True):
        """Refine ``poses_init`` (B,4,4, object to camera, metres) of the objects ``names`` (B) seen in
        ``images`` (B,3,H,W) float in [0,1] with intrinsics ``K`` (B,3,3, pixels).

        How the mask head's mask enters the LM (``mask``):

        * ``"soft"`` (default): the LM's target is ``(F_inp + OBJECT_LEVEL) * sigmoid(mask_logits)`` over the
          whole crop, with no target mask: object pixels keep their features, background pixels go to the
          renderer's zero background, so a pose whose render leaves the predicted silhouette costs more.
          Differentiable: the LM's gradients reach the mask head too.
        * ``"hard"``: the mask head's pixels (logits > 0) as the LM's ``target_mask`` (a selection, not
          differentiated); an object whose predicted mask is empty keeps its initial pose (``STEP_SINGULAR``).
        * ``"none"``: ``F_inp + OBJECT_LEVEL`` as it is, no mask.

        ``target_mask`` (B,H,W) bool, where given (e.g. the ground truth, for ablations), replaces the predicted
        mask: as the soft weights' 0/1 in ``"soft"``, as the target mask otherwise.

        ``features_only=True`` returns ``(F_inp, mask_logits)`` without refining (the dense training stage, through
        the same ``forward`` so that DistributedDataParallel sees it).

        ``validate``: the refiner's value checks of its inputs (:meth:`repose_warp.Refiner.__call__`): ``True``
        ValueError on a bad value (one wait for the device per call), ``"device"`` inside the loop (flags in
        ``out.refine.input_errors``, no wait; not under autograd), ``False`` skipped (training on the generator's
        own batches)."""
        self._check_names(names)
        if len(names) != images.shape[0]:
            raise ValueError(f"names: {len(names)} names for {images.shape[0]} images")
        if features_only:
            return self.features(images)
        fmap, mask_logits = self.features(images)
        out = self.refine_features(fmap, mask_logits, names, poses_init, K, iterations, target_mask, mask,
                                   validate)
        return self._apply_depth_head(out, images, names, K)

    def refine_frames(self, frames: torch.Tensor, frame_index, names: list[str], poses_init: torch.Tensor,
                      K: torch.Tensor, crop: int = 256, iterations: int | None = None,
                      target_mask: torch.Tensor | None = None, mask: str = "soft",
                      validate: bool | str = True) -> RePOSEOutput:
        """Frame-level inference: the U-Net runs once per frame, then every object is refined against a
        ``crop`` x ``crop`` window of its frame's F_inp (and mask), centred on the projection of its initial
        pose's origin and kept inside the frame, with the window's shifted intrinsics.

        Args:
            frames: (F,3,H,W) float in [0,1], H, W multiples of 8 and at least ``crop``.
            frame_index: (B,) int, the frame of each object. names: B object names.
            poses_init: (B,4,4) object to camera (metres). K: (F,3,3) intrinsics of the frames (pixels).
            target_mask: optional (F,H,W) bool masks of the frames (cropped like the features).
            validate: ``True`` checks ``frame_index`` and the refiner's inputs (ValueError on bad values;
                indices given on the host are checked there; in inference, without autograd, the rest is
                decided by the device checks, read once at the end of the call, its one synchronisation);
                ``"device"`` checks them without synchronising: an object whose
                frame index lies outside ``[0, F)`` (its window is then taken from the nearest frame) or whose
                values are bad keeps its initial pose and is flagged in ``out.refine.input_errors``
                (``BAD_FRAME_INDEX`` 32 besides the refiner's bits; ``out.refine.check_inputs()`` raises);
                ``False`` skips the value checks (indices are still clamped, never read out of bounds). Pass
                ``frame_index`` as a tensor on the frames' device to avoid its host-to-device copy.
        Returns: :class:`RePOSEOutput` with the crops' ``feature_map`` / ``mask_logits``, ``crop_K`` and
        ``crop_offsets``. Objects close together share pixels of the one mask head's mask (it marks "the
        object" of a training crop, not which object)."""
        self._check_names(names)
        if frames.ndim != 4 or frames.shape[2] < crop or frames.shape[3] < crop:
            raise ValueError(f"frames: expected (F, 3, H, W) with H, W >= crop = {crop}, got {tuple(frames.shape)}")
        F = frames.shape[0]
        on_device = isinstance(frame_index, torch.Tensor) and frame_index.device == frames.device
        # indices given on the host are checked there (no device synchronisation); on the frames' device, by the
        # windows kernel's flags (inference) or on the host (one synchronisation)
        index = frame_index.long() if on_device else torch.as_tensor(frame_index).long()
        if index.ndim != 1 or index.numel() != len(names):
            raise ValueError(f"frame_index: expected ({len(names)},) indices, one per name")
        fast = (not torch.is_grad_enabled() and poses_init.dtype == K.dtype == torch.float32
                and (target_mask is None or target_mask.dtype == torch.bool))
        index_checked = validate is not True or not index.numel()
        if not index_checked and (not on_device or not fast):
            self._check_frame_index(index, F)
            index_checked = True
        index = index.to(frames.device)
        if K.shape != (F, 3, 3):
            raise ValueError(f"K: expected ({F}, 3, 3) intrinsics of the frames, got {tuple(K.shape)}")
        if mask not in MASK_MODES:
            raise ValueError(f"mask: expected one of {MASK_MODES}, got {mask!r}")
        from .. import geometry as G

        fmap, mask_logits = self._features(frames, fresh=False)  # only windows of them are read (new tensors)
        # validate=True in inference: the loop's device checks and the windows' flags, read once after every
        # launch of the call (one synchronisation at its end); a flag makes the host checks find the message
        late_checks = False
        if fast and fmap.dtype == mask_logits.dtype == torch.float32:
            # inference: the windows, their intrinsics and the LM's target in two launches (no autograd needed)
            from ..windows import frame_windows

            win = frame_windows(fmap, mask_logits, index, poses_init, K, crop, target_mask, mask, OBJECT_LEVEL)
            index, bad_index, offset, K_c = win.index, win.bad_index, win.offset, win.K
            late_checks = validate is True
            checks = "device" if late_checks else validate
            # "device": the refiner flags the objects of no frame itself (they keep their initial pose in the loop)
            flags = win.flags if checks == "device" else None
            out = self._refine_target(win.features, win.mask_logits, win.target, win.lm_mask, names, poses_init,
                                      K_c, iterations, checks, flags)
        else:
            if not index_checked:
                self._check_frame_index(index, F)
            flags = None
            bad_index = (index < 0) | (index >= F)  # clamped for the gathers, flagged with "device"
            index = index.clamp(0, F - 1)
            Kb = K[index].to(poses_init.dtype)
            offset = G.window_offsets(poses_init, Kb, crop, *fmap.shape[1:3])
            fmap_c, logits_c = (G.gather_windows(t, index, offset, crop) for t in (fmap, mask_logits))
            mask_c = G.gather_windows(target_mask, index, offset, crop) if target_mask is not None else None
            K_c = G.crop_intrinsics(Kb, offset.to(Kb.dtype))
            out = self.refine_features(fmap_c, logits_c, names, poses_init, K_c, iterations, mask_c, mask, validate)
        if self._depth_head_runs(out):
            crops = G.gather_windows(frames.permute(0, 2, 3, 1), index, offset, crop).permute(0, 3, 1, 2)
            out = self._apply_depth_head(out, crops, names, K_c)
        if validate == "device" and out.refine is not None:  # an object of no frame keeps its initial pose
            if flags is None:  # the refiner did not flag them: flag them and give them their initial poses here
                out.refine.input_errors |= bad_index.to(torch.int32) * BAD_FRAME_INDEX
                out.lm_poses = torch.where(bad_index[:, None, None], poses_init, out.lm_poses)
            if flags is None or self._gains_active() or out.depth_percent is not None:
                # step gains and the depth head move a pose even when the loop kept it
                out.poses = torch.where(bad_index[:, None, None], poses_init, out.poses)
            if out.depth_percent is not None:
                out.depth_percent = torch.where(bad_index, torch.zeros_like(out.depth_percent), out.depth_percent)
                out.depth_applied = out.depth_applied & ~bad_index
        out.crop_K, out.crop_offsets = K_c, offset
        if late_checks and out.refine is not None:
            errors = out.refine.input_errors.cpu()  # the call's one synchronisation, after all of its launches
            if bool(errors.any()):
                self._raise_for_frame_errors(errors, win, frame_index, F, names, poses_init, iterations)
            out.refine.input_errors = None  # as a checked refinement reports it
        return out

    @staticmethod
    def _frame_index_message(index: torch.Tensor, frames: int) -> str:
        return f"frame_index: indices must lie in [0, {frames}), got {index.tolist()}"

    def _check_frame_index(self, index: torch.Tensor, frames: int):
        """ValueError unless every frame index lies in ``[0, frames)`` (a host synchronisation for indices on a
        GPU)."""
        if int(index.min()) < 0 or int(index.max()) >= frames:
            raise ValueError(self._frame_index_message(index, frames))

    def _raise_for_frame_errors(self, errors, win, frame_index, frames: int, names, poses_init, iterations):
        """:meth:`refine_frames` with ``validate=True`` found flags (``errors``, (B,) int32 on the host) in the
        refinement of the windows ``win``: raise the ValueError the host checks give for these inputs (a frame index
        out of range, else the refiner's message naming the argument), or the flags' own message should they pass."""
        if bool((errors & int(BAD_FRAME_INDEX)).any()):
            raise ValueError(self._frame_index_message(torch.as_tensor(frame_index), frames))
        refiner = self.refiner(names, win.target.shape[1:3], self.iterations if iterations is None else iterations,
                               win.target.device)
        refiner.check_inputs(win.target, self.lm_textures(names, self.vertex_features(names)), poses_init, win.K,
                             damping=self._damping(win.target.shape[0]), target_mask=win.lm_mask)
        raise_for_flags(errors)

    def _check_names(self, names):
        unknown = [n for n in names if n not in self.textures]
        if unknown:
            raise ValueError(f"names: unknown object(s) {unknown}; this model knows {sorted(self.textures)}")

    @staticmethod
    def lm_target(fmap: torch.Tensor, mask_logits: torch.Tensor, target_mask: torch.Tensor | None = None,
                  mask: str = "soft"):
        """The LM's target image and target mask as :meth:`forward` makes them from F_inp ``fmap`` (B,H,W,d) and
        ``mask_logits`` (B,H,W) for the mode ``mask`` (see there; ``target_mask`` (B,H,W) bool replaces the
        predicted mask). Returns ``(target, lm_mask)``: (B,H,W,d) float32 and (B,H,W) bool, or None where the
        mode passes no target mask to the LM."""
        if mask not in MASK_MODES:
            raise ValueError(f"mask: expected one of {MASK_MODES}, got {mask!r}")
        target, lm_mask = fmap + OBJECT_LEVEL, None
        if mask == "soft":
            weight = target_mask.float() if target_mask is not None else torch.sigmoid(mask_logits)
            target = target * weight[..., None]
        elif mask == "hard":
            lm_mask = target_mask if target_mask is not None else (mask_logits > 0).detach()
        return target, lm_mask

    def refine_features(self, fmap: torch.Tensor, mask_logits: torch.Tensor, names: list[str],
                        poses_init: torch.Tensor, K: torch.Tensor, iterations: int | None = None,
                        target_mask: torch.Tensor | None = None, mask: str = "soft",
                        validate: bool | str = True) -> RePOSEOutput:
        """The refinement half of :meth:`forward`, from a given F_inp ``fmap`` (B,H,W,d) float32 and mask logits
        (B,H,W) instead of the U-Net's: for features computed once and refined several times, or for ablations
        (e.g. the textures rendered at the ground truth as a perfect U-Net's output: what the loop itself can
        reach). ``names``, ``poses_init``, ``K``, ``iterations``, ``target_mask``, ``mask``, ``validate``: as in
        :meth:`forward`, at the resolution of ``fmap``."""
        if fmap.ndim != 4 or fmap.shape[-1] != self.channels:
            raise ValueError(f"fmap: expected (B, H, W, {self.channels}), got {tuple(fmap.shape)}")
        if mask_logits.shape != fmap.shape[:3]:
            raise ValueError(f"mask_logits: expected {tuple(fmap.shape[:3])}, got {tuple(mask_logits.shape)}")
        self._check_names(names)
        target, lm_mask = self.lm_target(fmap, mask_logits, target_mask, mask)
        return self._refine_target(fmap, mask_logits, target, lm_mask, names, poses_init, K, iterations, validate)

    def _refine_target(self, fmap, mask_logits, target, lm_mask, names, poses_init, K, iterations, validate,
                       input_flags=None):
        """:meth:`refine_features` from the LM's ``target`` and ``lm_mask`` (:meth:`lm_target`); ``input_flags``:
        the refiner's (``validate="device"``)."""
        feats = self.vertex_features(names)
        lm_feats = self.lm_textures(names, feats)
        damping = self._damping(fmap.shape[0])
        iterations = self.iterations if iterations is None else int(iterations)
        if iterations == 0:  # the initial poses, for accuracy-against-iterations tables
            return RePOSEOutput(poses_init, poses_init[None], fmap, mask_logits, lm_mask, feats, damping, None,
                                lm_poses=poses_init)
        refiner = self.refiner(names, fmap.shape[1:3], iterations, fmap.device)
        res = refiner(target.contiguous(), lm_feats, poses_init, K, damping=damping, target_mask=lm_mask,
                      validate=validate, input_flags=input_flags)
        poses = res.poses
        if self._gains_active():
            key = (tuple(names), self.step_gain.device)
            rows = self._gain_rows.get(key)
            if rows is None:
                rows = self._gain_rows[key] = torch.tensor([self.object_names.index(n) for n in names],
                                                           device=self.step_gain.device)
                while len(self._gain_rows) > 8:  # batch layouts, as for the refiners
                    self._gain_rows.pop(next(iter(self._gain_rows)))
            gains = self.step_gain[:, min(iterations, self.step_gain.shape[1]) - 1].index_select(0, rows)
            poses = apply_step_gain(poses_init.to(poses.dtype), poses, gains)
        return RePOSEOutput(poses, res.history, fmap, mask_logits, lm_mask, feats, damping, res, lm_poses=res.poses)

    def _depth_head_runs(self, out: RePOSEOutput) -> bool:
        """Whether the depth head moves ``out``'s poses: a head, enabled, eval mode, one or more iterations."""
        return (self.depth_head is not None and self.depth_head_enabled and not self.training
                and out.refine is not None)

    def _apply_depth_head(self, out: RePOSEOutput, images: torch.Tensor, names: list[str],
                          K: torch.Tensor) -> RePOSEOutput:
        """``out`` with its poses moved along their rays by the depth head (see the class docstring); ``out`` as
        it is without a head, with the head disabled, in training mode, or for zero iterations. ``images`` (B,3,H,W) the crops
        refined, ``K`` (B,3,3) their intrinsics."""
        if not self._depth_head_runs(out):
            return out
        x = self.depth_head_inputs(out, images, names, K)
        percent, acts = self.depth_head(x, views=self.depth_head_views), self.depth_head.acts(x)
        out.poses_before_depth = out.poses
        out.poses = move_along_ray(out.poses, self.depth_head.gain * torch.where(acts, percent, 0.0))
        out.depth_percent, out.depth_applied = percent, acts
        return out

    def depth_head_inputs(self, out: RePOSEOutput, images: torch.Tensor, names: list[str],
                          K: torch.Tensor) -> torch.Tensor:
        """(B, 2d+5, S, S) float32 unstandardised inputs of the depth head at ``out.poses`` (see
        :func:`.depth_head.depth_head_inputs`): F_inp, the textures rendered at those poses with intrinsics ``K``
        (B,3,3), the mask head's probability, the render's silhouette and the crops ``images`` (B,3,H,W);
        detached. ``S`` x ``S``: the whole H x W crop, or the ``depth_head_window`` centred on each refined
        pose's projected origin (kept inside the crop; rendered directly at the window's intrinsics) when the
        window is smaller than both sides. What :meth:`forward` feeds the head, and what ``repose-warp
        train-depth`` trains it on."""
        from .. import geometry as G
        from ..render import render

        B, H, W, _ = out.feature_map.shape
        if images.shape != (B, 3, H, W):
            raise ValueError(f"images: expected ({B}, 3, {H}, {W}) for the depth head, got {tuple(images.shape)}")
        fmap, logits, size = out.feature_map, out.mask_logits, (H, W)
        S = self.depth_head_window
        if 0 < S < min(H, W):
            with torch.no_grad():
                offset = G.window_offsets(out.poses.detach().double(), K.double(), S, H, W)
                rows = torch.arange(B, device=fmap.device)
                fmap, logits = (G.gather_windows(t, rows, offset, S) for t in (fmap, logits))
                images = G.gather_windows(images.permute(0, 2, 3, 1), rows, offset, S).permute(0, 3, 1, 2)
                K = G.crop_intrinsics(K.double(), offset.double())
            size = (S, S)
        with torch.no_grad():
            rr = render([self.meshes[n] for n in names], out.vertex_features, out.poses.detach().float(),
                        K.float(), size, validate=False)
        return depth_head_inputs(fmap, rr.features, logits, rr.mask, images)
