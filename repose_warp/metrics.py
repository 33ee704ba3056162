"""Pose-accuracy metrics (batched torch, on the tensors' device; metres and degrees).

Standard definitions: ADD (mean distance of corresponding model points), ADD-S (mean distance to the nearest
model point, for symmetric objects), accuracy at 0.1 x diameter (LineMOD), AUC of ADD(-S) over 0-10 cm
(YCB-Video), rotation / translation errors, 2D projection error, 5 cm 5 deg.
"""

from __future__ import annotations

import torch

from .geometry import project_points, rotation_error_deg, translation_error

__all__ = ["add", "add_s", "add_or_add_s", "NearestPoints", "accuracy", "auc", "projection_error", "cm_deg",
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
          max_elements: int = 1 << 25, query_points: torch.Tensor | None = None) -> torch.Tensor:
    """(B,) mean over predicted points of the distance to the nearest ground-truth point (symmetric objects).

    ``query_points`` (N', 3): score only these points at the predicted pose (e.g. a subset of ``points``, for a
    cheaper estimate), each against its nearest of all of ``points`` at the true pose (default: ``points``).

    Exact. On the CPU, with one point set for all samples ((N, 3), N >= :data:`CLUSTERED_MIN_POINTS`), the
    nearest points are found by :class:`NearestPoints` in the model frame (a pruned search over clusters of the
    points), and the distances are then computed from the two poses, so gradients flow to both as through a
    brute-force minimum. Otherwise (and on a GPU, where the brute force is fast and the pruned search would
    synchronise with the host) the distance matrices are built in blocks of at most ``chunk`` predicted points
    and about ``max_elements`` entries (samples x points x points), so that memory stays bounded."""
    query = points if query_points is None else query_points
    if points.ndim == 2 and points.shape[0] >= CLUSTERED_MIN_POINTS and points.device.type == "cpu":
        with torch.no_grad():  # predicted point i in the true pose's model frame: T_gt^-1 T_pred X_i
            rel = torch.linalg.solve(poses_gt.detach(), poses_pred.detach())
            nearest = NearestPoints(points.detach(), max_elements).indices(_transform(rel, query.detach()))
        pred, gt = _transform(poses_pred, query), _transform(poses_gt, points)
        matched = torch.gather(gt, 1, nearest[..., None].expand(-1, -1, 3))
        return (pred - matched).norm(dim=-1).mean(-1)
    return _mean_nearest(_transform(poses_pred, query), _transform(poses_gt, points), chunk, max_elements)


CLUSTERED_MIN_POINTS = 1024  # below this many points ADD-S uses the blocked brute force


