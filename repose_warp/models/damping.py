"""Learnable Levenberg-Marquardt damping.

The published code predicts lambda with an MLP on the mean residual because its H is not normalised: the
scale of J^T J changes with the object's size, distance and feature magnitudes. Here the solver damps the
Jacobi-scaled system (H + lambda diag(H)), whose diagonal is 1 whatever those scales, so lambda is
dimensionless and one learned value per iteration is enough; ``lambda = softplus(raw) >= 0`` keeps a
gradient everywhere (a ReLU output would stop learning once it hits 0).
"""

from __future__ import annotations

import math

import torch
from torch import nn


class LearnedDamping(nn.Module):
    """``forward(batch) -> (batch,)`` non-negative damping factors, learned (one scalar)."""

    def __init__(self, initial: float = 1e-2):
        super().__init__()
        if not initial > 0:
            raise ValueError(f"initial: must be positive, got {initial}")
        self.raw = nn.Parameter(torch.tensor(math.log(math.expm1(initial)), dtype=torch.float32))

    def forward(self, batch: int) -> torch.Tensor:
        return nn.functional.softplus(self.raw).expand(batch)
