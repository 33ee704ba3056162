"""The training loss: ``L = L_ADD(-S) + alpha * L_diff`` (RePOSE), and its parts."""

from __future__ import annotations

import torch

from .config import ADD_LOSSES, DIFF_REGIONS

__all__ = ["add_errors", "diff_mask", "add_loss_weights", "compute_loss"]


def add_errors(meshes: dict, names: list, poses: torch.Tensor, poses_gt: torch.Tensor, symmetric: torch.Tensor):
    """(B,) ADD(-S) in metres of ``poses`` against ``poses_gt`` (B, 4, 4); ``names`` picks each sample's mesh
    from ``meshes`` and ``symmetric`` (B,) bool the ADD-S samples. One metric call per object in the batch."""
    from .. import metrics as M

    out = poses.new_zeros(len(names))
    for name in dict.fromkeys(names):
        idx = torch.tensor([b for b, n in enumerate(names) if n == name], device=poses.device)
        err = M.add_or_add_s(poses[idx], poses_gt[idx], meshes[name].vertices_on(poses.device), symmetric[idx])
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


def compute_loss(model, batch, alpha: float, iterations: int, diff_region: str = "object", add_loss: str = "final"):
    """Training loss of one synthetic batch; returns (loss, stats dict, model output).

    ``L = L_ADD(-S) [metres] + alpha * L_diff``; ``L_ADD(-S)``: mean ADD(-S) of the refined poses against the
    ground truth, or a weighted sum over the iterates (:func:`add_loss_weights`); ``L_diff``: squared feature
    difference of F_inp and the textures rendered at the ground truth, summed over channels, averaged over the
    pixels of :func:`diff_mask`."""
    from ..render import interpolate_features, render

    weights = add_loss_weights(add_loss, iterations)
    out = model(batch.images, batch.names, batch.poses_init, batch.K, iterations=iterations)
    add = add_errors(model.meshes, batch.names, out.poses, batch.poses_gt, batch.symmetric)
    scored = [(w, add if k == iterations else
               add_errors(model.meshes, batch.names, out.history[k], batch.poses_gt, batch.symmetric))
              for k, w in enumerate(weights, start=1) if w > 0]
    meshes = [model.meshes[n] for n in batch.names]
    with torch.no_grad():
        at_gt = render(meshes, [f.detach() for f in out.vertex_features], batch.poses_gt, batch.K,
                       out.feature_map.shape[1:3])
    f_gt = interpolate_features(at_gt, meshes, out.vertex_features)
    mask = diff_mask(batch.masks, at_gt.mask, diff_region).unsqueeze(-1).float()
    area = mask.sum((1, 2, 3)).clamp(min=1)
    l_diff = (((out.feature_map - f_gt) ** 2) * mask).sum((1, 2, 3)) / area
    # non-finite refinements (diverged poses) must not poison the optimiser: they are skipped
    ok = torch.stack([torch.isfinite(a) for _, a in scored]).all(0)
    l_add = sum(w * a[ok].mean() for w, a in scored) if bool(ok.any()) else add.new_zeros(())
    loss = l_add + alpha * l_diff.mean()
    with torch.no_grad():
        add0 = add_errors(model.meshes, batch.names, batch.poses_init, batch.poses_gt, batch.symmetric)
    stats = {"loss": float(loss.detach()), "add_mm": float(add.detach().mean()) * 1e3, "add0_mm": float(add0.mean()) * 1e3,
             "diff": float(l_diff.detach().mean())}
    return loss, stats, out
