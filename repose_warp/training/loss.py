"""The training loss: ``L = L_ADD(-S) + alpha * L_diff`` (RePOSE), and its parts."""

from __future__ import annotations

import torch

from .config import ADD_LOSSES, DIFF_REGIONS

__all__ = ["add_errors", "diff_mask", "add_loss_weights", "mask_loss", "feature_stage_loss", "compute_loss",
           "stage_loss"]


def add_errors(meshes: dict, names: list, poses: torch.Tensor, poses_gt: torch.Tensor, symmetric,
               max_points: int = 0):
    """(B,) ADD(-S) in metres of ``poses`` against ``poses_gt`` (B, 4, 4); ``names`` picks each sample's mesh
    from ``meshes``; ``max_points`` > 0 scores every k-th vertex, about that many (0: every vertex): ADD over
    them, ADD-S from each to the nearest of every vertex (an estimate of the error over every vertex).
    ``symmetric``: the ADD-S samples, as a (B,) bool tensor, or as the set of object names scored with ADD-S
    (``SyntheticBatch.symmetric_names``), which needs no host synchronisation on a GPU (a tensor there is read
    back once). One metric call per object in the batch; each object's sample indices go to the device
    through pinned memory, without waiting for the stream."""
    from .. import metrics as M
    from ..batch import host_to_device
    from .calibrate import fit_points

    if isinstance(symmetric, torch.Tensor):
        flags = [bool(f) for f in symmetric.reshape(-1).tolist()]
        if len(flags) != len(names):
            raise ValueError(f"symmetric: {len(flags)} flags for {len(names)} samples")
    else:
        flags = [n in symmetric for n in names]
    out = poses.new_zeros(len(names))
    for name in dict.fromkeys(names):
        rows = [b for b, n in enumerate(names) if n == name]
        idx = host_to_device(rows, torch.int64, poses.device)
        sym = [flags[b] for b in rows]
        sym = sym[0] if len(set(sym)) == 1 else torch.tensor(sym)  # one bool per object, as a batch has
        points = meshes[name].vertices_on(poses.device)
        query = fit_points(points, max_points) if max_points > 0 else None
        err = M.add_or_add_s(poses[idx], poses_gt[idx], points, sym, query_points=query)
        out = out.index_put((idx,), err)
    return out


def diff_mask(visible: torch.Tensor, rendered_at_gt: torch.Tensor, diff_region: str = "object") -> torch.Tensor:
    """(B, H, W) bool pixels of L_diff. ``visible``: the object's unoccluded pixels in the image;
    ``rendered_at_gt``: the mask rendered at the ground truth. "object": visible object pixels (the published
    loss); "crop": those and the background, where F_inp is pulled to the renderer's zero background; object
    pixels hidden by an occluder are left out in both."""
    if diff_region == "object":
        return visible & rendered_at_gt
    if diff_region == "crop":
        return visible | ~rendered_at_gt
    raise ValueError(f"diff_region: expected one of {DIFF_REGIONS}, got {diff_region!r}")


def add_loss_weights(add_loss: str, iterations: int) -> list:
    """Weights of the iterates 1..iterations in L_ADD(-S). "final": only the refined pose (the published
    loss); "ramp": every iterate, iterate k weighted k / sum(1..iterations), so that early iterations are
    pushed towards the truth too while the final pose still counts most."""
    if add_loss == "final":
        return [0.0] * (iterations - 1) + [1.0]
    if add_loss == "ramp":
        total = iterations * (iterations + 1) / 2
        return [k / total for k in range(1, iterations + 1)]
    raise ValueError(f"add_loss: expected one of {ADD_LOSSES}, got {add_loss!r}")


def mask_loss(mask_logits: torch.Tensor, visible: torch.Tensor) -> torch.Tensor:
    """(B,) binary cross-entropy of the mask head's logits (B,H,W) against the visible-object mask (B,H,W)
    bool, averaged over each crop's pixels, the positives weighted so that they count as much as the
    background (an object covers a few per cent of a crop)."""
    target = visible.float()
    pos = target.mean((1, 2), keepdim=True).clamp(1e-3, 0.5)
    weight = torch.where(visible, 0.5 / pos, 0.5 / (1 - pos))
    bce = torch.nn.functional.binary_cross_entropy_with_logits(mask_logits, target, weight=weight, reduction="none")
    return bce.mean((1, 2))


def _masked_mean_sq(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B,) squared difference summed over channels, averaged over the pixels of mask (B,H,W)."""
    m = mask.unsqueeze(-1).float()
    return (((a - b) ** 2) * m).sum((1, 2, 3)) / m.sum((1, 2, 3)).clamp(min=1)


def _mask_iou(mask_logits: torch.Tensor, visible: torch.Tensor) -> torch.Tensor:
    pred = mask_logits.detach() > 0
    inter = (pred & visible).sum((1, 2)).float()
    union = (pred | visible).sum((1, 2)).float().clamp(min=1)
    return (inter / union).mean()


def feature_stage_loss(model, batch, diff_region: str = "object", mask_weight: float = 1.0):
    """The dense stage's loss of one synthetic batch; returns (loss, stats: 0-d tensors, detached).

    ``L = L_diff + mask_weight * L_mask``: L_diff as in :func:`compute_loss`, with the textures fixed (their
    current values, detached: at the start of training the normalised object coordinates), so the U-Net learns to
    regress them; L_mask: :func:`mask_loss`. No refinement runs."""
    from ..render import render
    from .distributed import unwrap

    net = unwrap(model)  # ``model`` may be a DistributedDataParallel wrapper: called, its module read
    fmap, logits = model(batch.images, batch.names, batch.poses_init, batch.K, features_only=True)
    meshes = [net.meshes[n] for n in batch.names]
    with torch.no_grad():
        feats = [f.detach() for f in net.vertex_features(batch.names)]
        # the batch's own poses and K, and the model's textures (a non-finite loss is dropped by the loop):
        # no value checks, so that the step never waits for the device
        at_gt = render(meshes, feats, batch.poses_gt, batch.K, fmap.shape[1:3], validate=False)
    l_diff = _masked_mean_sq(fmap, at_gt.features, diff_mask(batch.masks, at_gt.mask, diff_region))
    l_mask = mask_loss(logits, batch.masks)
    loss = l_diff.mean() + mask_weight * l_mask.mean()
    stats = {"loss": loss.detach(), "diff": l_diff.detach().mean(), "mask_bce": l_mask.detach().mean(),
             "mask_iou": _mask_iou(logits, batch.masks)}
    return loss, stats


def _symmetric_of(batch):
    """The batch's ADD-S objects as host names when it carries them (a :class:`SyntheticBatch`), else its tensor."""
    names = getattr(batch, "symmetric_names", None)
    return names if names is not None else batch.symmetric


