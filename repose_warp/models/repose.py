"""The RePOSE module: image -> F_inp once, deep textures -> F_rend, unrolled LM refinement."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..batch import MeshBatch
from ..lm import LMOptions
from ..mesh import Mesh
from ..refiner import Refiner
from .damping import LearnedDamping
from .texture import TextureNet
from .unet import UNet


@dataclass
class RePOSEOutput:
    """poses (B,4,4) refined; history (iterations+1,B,4,4); feature_map (B,H,W,d) F_inp; mask_logits (B,H,W)
    of the mask head (> 0: the object); target_mask (B,H,W) bool, the pixels the LM used as the object's (None:
    none); vertex_features: list of B (N_b, d) textures used; damping (B,); refine: the RefineResult."""

    poses: torch.Tensor
    history: torch.Tensor
    feature_map: torch.Tensor
    mask_logits: torch.Tensor
    target_mask: torch.Tensor | None
    vertex_features: list
    damping: torch.Tensor
    refine: object


class RePOSE(nn.Module):
    """RePOSE refiner for a fixed set of objects.

    Args:
        meshes: ``{name: Mesh}`` of the objects this model refines (one TextureNet each).
        channels: feature width d. iterations: LM iterations unrolled in ``forward``.
        width: channel width of the ResNet-18 encoder (64: ResNet-18 itself, whose torchvision weights load
            with :meth:`load_encoder_weights`).
        amp: on CUDA, run the U-Net in bf16 autocast with channels-last tensors (the refinement stays float32).
        refine_options: fields of :class:`repose_warp.LMOptions` (region, trust region, ...); by default the
            robust loop of :class:`~repose_warp.LMOptions` with the predicted mask as the target mask.

    ``forward`` refines through :class:`repose_warp.Refiner` objects that the model keeps per batch layout
    (object names, image size, iterations, device) and reuses from call to call; a refiner whose
    differentiable call still awaits its backward is never reused (a fresh one is built instead).
    """

    def __init__(self, meshes: dict[str, Mesh], channels: int = 3, iterations: int = 5, width: int = 64,
                 amp: bool = False, **refine_options):
        super().__init__()
        if not meshes:
            raise ValueError("meshes: at least one object is needed")
        self.meshes = dict(meshes)
        self.channels, self.iterations, self.width, self.amp = channels, iterations, width, bool(amp)
        self.unet = UNet(channels, width=width)
        # latents start as the normalised object coordinates: a smooth texture on which LM already converges
        # geometrically (random latents work too, but train slower)
        self.textures = nn.ModuleDict({
            name: TextureNet(m.num_vertices, channels, init=torch.from_numpy(m.normalized_coordinates()) - 0.5)
            for name, m in self.meshes.items()})
        self.damping = LearnedDamping(initial=1.0)  # heavy at first: untrained features must not move poses far
        self.refine_options = refine_options
        self.lm_options = LMOptions(iterations=iterations, **refine_options)
        self._refiners = {}  # (names, H, W, d, iterations, device) -> Refiner

    def refiner(self, names: list[str], image_size, iterations: int, device) -> Refiner:
        """The model's :class:`~repose_warp.Refiner` for this batch layout (built on first use, reused while it
        is not awaiting a backward)."""
        key = (tuple(names), tuple(image_size), self.channels, iterations, str(device))
        hit = self._refiners.pop(key, None)
        if hit is None or hit.busy:
            batch = hit.batch if hit is not None else MeshBatch([self.meshes[n] for n in names], device)
            hit = Refiner(batch, image_size, self.channels, self.lm_options.replace(iterations=iterations),
                          differentiable=True)
        self._refiners[key] = hit
        while len(self._refiners) > 8:
            self._refiners.pop(next(iter(self._refiners)))
        return hit

    def architecture(self) -> dict:
        """What building this model again takes (plain types): objects with their vertex counts, channels,
        iterations, width, refine options."""
        return {"objects": {n: int(m.num_vertices) for n, m in self.meshes.items()}, "channels": self.channels,
                "iterations": self.iterations, "width": self.width, "refine_options": dict(self.refine_options)}

    def load_encoder_weights(self, source) -> list:
        """Initialise the encoder from a torchvision-format ResNet-18 state dict (path or dict); returns the
        ignored keys. See :func:`repose_warp.models.unet.load_encoder_weights`."""
        from .unet import load_encoder_weights

        return load_encoder_weights(self.unet.encoder, source)

    def features(self, images: torch.Tensor):
        """(F_inp (B,H,W,d) float32, mask logits (B,H,W) float32) of images (B,3,H,W) in [0, 1]."""
        if self.amp and images.is_cuda:
            with torch.autocast("cuda", dtype=torch.bfloat16):
                return self.unet(images.contiguous(memory_format=torch.channels_last))
        return self.unet(images)

    def vertex_features(self, names: list[str]) -> list[torch.Tensor]:
        cache = {n: self.textures[n]() for n in set(names)}
        return [cache[n] for n in names]

    def forward(self, images: torch.Tensor, names: list[str], poses_init: torch.Tensor, K: torch.Tensor,
                iterations: int | None = None, target_mask: torch.Tensor | None = None,
                mask: str = "predicted") -> RePOSEOutput:
        """Refine ``poses_init`` (B,4,4, object to camera, metres) of the objects ``names`` (B) seen in
        ``images`` (B,3,H,W) float in [0,1] with intrinsics ``K`` (B,3,3, pixels).

        The LM's target mask: ``target_mask`` (B,H,W) bool where given (e.g. ground truth, for ablations);
        otherwise ``mask="predicted"`` (default) takes the mask head's pixels (logits > 0), ``mask="none"``
        uses none (the region rule then falls back to its mask-free pixels). The mask is a hard selection, not
        differentiated through: the mask head learns from its own loss. An object whose predicted mask is
        empty gets no pixels and keeps its initial pose (``STEP_SINGULAR``)."""
        unknown = [n for n in names if n not in self.textures]
        if unknown:
            raise ValueError(f"names: unknown object(s) {unknown}; this model knows {sorted(self.textures)}")
        if len(names) != images.shape[0]:
            raise ValueError(f"names: {len(names)} names for {images.shape[0]} images")
        if mask not in ("predicted", "none"):
            raise ValueError(f"mask: expected 'predicted' or 'none', got {mask!r}")
        fmap, mask_logits = self.features(images)
        if target_mask is None and mask == "predicted":
            target_mask = (mask_logits > 0).detach()
        feats = self.vertex_features(names)
        damping = self.damping(images.shape[0])
        iterations = self.iterations if iterations is None else int(iterations)
        if iterations == 0:  # the initial poses, for accuracy-against-iterations tables
            return RePOSEOutput(poses_init, poses_init[None], fmap, mask_logits, target_mask, feats, damping, None)
        refiner = self.refiner(names, fmap.shape[1:3], iterations, fmap.device)
        res = refiner(fmap, feats, poses_init, K, damping=damping, target_mask=target_mask)
        return RePOSEOutput(res.poses, res.history, fmap, mask_logits, target_mask, feats, damping, res)
