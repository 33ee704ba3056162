"""What a run shows: a progress bar, the held-out evaluation, overlays of held-out samples, the loss curve."""

from __future__ import annotations

import sys
import time

import numpy as np
import torch

from .loss import add_errors

__all__ = ["Progress", "evaluate", "save_overlays", "save_loss_curve"]


class Progress:
    """A plain progress bar on stderr (rewritten in place on a terminal; about 50 whole lines in a log)."""

    def __init__(self, total: int, start: int = 0, stream=sys.stderr):
        self.total, self.n, self.stream, self.t0 = total, start, stream, time.time()
        self.start = start
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.every = max(1, (total - start) // 50)

    def update(self, **stats):
        self.n += 1
        frac = self.n / self.total
        rate = (self.n - self.start) / max(time.time() - self.t0, 1e-9)
        eta = (self.total - self.n) / max(rate, 1e-9)
        bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
        text = " ".join(f"{k} {v}" if isinstance(v, str) else f"{k} {v:.4g}" for k, v in stats.items())
        line = f"[{bar}] {self.n}/{self.total} {text} ({rate:.2f} it/s, eta {eta:.0f}s)"
        if self.tty:
            self.stream.write(f"\r{line} ")
        elif self.n % self.every == 0 or self.n == self.total:
            self.stream.write(line + "\n")  # a log file or pipe gets whole lines, about 50 of them
        self.stream.flush()

    def close(self):
        if self.tty:
            self.stream.write("\n")


@torch.no_grad()
def evaluate(model, generator, samples: int, batch_size: int, iterations: int) -> dict:
    """ADD(-S) of the initial and refined poses on ``samples`` held-out synthetic samples."""
    from .. import metrics as M

    was_training = model.training
    model.eval()
    rows = {"add0": [], "add": [], "diam": []}
    done, index = 0, 0
    while done < samples:
        n = min(batch_size, samples - done)
        batch = generator.batch(index, n)
        index += 1
        out = model(batch.images, batch.names, batch.poses_init, batch.K, iterations=iterations)
        for key, poses in (("add0", batch.poses_init), ("add", out.poses)):
            rows[key].append(add_errors(model.meshes, batch.names, poses, batch.poses_gt, batch.symmetric).cpu())
        rows["diam"].append(batch.diameters.cpu())
        done += n
    model.train(was_training)
    e0, e1, d = (torch.cat(rows[k]) for k in ("add0", "add", "diam"))
    e1 = torch.where(torch.isfinite(e1), e1, torch.full_like(e1, float("inf")))
    return {"samples": samples, "acc_init": float(M.accuracy(e0, d)), "acc_refined": float(M.accuracy(e1, d)),
            "mean_add_init_mm": float(e0.mean()) * 1e3, "mean_add_refined_mm": float(e1.clamp(max=1.0).mean()) * 1e3,
            "median_add_init_mm": float(e0.median()) * 1e3, "median_add_refined_mm": float(e1.median()) * 1e3}


@torch.no_grad()
def save_overlays(model, generator, path: str, count: int = 6, iterations: int = 5, index: int = 0) -> str:
    """A PNG of ``count`` held-out samples (batch ``index`` of ``generator``): each image with the silhouette
    contours of the ground truth, the initial and the refined pose, and a legend."""
    from ..images import OVERLAY_COLORS, overlay_panels, write_png
    from ..render import render

    was_training = model.training
    model.eval()
    batch = generator.batch(index, count)
    out = model(batch.images, batch.names, batch.poses_init, batch.K, iterations=iterations)
    model.train(was_training)
    meshes = [model.meshes[n] for n in batch.names]
    size = batch.images.shape[2:]
    ones = [torch.ones(m.num_vertices, 1, device=batch.images.device) for m in meshes]
    outlines = [(label, render(meshes, ones, p.float(), batch.K, size).mask.cpu().numpy(), OVERLAY_COLORS[label])
                for label, p in (("truth", batch.poses_gt), ("initial", batch.poses_init),
                                 ("refined", out.poses.detach()))]
    images = (batch.images.permute(0, 2, 3, 1).clamp(0, 1).cpu().numpy() * 255).astype(np.uint8)
    return write_png(path, overlay_panels(images, outlines), overwrite=True)


def save_loss_curve(losses, path: str) -> str:
    """The run's loss curve (matplotlib PNG with axes, log scale and a moving average)."""
    from ..plots import plot_loss_curve

    return plot_loss_curve(losses, path, title=f"training loss ({len(losses)} steps)")
