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
    """poses (B,4,4) refined; history (iterations+1,B,4,4); feature_map (B,H,W,d) F_inp;
    vertex_features: list of B (N_b, d) textures used; damping (B,); refine: the RefineResult."""

    poses: torch.Tensor
    history: torch.Tensor
    feature_map: torch.Tensor
    vertex_features: list
    damping: torch.Tensor
    refine: object


class RePOSE(nn.Module):
    """RePOSE refiner for a fixed set of objects.

    Args:
        meshes: ``{name: Mesh}`` of the objects this model refines (one TextureNet each).
        channels: feature width d. iterations: LM iterations unrolled in ``forward``.
        refine_options: fields of :class:`repose_warp.LMOptions` (region, trust region, ...).

    ``forward`` refines through :class:`repose_warp.Refiner` objects that the model keeps per batch layout
    (object names, image size, iterations, device) and reuses from call to call; a refiner whose
    differentiable call still awaits its backward is never reused (a fresh one is built instead).
    """

    def __init__(self, meshes: dict[str, Mesh], channels: int = 3, iterations: int = 5, width: int = 64,
                 **refine_options):
        super().__init__()
        if not meshes:
            raise ValueError("meshes: at least one object is needed")
        self.meshes = dict(meshes)
        self.channels, self.iterations = channels, iterations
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

    def vertex_features(self, names: list[str]) -> list[torch.Tensor]:
        cache = {n: self.textures[n]() for n in set(names)}
        return [cache[n] for n in names]

    def forward(self, images: torch.Tensor, names: list[str], poses_init: torch.Tensor, K: torch.Tensor,
                iterations: int | None = None, target_mask: torch.Tensor | None = None) -> RePOSEOutput:
        """images (B,3,H,W) in [0,1]; names: B object names; poses_init (B,4,4); K (B,3,3) of the images."""
        unknown = [n for n in names if n not in self.textures]
        if unknown:
            raise ValueError(f"names: unknown object(s) {unknown}; this model knows {sorted(self.textures)}")
        if len(names) != images.shape[0]:
            raise ValueError(f"names: {len(names)} names for {images.shape[0]} images")
        fmap = self.unet(images)
        feats = self.vertex_features(names)
        damping = self.damping(images.shape[0])
        refiner = self.refiner(names, fmap.shape[1:3], iterations or self.iterations, fmap.device)
        res = refiner(fmap, feats, poses_init, K, damping=damping, target_mask=target_mask)
        return RePOSEOutput(res.poses, res.history, fmap, feats, damping, res)
