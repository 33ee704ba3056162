"""Training RePOSE end to end on synthetic renders of real meshes (the published code has no training).

``L = L_ADD(-S)(P_t, P_gt) + alpha * L_diff`` with ``L_diff`` the squared difference of ``F_inp`` and the
texture rendered at the ground-truth pose over the visible object mask, divided by the mask area; Adam,
learning rate halved on a schedule; 5 unrolled LM iterations.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import logging
import os
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import torch

logger = logging.getLogger("repose_warp.train")

DIFF_REGIONS = ("object", "crop")  # pixels of L_diff, see diff_mask
ADD_LOSSES = ("final", "ramp")  # which iterates L_ADD(-S) scores, see add_loss_weights


@dataclass
class TrainConfig:
    """Everything a run depends on (saved with every checkpoint)."""

    objects: list = field(default_factory=lambda: ["ape"])
    data: str = ""  # LineMOD models folder; default: ../shared/data/linemod/models or $REPOSE_WARP_DATA
    background: str = ""  # a real frame for background crops (YCB-Video 000001); optional
    preset: str = "lm"
    steps: int = 2000
    batch_size: int = 4
    lr: float = 1e-3
    lr_halve_every: int = 500
    alpha: float = 0.1
    iterations: int = 5
    crop: int = 256
    image_scale: float = 1.0  # scale of the LineMOD camera (0.5: objects half as large, for CPU runs)
    width: int = 64
    channels: int = 3
    region: str = "interior"  # pixel rule of the LM normal equations (see repose_warp.refine)
    diff_region: str = "object"  # pixels of L_diff: "object" (visible object, published) or "crop" (+ background)
    add_loss: str = "final"  # L_ADD(-S) of the final pose (published) or "ramp": of every iterate, weighted k
    seed: int = 0
    eval_seed: int = 1000
    eval_samples: int = 100
    checkpoint_every: int = 250
    max_minutes: float = 0.0  # stop (and checkpoint) after this much training time; 0 = no limit
    device: str = "cuda" if torch.cuda.is_available() else "cpu"
    out: str = "runs/repose"

    def validate(self):
        from .data.synthetic import PRESETS

        if self.preset not in PRESETS:
            raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {self.preset!r}")
        for name in ("steps", "batch_size", "iterations", "crop", "width", "channels", "lr_halve_every",
                     "checkpoint_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if self.crop % 8:
            raise ValueError(f"crop: must be a multiple of 8, got {self.crop}")
        if not (self.lr > 0) or not (self.alpha >= 0):
            raise ValueError("lr must be > 0 and alpha >= 0")
        if not self.objects:
            raise ValueError("objects: name at least one LineMOD object")
        from ._pipeline import REGIONS

        if self.region not in REGIONS:
            raise ValueError(f"region: expected one of {sorted(REGIONS)}, got {self.region!r}")
        if self.diff_region not in DIFF_REGIONS:
            raise ValueError(f"diff_region: expected one of {DIFF_REGIONS}, got {self.diff_region!r}")
        add_loss_weights(self.add_loss, self.iterations)
        return self


def default_data() -> str:
    from .bench import default_data_dir

    return default_data_dir()


def atomic_torch_save(obj, path: str):
    from .imageio import atomic_write_bytes

    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue(), overwrite=True)


def plot_curve(values, path: str, overwrite: bool = True, size=(240, 480)):
    """Loss curve PNG (log scale, white background, moving average in red)."""
    from .imageio import draw_polyline, write_png

    h, w = size
    img = np.full((h, w, 3), 255, np.uint8)
    v = np.log10(np.maximum(np.asarray(values, np.float64), 1e-12))
    if len(v) < 2:
        return write_png(path, img, overwrite=overwrite)
    k = max(1, len(v) // 50)
    smooth = np.convolve(v, np.ones(k) / k, mode="valid")
    lo, hi = float(v.min()), float(v.max()) if v.max() > v.min() else float(v.min()) + 1
    def xy(series, start):
        xs = 10 + (np.arange(len(series)) + start) / (len(v) - 1) * (w - 20)
        ys = h - 10 - (series - lo) / (hi - lo) * (h - 20)
        return xs, ys
    img[h - 10, 10 : w - 10] = 0
    img[10 : h - 10, 10] = 0
    draw_polyline(img, *xy(v, 0), (150, 150, 220))
    draw_polyline(img, *xy(smooth, (k - 1) / 2), (220, 30, 30))
    return write_png(path, img, overwrite=overwrite)


class Progress:
    """A plain progress bar on stderr (no dependency), with running statistics."""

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
        text = " ".join(f"{k} {v:.4g}" for k, v in stats.items())
        line = f"[{bar}] {self.n}/{self.total} {text} ({rate:.2f} it/s, eta {eta:.0f}s)"
        if self.tty:
            self.stream.write(f"\r{line} ")
        elif self.n % self.every == 0 or self.n == self.total:
            self.stream.write(line + "\n")  # a log file or pipe gets whole lines, about 50 of them
        self.stream.flush()

    def close(self):
        if self.tty:
            self.stream.write("\n")


def add_errors(meshes: dict, names: list, poses: torch.Tensor, poses_gt: torch.Tensor, symmetric: torch.Tensor):
    """(B,) ADD(-S) in metres of ``poses`` against ``poses_gt`` (B, 4, 4); ``names`` picks each sample's mesh
    from ``meshes`` and ``symmetric`` (B,) bool the ADD-S samples. One metric call per object in the batch."""
    from . import metrics as M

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
    from .render import interpolate_features, render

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


@torch.no_grad()
def evaluate(model, generator, samples: int, batch_size: int, iterations: int):
    """ADD(-S) of the initial and refined poses on ``samples`` held-out synthetic samples."""
    from . import metrics as M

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
    model.train()
    e0, e1, d = (torch.cat(rows[k]) for k in ("add0", "add", "diam"))
    e1 = torch.where(torch.isfinite(e1), e1, torch.full_like(e1, float("inf")))
    return {"samples": samples, "acc_init": float(M.accuracy(e0, d)), "acc_refined": float(M.accuracy(e1, d)),
            "mean_add_init_mm": float(e0.mean()) * 1e3, "mean_add_refined_mm": float(e1.clamp(max=1.0).mean()) * 1e3,
            "median_add_init_mm": float(e0.median()) * 1e3, "median_add_refined_mm": float(e1.median()) * 1e3}


@torch.no_grad()
def save_overlays(model, generator, path: str, count: int = 6, iterations: int = 5, index: int = 0) -> str:
    """A PNG of ``count`` held-out samples (batch ``index`` of ``generator``): the image with the silhouette
    contours of the ground truth (blue), the initial pose (red) and the refined pose (green)."""
    from .imageio import contour_panels, write_png
    from .render import render

    was_training = model.training
    model.eval()
    batch = generator.batch(index, count)
    out = model(batch.images, batch.names, batch.poses_init, batch.K, iterations=iterations)
    model.train(was_training)
    meshes = [model.meshes[n] for n in batch.names]
    size = batch.images.shape[2:]
    ones = [torch.ones(m.num_vertices, 1, device=batch.images.device) for m in meshes]
    masks = [render(meshes, ones, p.float(), batch.K, size).mask.cpu().numpy()
             for p in (batch.poses_gt, batch.poses_init, out.poses.detach())]
    images = (batch.images.permute(0, 2, 3, 1).clamp(0, 1).cpu().numpy() * 255).astype(np.uint8)
    panels = contour_panels(images, zip(masks, ((60, 120, 255), (255, 40, 40), (40, 255, 40))))
    return write_png(path, panels, overwrite=True)


def build(config: TrainConfig):
    from .data.synthetic import SyntheticGenerator, linemod_meshes
    from .imageio import read_png
    from .models import RePOSE

    config.validate()
    data = config.data or default_data()
    meshes, symmetric = linemod_meshes(data, config.objects)
    backgrounds = [read_png(config.background)] if config.background else []
    model = RePOSE(meshes, channels=config.channels, iterations=config.iterations, width=config.width,
                   region=config.region).to(config.device)
    train_gen = SyntheticGenerator(meshes, config.preset, backgrounds, symmetric, config.crop, config.seed,
                                   config.device, config.image_scale)
    eval_gen = SyntheticGenerator(meshes, config.preset, backgrounds, symmetric, config.crop, config.eval_seed,
                                  config.device, config.image_scale)
    return model, train_gen, eval_gen


def train(config: TrainConfig, resume: str | None = None, progress: bool = True) -> dict:
    """Train and return a summary (losses, evaluation). Writes checkpoints, ``config.json`` and
    ``loss_curve.png`` into ``config.out``; ``resume`` continues from a checkpoint of the same config."""
    torch.manual_seed(config.seed)
    model, train_gen, eval_gen = build(config)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=config.lr_halve_every, gamma=0.5)
    step, losses = 0, []
    if resume:
        state = torch.load(resume, map_location=config.device, weights_only=False)
        if state["config"]["objects"] != list(config.objects):
            raise ValueError(f"resume: checkpoint trained on {state['config']['objects']}, not {config.objects}")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        step, losses = state["step"], state["losses"]
        logger.info("resumed from %s at step %d", resume, step)
    os.makedirs(config.out, exist_ok=True)
    from .imageio import atomic_write_bytes

    atomic_write_bytes(os.path.join(config.out, "config.json"),
                       json.dumps(dataclasses.asdict(config), indent=1).encode(), overwrite=True)

    def save(tag):
        atomic_torch_save({"model": model.state_dict(), "optimizer": opt.state_dict(),
                           "scheduler": sched.state_dict(), "step": step, "losses": losses,
                           "config": dataclasses.asdict(config)}, os.path.join(config.out, f"{tag}.pt"))
        plot_curve(losses, os.path.join(config.out, "loss_curve.png"))

    bar = Progress(config.steps, step) if progress else None
    model.train()
    started = time.time()
    while step < config.steps:
        if config.max_minutes > 0 and time.time() - started > 60 * config.max_minutes:
            logger.info("stopping at step %d: --max-minutes %.1f reached", step, config.max_minutes)
            save("last")
            break
        batch = train_gen.batch(step, config.batch_size)
        loss, stats, _ = compute_loss(model, batch, config.alpha, config.iterations, config.diff_region,
                                      config.add_loss)
        opt.zero_grad(set_to_none=True)
        if torch.isfinite(loss) and loss.requires_grad:
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            opt.step()
        sched.step()
        step += 1
        losses.append(stats["loss"])
        if bar:
            bar.update(loss=stats["loss"], add_mm=stats["add_mm"], init_mm=stats["add0_mm"])
        if step % config.checkpoint_every == 0 or step == config.steps:
            save("last")
    if bar:
        bar.close()
    summary = {"steps": step, "losses": losses}
    if config.eval_samples > 0:
        summary["eval"] = evaluate(model, eval_gen, config.eval_samples, config.batch_size, config.iterations)
        atomic_write_bytes(os.path.join(config.out, "eval.json"), json.dumps(summary["eval"], indent=1).encode(),
                           overwrite=True)
        logger.info("held-out: %s", json.dumps(summary["eval"]))
        save_overlays(model, eval_gen, os.path.join(config.out, "eval_overlays.png"), min(6, config.eval_samples),
                      config.iterations)
    summary["model"] = model
    return summary


# --help text of every TrainConfig field (the CLI is generated from the dataclass)
FIELD_HELP = {
    "objects": "LineMOD object names to train on, e.g. ape cat (one texture network each)",
    "data": "LineMOD models folder (obj_*.ply, models_info.yml); default: $REPOSE_WARP_DATA or "
            "../shared/data/linemod/models",
    "background": "a real RGB frame (PNG) whose random crops are used as backgrounds, besides procedural ones",
    "preset": "initial-pose error model: 'lm' (PVNet on LineMOD, ~86%% ADD@0.1d) or 'lmo' (Occlusion-LineMOD, "
              "~41%%, heavier occlusion)",
    "steps": "optimiser steps (one synthetic batch each)",
    "batch_size": "samples per step",
    "lr": "Adam learning rate",
    "lr_halve_every": "halve the learning rate every this many steps",
    "alpha": "weight of L_diff (feature difference at the ground truth) in L = L_ADD(-S) + alpha * L_diff",
    "iterations": "unrolled Levenberg-Marquardt iterations per refinement",
    "crop": "side of the square crops (pixels) around the initial pose's projected box",
    "image_scale": "scale of the LineMOD camera; 0.5 makes objects half as large (small CPU runs)",
    "width": "channel width of the U-Net decoder's first level",
    "channels": "feature channels d of F_inp and of the deep textures",
    "region": "pixels of the LM normal equations: 'mask', 'mask_ring' or 'interior' (see repose_warp.refine)",
    "diff_region": "pixels of L_diff: 'object' (visible object, as published) or 'crop' (also the background)",
    "add_loss": "which poses L_ADD(-S) scores: 'final' (the refined pose, as published) or 'ramp' (every "
                "iterate k, weighted k)",
    "seed": "seed of the training stream (samples and initialisation)",
    "eval_seed": "seed of the held-out stream used for evaluation",
    "eval_samples": "held-out samples evaluated after training (0: skip)",
    "checkpoint_every": "write last.pt every this many steps",
    "max_minutes": "stop (and checkpoint) after this much training time; 0: no limit",
    "device": "torch device: cpu or cuda[:N]",
    "out": "run folder for checkpoints, config.json, loss_curve.png, eval.json and eval_overlays.png",
}


def main(argv=None) -> int:
    from .cli import HelpFormatter

    defaults = TrainConfig()
    ap = argparse.ArgumentParser(
        prog="repose-warp train",
        description="Train RePOSE (U-Net decoder, deep textures, damping) end to end on synthetic renders of "
                    "LineMOD meshes; writes checkpoints, a loss curve and a held-out evaluation into --out.",
        epilog="example: repose-warp train --objects ape --device cuda --max-minutes 10 --eval-samples 500",
        formatter_class=HelpFormatter)
    for f in dataclasses.fields(TrainConfig):
        value = getattr(defaults, f.name)
        if f.name == "objects":
            ap.add_argument("--objects", nargs="+", default=value, help=FIELD_HELP[f.name])
        else:
            ap.add_argument(f"--{f.name.replace('_', '-')}", type=type(value), default=value,
                            help=FIELD_HELP[f.name])
    ap.add_argument("--resume", help="checkpoint to continue from")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    config = TrainConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)})
    try:
        config.validate()
    except ValueError as exc:
        ap.error(str(exc))
    train(config, resume=args.resume)
    return 0


if __name__ == "__main__":
    sys.exit(main())
