"""Pose-accuracy metrics (batched torch, on the tensors' device; metres and degrees).

Standard definitions: ADD (mean distance of corresponding model points), ADD-S (mean distance to the nearest
model point, for symmetric objects), accuracy at 0.1 x diameter (LineMOD), AUC of ADD(-S) over 0-10 cm
(YCB-Video), rotation / translation errors, 2D projection error, 5 cm 5 deg.
"""

from __future__ import annotations

import torch

from .geometry import project_points, rotation_error_deg, translation_error

__all__ = ["add", "add_s", "add_or_add_s", "accuracy", "auc", "projection_error", "cm_deg",
           "rotation_error_deg", "translation_error"]


def _transform(poses: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4), (N, 3) or (B, N, 3) -> (B, N, 3)."""
    if points.ndim == 2:
        points = points.expand(poses.shape[0], -1, -1)
    return points @ poses[:, :3, :3].transpose(1, 2) + poses[:, None, :3, 3]


def add(poses_pred: torch.Tensor, poses_gt: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """(B,) mean over model points of ``|(R^ X + t^) - (R X + t)|``; points (N, 3) or (B, N, 3), metres."""
    return (_transform(poses_pred, points) - _transform(poses_gt, points)).norm(dim=-1).mean(-1)


def add_s(poses_pred: torch.Tensor, poses_gt: torch.Tensor, points: torch.Tensor, chunk: int = 2048,
          max_elements: int = 1 << 25) -> torch.Tensor:
    """(B,) mean over predicted points of the distance to the nearest ground-truth point (symmetric objects).

    The distance matrices are built in blocks of at most ``chunk`` predicted points and about ``max_elements``
    entries (samples x points x points), so that memory stays bounded for large batches and meshes."""
    return _mean_nearest(_transform(poses_pred, points), _transform(poses_gt, points), chunk, max_elements)


def _mean_nearest(pred: torch.Tensor, gt: torch.Tensor, chunk: int, max_elements: int) -> torch.Tensor:
    """(B, N, k), (B, M, k) -> (B,) mean over ``pred``'s points of the distance to the nearest ``gt`` point, in
    blocks (see :func:`add_s`)."""
    B, N = pred.shape[:2]
    rows = max(1, max_elements // max(N, 1))  # (sample, point) rows per block
    per_sample = max(1, min(B, rows // N)) if rows >= N else 1
    chunk = max(1, min(N, rows, chunk))
    out = []
    for b0 in range(0, B, per_sample):
        p, g = pred[b0 : b0 + per_sample], gt[b0 : b0 + per_sample]
        nearest = torch.cat([torch.cdist(p[:, s : s + chunk], g).amin(-1) for s in range(0, N, chunk)], 1)
        out.append(nearest.mean(-1))
    return torch.cat(out)


def add_or_add_s(poses_pred, poses_gt, points, symmetric) -> torch.Tensor:
    """ADD-S where ``symmetric`` (a bool or (B,) bool tensor), ADD elsewhere."""
    sym = torch.as_tensor(symmetric, device=poses_pred.device).expand(poses_pred.shape[0])
    out = add(poses_pred, poses_gt, points)
    if bool(sym.any()):
        idx = torch.nonzero(sym).flatten()
        pts = points if points.ndim == 2 else points[idx]
        out = out.clone()
        out[idx] = add_s(poses_pred[idx], poses_gt[idx], pts)
    return out


def accuracy(errors: torch.Tensor, diameters, fraction: float = 0.1) -> torch.Tensor:
    """Fraction of errors below ``fraction x diameter`` (the LineMOD ADD(-S) accuracy), a 0-dim tensor."""
    d = torch.as_tensor(diameters, dtype=errors.dtype, device=errors.device)
    return (errors < fraction * d).float().mean()


def auc(errors: torch.Tensor, max_threshold: float = 0.1, steps: int = 1000) -> torch.Tensor:
    """Area under the accuracy-vs-threshold curve for thresholds in [0, max_threshold] (metres), in [0, 1]."""
    thresholds = torch.linspace(0, max_threshold, steps + 1, dtype=torch.float64, device=errors.device)
    acc = (errors.double()[None, :] < thresholds[:, None]).double().mean(1)
    return torch.trapezoid(acc, thresholds) / max_threshold


def projection_error(poses_pred, poses_gt, points, K, symmetric=False, chunk: int = 2048,
                     max_elements: int = 1 << 25) -> torch.Tensor:
    """(B,) mean 2D distance (pixels) between model points projected with the two poses; ``K`` (3, 3) or
    (B, 3, 3). Where ``symmetric`` (a bool or (B,) bool tensor): from each point projected with the predicted pose
    to the nearest point projected with the true one (the 2D twin of ADD-S, blocked as :func:`add_s`)."""
    pred, gt = project_points(points, poses_pred, K), project_points(points, poses_gt, K)
    out = (pred - gt).norm(dim=-1).mean(-1)
    sym = torch.as_tensor(symmetric, device=poses_pred.device).expand(poses_pred.shape[0])
    if bool(sym.any()):
        idx = torch.nonzero(sym).flatten()
        out = out.clone()
        out[idx] = _mean_nearest(pred[idx], gt[idx], chunk, max_elements)
    return out


def cm_deg(poses_pred, poses_gt, cm: float = 5.0, deg: float = 5.0) -> torch.Tensor:
    """(B,) bool: translation error below ``cm`` centimetres and rotation error below ``deg`` degrees."""
    return (translation_error(poses_pred, poses_gt) < cm / 100) & (
        rotation_error_deg(poses_pred[:, :3, :3], poses_gt[:, :3, :3]) < deg)