class NearestPoints:
    """Exact nearest neighbours in a fixed point set (M, k), by a pruned search over clusters of it.

    The points are binned into grid cells of about sqrt(M) points each. For a query q, the nearest cell
    representative (the member closest to its cell's centroid) bounds the nearest distance from above by U; a
    cell whose bounding ball (centroid c, radius r) has ``|q - c| - r > U`` cannot hold a nearer point and is
    skipped; every other cell is searched exhaustively. The result is a brute-force search's (up to ties between
    equidistant points) at a fraction of its cost for queries near the set (ADD-S of refined poses: about 10x
    on an 18k-point LineMOD mesh). ``max_elements`` bounds the (queries x cells) blocks."""

    def __init__(self, points: torch.Tensor, max_elements: int = 1 << 25):
        if points.ndim != 2 or points.shape[0] == 0 or points.shape[1] > 3:
            raise ValueError(f"points: expected a non-empty (M, k) tensor with k <= 3, got {tuple(points.shape)}")
        self.points, self.max_elements = points, max_elements
        M, k = points.shape
        lo, span = points.amin(0), (points.amax(0) - points.amin(0)).clamp(min=1e-12)
        target, best = M ** 0.5, None
        for n in (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64):
            cell = torch.clamp(((points - lo) / span * n).long(), max=n - 1)
            key = (cell * torch.tensor([n * n, n, 1][3 - k:], device=points.device)).sum(1)
            cells, inverse = torch.unique(key, return_inverse=True)
            if best is None or abs(cells.numel() - target) < abs(best[0] - target):
                best = (cells.numel(), inverse)
        C, inverse = best
        counts = torch.bincount(inverse, minlength=C)
        order = torch.argsort(inverse, stable=True)
        self.members = list(torch.split(order, counts.tolist()))  # point indices, cell by cell
        centroid = torch.zeros(C, k, dtype=points.dtype, device=points.device).index_add_(0, inverse, points)
        centroid /= counts[:, None].to(points.dtype)
        gap = (points - centroid[inverse]).norm(dim=1)
        self.radius = torch.zeros(C, dtype=points.dtype, device=points.device).scatter_reduce(
            0, inverse, gap, "amax")
        nearest_gap = torch.full((C,), float("inf"), dtype=points.dtype, device=points.device).scatter_reduce(
            0, inverse, gap, "amin")
        is_rep = gap <= nearest_gap[inverse]
        self.representative = torch.full((C,), M, dtype=torch.long, device=points.device).scatter_reduce(
            0, inverse[is_rep], torch.nonzero(is_rep).flatten(), "amin")
        self.centroid = centroid
        self.slack = 1e-5 * float(span.max())  # covers the bounds' rounding; a cell is at worst searched in vain

    def indices(self, queries: torch.Tensor) -> torch.Tensor:
        """(..., k) queries -> (...,) long index of the nearest point of the set."""
        shape = queries.shape[:-1]
        q = queries.reshape(-1, queries.shape[-1]).to(self.points.dtype)
        out = torch.empty(q.shape[0], dtype=torch.long, device=q.device)
        reps = self.points[self.representative]
        block = max(1, self.max_elements // len(self.members))
        for q0 in range(0, q.shape[0], block):
            qb = q[q0 : q0 + block]
            best_d, best_cell = torch.cdist(qb, reps).min(1)
            best_i = self.representative[best_cell]
            lower = torch.cdist(qb, self.centroid) - self.radius
            candidate = (lower <= (best_d + self.slack)[:, None]).T.contiguous()  # (cells, queries)
            for cell, members in enumerate(self.members):
                rows = torch.nonzero(candidate[cell]).flatten()
                if rows.numel() == 0:
                    continue
                d, j = torch.cdist(qb[rows], self.points[members]).min(1)
                better = d < best_d[rows]
                rows = rows[better]
                best_d[rows], best_i[rows] = d[better], members[j[better]]
            out[q0 : q0 + block] = best_i
        return out.reshape(shape)


def _mean_nearest(pred: torch.Tensor, gt: torch.Tensor, chunk: int, max_elements: int) -> torch.Tensor:
    """(B, N, k), (B, M, k) -> (B,) mean over ``pred``'s points of the distance to the nearest ``gt`` point, in
    blocks (see :func:`add_s`)."""
    B, N, M = pred.shape[0], pred.shape[1], gt.shape[1]
    rows = max(1, max_elements // max(M, 1))  # (sample, point) rows per block, each against M points
    per_sample = max(1, min(B, rows // N)) if rows >= N else 1
    chunk = max(1, min(N, rows, chunk))
    out = []
    for b0 in range(0, B, per_sample):
        p, g = pred[b0 : b0 + per_sample], gt[b0 : b0 + per_sample]
        # the nearest points from distances taken about the true points' centre: on a GPU torch.cdist expands
        # |a - b|^2 = |a|^2 + |b|^2 - 2 a.b, whose float32 rounding grows with |a|^2 (an object 0.8 m away: ~1e-5 m
        # on a 4 mm distance); the distances themselves are then exact differences of the matched points
        with torch.no_grad():
            centre = g.detach().mean(1, keepdim=True)
            pc, gc = p.detach() - centre, g.detach() - centre
            nearest = torch.cat([torch.cdist(pc[:, s : s + chunk], gc).argmin(-1) for s in range(0, N, chunk)], 1)
        matched = torch.gather(g, 1, nearest[..., None].expand(-1, -1, g.shape[-1]))
        out.append((p - matched).norm(dim=-1).mean(-1))
    return torch.cat(out)


def add_or_add_s(poses_pred, poses_gt, points, symmetric, query_points=None) -> torch.Tensor:
    """ADD-S where ``symmetric`` (a bool or (B,) bool tensor), ADD elsewhere. A Python bool decides on the host;
    a tensor is read back (one host synchronisation on a GPU) to pick the ADD-S samples. ``query_points`` (N', 3),
    with (N, 3) ``points``: the points scored (ADD over them; ADD-S from them to the nearest of ``points``, see
    :func:`add_s`); default ``points``."""
    query = points if query_points is None else query_points
    if isinstance(symmetric, bool):
        if symmetric:
            return add_s(poses_pred, poses_gt, points, query_points=query_points)
        return add(poses_pred, poses_gt, query)
    sym = torch.as_tensor(symmetric, device=poses_pred.device).expand(poses_pred.shape[0])
    out = add(poses_pred, poses_gt, query)
    if bool(sym.any()):
        idx = torch.nonzero(sym).flatten()
        pts = points if points.ndim == 2 else points[idx]
        out = out.clone()
        out[idx] = add_s(poses_pred[idx], poses_gt[idx], pts, query_points=query_points)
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
