"""Per-axis step gains: the LM's refined pose read as a measurement and fused with the initial pose.

The learned features pin some directions of the pose better than others: on the models trained so far the
image-plane translation is refined well and depth and out-of-plane rotation poorly (BENCHMARKS.md, "Step
gains"). A gain per axis, fitted on samples whose truth is known, weighs the LM's step against the initial
pose axis by axis, as a Kalman update weighs a measurement against a prior.

The step of a sample is ``(omega, delta_t)`` in the camera frame (x right, y down, z forward), where
``exp(omega) = R_refined R_init^T`` (radians) and ``delta_t = t_refined - t_init`` (metres). With gains ``k``
(6,), the fused pose is ``R = exp(k_omega * omega) R_init``, ``t = t_init + k_t * delta_t``: ``k = 1`` is the LM's
pose, ``k = 0`` the initial one; gains above 1 lengthen a step the damping shortened.
"""

from __future__ import annotations

import torch

from .. import geometry as G

__all__ = ["apply_step_gain", "fit_step_gain", "GAIN_GRID"]

# values tried per axis by fit_step_gain (coordinate descent)
GAIN_GRID = (0.0, 0.1, 0.2, 0.3, 0.45, 0.6, 0.8, 1.0, 1.2, 1.4, 1.7, 2.0)


def _rotation_step(poses_init: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
    """(B, 3) ``omega`` with ``exp(omega) = R R_init^T``: the rotation's logarithm through ``atan2``, with
    finite gradients at and near zero (a rejected LM step leaves the rotation exactly unchanged)."""
    R = poses[:, :3, :3] @ poses_init[:, :3, :3].transpose(1, 2)
    v = 0.5 * torch.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], -1)
    cos = 0.5 * (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1)
    sin2 = (v * v).sum(-1)
    small = sin2 < 1e-12
    sin = torch.sqrt(torch.where(small, torch.ones_like(sin2), sin2))
    scale = torch.where(small, 1 + sin2 / 6, torch.atan2(sin, cos) / sin)  # theta / sin(theta)
    return v * scale[:, None]


def apply_step_gain(poses_init: torch.Tensor, poses: torch.Tensor, gain: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4) poses fused from ``poses_init`` and the LM's ``poses`` (B, 4, 4, object to camera, metres) with
    per-sample gains ``gain`` (B, 6: rotation x, y, z, then translation x, y, z, camera frame). Differentiable in
    ``poses`` and ``poses_init``. Samples whose six gains are all 1
    get ``poses`` back unchanged (no round trip through the rotation's logarithm)."""
    if gain.shape != (poses.shape[0], 6):
        raise ValueError(f"gain: expected ({poses.shape[0]}, 6), got {tuple(gain.shape)}")
    gain = gain.to(poses.dtype)
    omega = _rotation_step(poses_init, poses)
    fused = poses.clone()
    fused[:, :3, :3] = G.so3_exp(omega * gain[:, :3]) @ poses_init[:, :3, :3]
    fused[:, :3, 3] = poses_init[:, :3, 3] + gain[:, 3:] * (poses[:, :3, 3] - poses_init[:, :3, 3])
    identity = (gain == 1).all(1)
    return torch.where(identity[:, None, None], poses, fused)


def fit_step_gain(poses_init: torch.Tensor, poses: torch.Tensor, poses_gt: torch.Tensor, points: torch.Tensor,
                  symmetric: bool, diameter: float, sweeps: int = 2,
                  grid=GAIN_GRID, clip: float = 0.2) -> torch.Tensor:
    """(6,) gains of one object minimising the mean ADD(-S) / diameter, clipped at ``clip`` (so that gross
    errors, which no gain repairs, do not decide), of the fused poses over ``N`` calibration samples.

    Args: poses_init, poses, poses_gt (N, 4, 4): initial, refined (the LM's, without gains) and true poses;
    points (P, 3) model points in metres (a few hundred suffice); symmetric: score with ADD-S; diameter:
    metres. Coordinate descent over ``grid``, axis by axis, ``sweeps`` times, starting from 1 (the LM's pose);
    deterministic.
    """
    from .. import metrics as M

    if not (poses_init.shape == poses.shape == poses_gt.shape) or poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError("poses_init, poses, poses_gt: expected three (N, 4, 4) tensors of one shape")
    if poses.shape[0] < 1:
        raise ValueError("fit_step_gain: needs at least one calibration sample")
    p0, p, gt = (t.detach().double() for t in (poses_init, poses, poses_gt))
    pts = points.detach().to(p.device, torch.float64)
    sym = torch.full((p.shape[0],), bool(symmetric), device=p.device)

    def score(g):
        fused = apply_step_gain(p0, p, g.expand(p.shape[0], 6))
        return float((M.add_or_add_s(fused, gt, pts, sym) / diameter).clamp(max=clip).mean())

    gain = torch.ones(6, dtype=torch.float64, device=p.device)
    for _ in range(sweeps):
        for axis in range(6):
            trials = []
            for v in grid:
                g = gain.clone()
                g[axis] = v
                trials.append((score(g), abs(v - 1.0), v))  # ties go to the gain closest to 1
            gain[axis] = min(trials)[2]
    return gain.float()