def compute_loss(model, batch, alpha: float, iterations: int, diff_region: str = "object", add_loss: str = "final",
                 mask_weight: float = 0.0, fixed_point_weight: float = 0.0, loss_points: int = 0):
    """Training loss of one synthetic batch; returns (loss, stats: 0-d detached tensors, model output). Nothing
    here waits for the device (no host synchronisation).

    ``L = L_ADD(-S) [metres] + alpha * L_diff + mask_weight * L_mask``; ``L_ADD(-S)``: mean ADD(-S) of the
    refined poses against the ground truth, or a weighted sum over the iterates (:func:`add_loss_weights`);
    ``L_diff``: squared feature difference of F_inp and the textures rendered at the ground truth, summed over
    channels, averaged over the pixels of :func:`diff_mask`; ``L_mask``: :func:`mask_loss` of the mask head.
    ``fixed_point_weight`` > 0 adds that weight times the mean ADD(-S) of a second refinement on the same
    features started *at the ground truth*: its drift, which is zero only where the true pose is a fixed point of
    the LM on the learned features. ``loss_points`` > 0: every ADD(-S) here scores about that many model points
    per object (every k-th vertex; :func:`add_errors`), 0: every vertex."""
    from ..render import interpolate_features, render
    from .distributed import unwrap

    weights = add_loss_weights(add_loss, iterations)
    out = model(batch.images, batch.names, batch.poses_init, batch.K, iterations=iterations, validate=False)
    model = unwrap(model)  # a DistributedDataParallel wrapper is called, its module read
    sym = _symmetric_of(batch)
    add = add_errors(model.meshes, batch.names, out.poses, batch.poses_gt, sym, loss_points)
    scored = [(w, add if k == iterations else
               add_errors(model.meshes, batch.names, out.history[k], batch.poses_gt, sym, loss_points))
              for k, w in enumerate(weights, start=1) if w > 0]
    meshes = [model.meshes[n] for n in batch.names]
    with torch.no_grad():
        at_gt = render(meshes, [f.detach() for f in out.vertex_features], batch.poses_gt, batch.K,
                       out.feature_map.shape[1:3], validate=False)
    f_gt = interpolate_features(at_gt, meshes, out.vertex_features, validate=False)
    l_diff = _masked_mean_sq(out.feature_map, f_gt, diff_mask(batch.masks, at_gt.mask, diff_region))
    l_mask = mask_loss(out.mask_logits, batch.masks)
    # non-finite refinements (diverged poses) must not poison the optimiser: they are skipped
    ok = torch.stack([torch.isfinite(a) for _, a in scored]).all(0)
    count = ok.sum().clamp(min=1)
    l_add = sum(w * torch.where(ok, a, 0.0).sum() / count for w, a in scored)
    loss = l_add + alpha * l_diff.mean() + mask_weight * l_mask.mean()
    drift = None
    if fixed_point_weight > 0:
        at_truth = model.refine_features(out.feature_map, out.mask_logits, batch.names, batch.poses_gt, batch.K,
                                         iterations, None, "soft", validate=False)
        drift = add_errors(model.meshes, batch.names, at_truth.poses, batch.poses_gt, sym, loss_points)
        drift = torch.where(torch.isfinite(drift), drift, 0.0)
        loss = loss + fixed_point_weight * drift.mean()
    with torch.no_grad():
        add0 = add_errors(model.meshes, batch.names, batch.poses_init, batch.poses_gt, sym, loss_points)
    stats = {"loss": loss.detach(), "add_mm": add.detach().mean() * 1e3, "add0_mm": add0.mean() * 1e3,
             "diff": l_diff.detach().mean(), "mask_iou": _mask_iou(out.mask_logits, batch.masks)}
    if drift is not None:
        stats["drift_mm"] = drift.detach().mean() * 1e3
    return loss, stats, out


def stage_loss(model, batch, config, stage: str):
    """(loss, stats) of one batch in ``stage`` ("features" or "refine") with ``config``'s loss options: the one
    loss a training step takes (the loop, the step benchmark and the distributed test all call this)."""
    if stage == "features":
        return feature_stage_loss(model, batch, config.diff_region, config.mask_weight)
    loss, stats, _ = compute_loss(model, batch, config.alpha, config.iterations, config.diff_region, config.add_loss,
                                  config.mask_weight, config.fixed_point_weight, config.loss_points)
    return loss, stats
