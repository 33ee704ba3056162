"""Deep texture: a learnable latent per vertex through a 2-layer MLP (the published texture net)."""

from __future__ import annotations

import torch
from torch import nn


class TextureNet(nn.Module):
    """Per-vertex features of one mesh: ``features() -> (N, d)`` float32.

    A learnable latent (N, latent) -> Linear(latent, hidden) -> ReLU -> Linear(hidden, d).
    """

    def __init__(self, num_vertices: int, out_channels: int = 3, latent: int = 3, hidden: int = 32,
                 init: torch.Tensor | None = None):
        super().__init__()
        if num_vertices <= 0:
            raise ValueError(f"num_vertices: must be positive, got {num_vertices}")
        seed = init if init is not None else torch.randn(num_vertices, latent) * 0.5
        if seed.shape != (num_vertices, latent):
            raise ValueError(f"init: expected shape {(num_vertices, latent)}, got {tuple(seed.shape)}")
        self.latent = nn.Parameter(seed.float().clone())
        self.mlp = nn.Sequential(nn.Linear(latent, hidden), nn.ReLU(), nn.Linear(hidden, out_channels))

    def forward(self) -> torch.Tensor:
        return self.mlp(self.latent)
