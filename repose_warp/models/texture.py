"""Deep texture: a learnable latent per vertex through a 2-layer MLP (the published texture net)."""

from __future__ import annotations

import torch
from torch import nn


class TextureNet(nn.Module):
    """Per-vertex features of one mesh: ``features() -> (N, d)`` float32.

    A learnable latent (N, latent) -> Linear(latent, hidden) -> ReLU -> Linear(hidden, d).

    With ``init`` (N, latent) given, the MLP starts as the identity on the first ``min(latent, d)`` channels
    (``relu(x) - relu(-x) = x``; further channels start at zero, the other hidden units unread): the initial texture is ``init`` itself, e.g.
    the normalised object coordinates that the U-Net's dense stage learns to regress.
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
        if init is not None and hidden >= 2 * latent:
            k = min(latent, out_channels)
            first, second = self.mlp[0], self.mlp[2]
            with torch.no_grad():
                # the other hidden units keep their random input weights (so they can learn) and start unread
                second.weight.zero_(), second.bias.zero_()
                eye = torch.eye(latent)
                first.weight[:latent], first.weight[latent : 2 * latent] = eye, -eye
                first.bias[: 2 * latent] = 0
                second.weight[:k, :k] = torch.eye(k)
                second.weight[:k, latent : latent + k] = -torch.eye(k)

    def forward(self) -> torch.Tensor:
        return self.mlp(self.latent)
