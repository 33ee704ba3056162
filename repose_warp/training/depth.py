"""``repose-warp train-depth``: train a model's depth head (:mod:`repose_warp.models.depth_head`) on its own outputs.

The rest of the model is fixed. The model refines synthetic samples of its own error preset (step gains as
fitted, no depth head); the head's inputs at each refined pose and the depth correction still needed,
``100 log(z_true / z_refined)``, are kept (float16 on the host, so the data is made once and read for several
epochs). The head trains on them with a smooth L1 loss and a one-cycle schedule, with flips and quarter turns
of all channels together as augmentation (they keep the scale the target measures); ``--jitter`` adds copies
of each refined sample moved along its ray and rendered again there, so one refinement gives several samples.
Its gain (how far the poses follow it, :data:`GAIN_CHOICES`) and its views (its prediction for the inputs as they
are, or the mean over their 8 flips and quarter turns) are then chosen by ADD(-S)@0.1d on validation samples of
another seed;
a head that does not help gets gain 0 and moves nothing. Before that, its ``min_agreement`` is set to the
validation samples' :data:`AGREEMENT_QUANTILE` quantile of :func:`~repose_warp.models.depth_head.agreement`
(mask against render, :func:`choose_min_agreement`): the head abstains where its inputs are unlike nearly all of
those it saw.

Seeds: training ``--seed`` (7000 by default), validation 6000; never the evaluation's 5000, the calibration's
3000 or the training streams' 0 and 1000.

Memory: ``samples x objects x ((d + 4) + (1 + jitter) (d + 1)) x S^2 x 2`` bytes of inputs, held once
(:class:`HeadInputs`: a refinement's image side, F_inp, mask and RGB, is stored once for all its moved copies),
``S`` the crop or the head's window (``--window``; 6400 samples of 4 objects of the CPU model's 96 px crops: 5.2
GB; 3200 with 3 copies each: 5.4 GB instead of 10.4 GB when every copy held all its channels).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import time

import torch
from torch import nn

from .. import metrics as M
from ..files import atomic_write_bytes
from ..models.depth_head import VIEWS, agreement, depth_target, move_along_ray
from .checkpoint import load_checkpoint, save_checkpoint

logger = logging.getLogger("repose_warp.train")

__all__ = ["HeadInputs", "collect", "fit_head", "choose_gain", "check_agreement_quantile", "check_jitter",
           "choose_min_agreement", "validate_gain", "train_depth_head", "main", "GAIN_CHOICES",
           "VALIDATION_SEED"]

GAIN_CHOICES = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0)
JITTER_PERCENT = 0.5  # spread of the copies' depth shifts (refined lm poses still need a median 0.3-0.55%)
AGREEMENT_QUANTILE = 0.02  # the head abstains below this quantile of its validation samples' agreement
VALIDATION_SEED = 6000
RESERVED_SEEDS = (0, 1000, 3000, 5000, VALIDATION_SEED)


class HeadInputs:
    """The depth head's unstandardised inputs of N samples (:func:`~repose_warp.models.depth_head.depth_head_inputs`,
    (N, 2d+5, H, W)), float16 on the host, stored in two parts so that moved copies of a refinement
    (:func:`collect`'s ``jitter``) share its image side:

    - ``image`` (M, d+4, H, W): F_inp, the mask head's probability and the RGB crop, one row per refinement;
    - ``render`` (N, d+1, H, W): the textures rendered at the sample's pose and its silhouette, one row per sample;
    - ``source`` (N,) int64: the ``image`` row of each sample.

    ``x[idx]`` (an int, a slice or an index tensor) assembles those samples' (n, 2d+5, H, W) float16 inputs in the
    head's channel order; ``len(x)`` is N and ``x.shape`` (N, 2d+5, H, W)."""

    def __init__(self, image: torch.Tensor, render: torch.Tensor, source: torch.Tensor):
        if image.ndim != 4 or render.ndim != 4 or image.shape[1] - render.shape[1] != 3 or render.shape[1] < 2 \
                or image.shape[2:] != render.shape[2:]:
            raise ValueError(f"image, render: expected (M, d+4, H, W) and (N, d+1, H, W), got "
                             f"{tuple(image.shape)}, {tuple(render.shape)}")
        if source.shape != (len(render),) or source.dtype != torch.int64 or \
                (len(source) and not 0 <= int(source.min()) <= int(source.max()) < len(image)):
            raise ValueError(f"source: expected ({len(render)},) int64 rows of image (0..{len(image) - 1})")
        self.image, self.render, self.source = image, render, source
        self.d = render.shape[1] - 1

    @classmethod
    def empty(cls, refinements: int, samples: int, channels: int, size) -> "HeadInputs":
        """Room for ``samples`` samples of ``refinements`` refinements, inputs of ``channels`` = 2d+5 channels of
        ``size`` (H, W); to be filled with :meth:`put`."""
        d = (channels - 5) // 2
        return cls(torch.empty((refinements, d + 4, *size), dtype=torch.float16),
                   torch.empty((samples, d + 1, *size), dtype=torch.float16), torch.zeros(samples, dtype=torch.int64))

    def split(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The image side (B, d+4, H, W) and render side (B, d+1, H, W) of full inputs ``x`` (B, 2d+5, H, W)."""
        d = self.d
        return (torch.cat([x[:, :d], x[:, 2 * d:2 * d + 1], x[:, 2 * d + 2:]], 1),
                torch.cat([x[:, d:2 * d], x[:, 2 * d + 1:2 * d + 2]], 1))

    def put(self, rows: slice, image_rows: slice, x: torch.Tensor, with_image: bool) -> None:
        """Store full inputs ``x`` (B, 2d+5, H, W) as samples ``rows`` drawn from refinements ``image_rows``; their
        image side is written only when ``with_image`` (the first of a refinement's copies)."""
        image, render = self.split(x)
        if with_image:
            self.image[image_rows] = image.half()
        self.render[rows] = render.half()
        self.source[rows] = torch.arange(image_rows.start, image_rows.stop)

    def __len__(self) -> int:
        return len(self.render)

    @property
    def shape(self) -> tuple:
        return (len(self.render), 2 * self.d + 5, *self.render.shape[2:])

    def __getitem__(self, idx) -> torch.Tensor:
        if isinstance(idx, int):
            idx = [idx]  # one sample, kept as a batch of one
        image, render = self.image[self.source[idx]], self.render[idx]
        d = self.d
        return torch.cat([image[:, :d], render[:, :d], image[:, d:d + 1], render[:, d:], image[:, d + 1:]], 1)

    def standardise_(self, mean: torch.Tensor, std: torch.Tensor, chunk: int = 2000) -> "HeadInputs":
        """Standardise in place by the per-channel ``mean`` / ``std`` (2d+5,) of the full inputs."""
        mi, mr = self.split(mean[None, :, None, None])
        si, sr = self.split(std[None, :, None, None])
        for part, m, sd in ((self.image, mi, si), (self.render, mr, sr)):
            _standardise_(part, m[0, :, 0, 0], sd[0, :, 0, 0], chunk)
        return self


def _return_freed_host_memory() -> None:
    """Hand the C heap's freed pages back to the system (glibc's ``malloc_trim``; nothing elsewhere). Each refined
    batch frees large temporaries between the growing input buffers, and glibc keeps them: measured on this
    project's CPU (``linemod4_h100``, 160 px window, 3 copies), the process grew by 32 MB per batch of 16 for 18 MB
    of inputs, and a run of 1600 samples per object ran out of 24 GB; trimmed after each batch it grows by the
    inputs alone."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


@torch.no_grad()
def collect(model, objects, preset: str, seed: int, samples: int, batch_size: int = 16, progress=None,
            backgrounds=(), jitter: int = 0, jitter_percent: float = JITTER_PERCENT) -> dict:
    """Refine ``samples`` samples of each of ``objects`` (``preset``, seed ``seed``, the model's crop and camera
    scale, ``backgrounds`` (images, as in training) behind them) with ``model`` (its depth head off) and return
    ``x`` the head's inputs, (N, C, H, W) float16 unstandardised on the host, as a :class:`HeadInputs`,
    ``agreement`` (N,) float32 their :func:`~repose_warp.models.depth_head.agreement`, ``y`` (N,) float32 the
    depth correction needed (percent), ``refined`` / ``truth`` (N,4,4) float64 poses, ``names`` (N object names)
    and ``diameters`` (N,) metres.

    ``jitter`` > 0 adds that many copies of each refined sample, each moved along its ray by a normal draw of
    ``jitter_percent`` percent (seeded by ``seed``) and the head's render-side inputs made again there: the image
    side (F_inp, mask, RGB) is the same and stored once, only the pose the head must correct differs. One
    refinement then gives ``1 + jitter`` samples, in that order per batch (``refined`` holds the moved poses)."""
    from ..data.linemod import LINEMOD_SYMMETRIC
    from ..data.synthetic import SyntheticGenerator

    device = next(model.parameters()).device
    enabled, model.depth_head_enabled = model.depth_head_enabled, False
    x, at, made = None, 0, 0  # the inputs are the run's largest tensors: filled in place, never concatenated
    refined, truth, names, diameters, agree = [], [], [], [], []
    draws = torch.Generator().manual_seed(seed)
    try:
        for name in objects:
            gen = SyntheticGenerator({name: model.meshes[name]}, preset, list(backgrounds), LINEMOD_SYMMETRIC,
                                     model.input_crop, seed, device, model.input_image_scale)
            done, index = 0, 0
            while done < samples:
                n = min(batch_size, samples - done)
                b = gen.batch(index, n)
                out = model(b.images, b.names, b.poses_init, b.K, validate=False)
                for copy in range(1 + jitter):
                    if copy:
                        shift = torch.randn(n, generator=draws, dtype=torch.float64) * jitter_percent
                        moved = dataclasses.replace(out, poses=move_along_ray(out.poses.detach().double(),
                                                                             shift.to(device)).to(out.poses.dtype))
                    else:
                        moved = out
                    xb = model.depth_head_inputs(moved, b.images, b.names, b.K)
                    agree.append(agreement(xb).cpu())
                    if x is None:
                        x = HeadInputs.empty(len(objects) * samples, len(objects) * samples * (1 + jitter),
                                             xb.shape[1], xb.shape[2:])
                    x.put(slice(at, at + n), slice(made, made + n), xb.half().cpu(), copy == 0)
                    at += n
                    refined.append(moved.poses.double().cpu())
                    truth.append(b.poses_gt.double().cpu())
                    diameters.append(b.diameters.double().cpu())
                    names += list(b.names)
                done, index, made = done + n, index + 1, made + n
                if device.type == "cpu":
                    _return_freed_host_memory()
                if progress:
                    progress.update(collect=name)
    finally:
        model.depth_head_enabled = enabled
    refined, truth = torch.cat(refined), torch.cat(truth)
    return {"x": x, "agreement": torch.cat(agree), "y": depth_target(refined, truth), "refined": refined,
            "truth": truth,
            "names": names, "diameters": torch.cat(diameters)}


def _standardise_(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, chunk: int = 2000) -> torch.Tensor:
    for a in range(0, len(x), chunk):  # in place: the inputs are the run's largest tensor
        x[a:a + chunk] = ((x[a:a + chunk].float() - mean[:, None, None]) / std[:, None, None]).half()
    return x


def fit_head(head, x: torch.Tensor, y: torch.Tensor, epochs: int, batch_size: int = 64, lr: float = 2e-3,
             seed: int = 0, progress=None) -> list[float]:
    """Train ``head`` (a :class:`~repose_warp.models.depth_head.DepthHead`, on the CPU or a GPU) on inputs ``x``
    (N, C, H, W) float16 (a tensor or :class:`HeadInputs`) and targets ``y`` (N,): its ``mean`` / ``std`` are set
    from ``x`` (first 2000 samples), ``x`` is standardised in place, then AdamW (weight decay 1e-4) with a
    one-cycle schedule peaking at ``lr``, smooth L1 loss (beta 0.3), a random horizontal flip and quarter turn per
    batch. Returns the batch losses; the
    head is left in eval mode."""
    device = head.mean.device
    sample = x[:2000].float()
    mean, std = sample.mean((0, 2, 3)), sample.std((0, 2, 3)) + 1e-3
    head.mean.copy_(mean.to(device))
    head.std.copy_(std.to(device))
    if isinstance(x, HeadInputs):
        x.standardise_(mean, std)
    else:
        _standardise_(x, mean, std)
    torch.manual_seed(seed)
    head.train()
    opt = torch.optim.AdamW(head.parameters(), lr, weight_decay=1e-4)
    per_epoch = max(1, len(x) // batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, lr, total_steps=epochs * per_epoch)
    losses = []
    for _ in range(epochs):
        perm = torch.randperm(len(x))
        for i in range(per_epoch):
            idx = perm[i * batch_size:(i + 1) * batch_size]
            xb = x[idx].to(device).float()
            if torch.rand(()) < 0.5:
                xb = xb.flip(3)
            xb = torch.rot90(xb, int(torch.randint(4, ())), (2, 3))
            loss = nn.functional.smooth_l1_loss(head(xb, standardised=True), y[idx].to(device), beta=0.3)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            losses.append(loss.item())
            if progress:
                progress.update(loss=losses[-1])
    head.eval()
    return losses


@torch.no_grad()
def predict(head, x: torch.Tensor, chunk: int = 256, views: int = 1) -> torch.Tensor:
    """(N,) the head's predictions (percent) for unstandardised inputs ``x`` (N, C, H, W; a tensor or
    :class:`HeadInputs`), on the host; ``views`` as in :meth:`~repose_warp.models.depth_head.DepthHead.forward`."""
    device = head.mean.device
    return torch.cat([head(x[a:a + chunk].to(device), views=views).float().cpu() for a in range(0, len(x), chunk)])


def accuracy(data: dict, poses: torch.Tensor, meshes: dict, max_points: int | None = None) -> dict:
    """``{object: ADD(-S)@0.1d}`` of ``poses`` (N,4,4) against ``data`` (from :func:`collect`), over every
    vertex of each mesh or every k-th, about ``max_points`` of them (ADD-S compares all pairs of points)."""
    from ..data.linemod import LINEMOD_SYMMETRIC
    from .calibrate import fit_points

    names = data["names"]
    out = {}
    for name in dict.fromkeys(names):
        rows = torch.tensor([i for i, n in enumerate(names) if n == name])
        points = meshes[name].vertices_on("cpu").double()
        if max_points:
            points = fit_points(points, max_points)
        err = M.add_or_add_s(poses[rows], data["truth"][rows], points, name in LINEMOD_SYMMETRIC)
        out[name] = float((err < 0.1 * data["diameters"][rows]).double().mean())
    return out


def choose_gain(data: dict, percent: torch.Tensor, meshes: dict) -> tuple[float, dict]:
    """The gain of :data:`GAIN_CHOICES` whose moved poses score the best mean ADD(-S)@0.1d over the objects of
    ``data`` (validation samples, :func:`collect`; ADD(-S) over about ``FIT_POINTS`` vertices of each mesh, as
    the step gains are fitted), the smaller on a tie; returns it and ``{gain: {object:
    accuracy}}``."""
    from .calibrate import FIT_POINTS

    table = {k: accuracy(data, move_along_ray(data["refined"], k * percent.double()), meshes, FIT_POINTS)
             for k in GAIN_CHOICES}
    mean = {k: sum(v.values()) / len(v) for k, v in table.items()}
    best = max(GAIN_CHOICES, key=lambda k: (round(mean[k], 9), -k))
    return best, table


def check_agreement_quantile(quantile: float) -> float:
    """``quantile`` if it is a number in [0, 1) (for :func:`choose_min_agreement`), else ValueError."""
    if not 0.0 <= quantile < 1.0:
        raise ValueError(f"quantile: expected a number in [0, 1), got {quantile!r}")
    return quantile


def check_jitter(jitter: int, jitter_percent: float) -> None:
    """ValueError unless ``jitter`` (moved copies per sample, :func:`collect`) is >= 0 and ``jitter_percent`` > 0."""
    if jitter < 0 or not jitter_percent > 0:
        raise ValueError(f"jitter, jitter_percent: expected >= 0 and > 0, got {jitter}, {jitter_percent}")


def choose_min_agreement(val: dict, quantile: float = AGREEMENT_QUANTILE) -> float:
    """The head's ``min_agreement`` for validation samples ``val`` (from :func:`collect`): their agreement's
    ``quantile``, rounded down to a multiple of 0.05 (0 for ``quantile`` 0: the head acts everywhere). The head
    then acts on inputs like all but about that fraction of those of its own preset."""
    if check_agreement_quantile(quantile) == 0.0:
        return 0.0
    q = float(torch.quantile(val["agreement"].double(), quantile))
    return round(max(0.0, (q + 1e-9) // 0.05 * 0.05), 2)


def validate_gain(model, val: dict, quantile: float = AGREEMENT_QUANTILE, views: int | None = None) -> dict:
    """Set the ``min_agreement`` of ``model``'s depth head by :func:`choose_min_agreement`, then its gain by
    :func:`choose_gain` on validation samples ``val`` (from :func:`collect`), the predictions of the samples
    below that agreement counted as 0, for the predictions of each of
    :data:`~repose_warp.models.depth_head.VIEWS` (``views`` None) or of ``views`` alone; the views whose best gain
    scores the best mean ADD(-S)@0.1d (the fewer on a tie) become the model's ``depth_head_views``. Returns
    ``{"gain", "views", "min_agreement", "agreement_quantile", "validation_acts", "validation_correlation",
    "validation_add_0.1d": {gain: {object: accuracy}}, "validation_views": {views: {"gain", "mean",
    "correlation"}}}``, the tables and correlation of the chosen views."""
    head = model.depth_head
    threshold = choose_min_agreement(val, quantile)
    head.min_agreement.fill_(threshold)
    acts = val["agreement"] >= float(head.min_agreement)
    trials = {}
    for v in (VIEWS if views is None else (views,)):
        percent = predict(head, val["x"], views=v)
        gain, table = choose_gain(val, torch.where(acts, percent, 0.0), model.meshes)
        corr = float(torch.corrcoef(torch.stack([percent, val["y"]]))[0, 1])
        trials[v] = (gain, table, corr, sum(table[gain].values()) / len(table[gain]))
    best = max(trials, key=lambda v: (round(trials[v][3], 9), -v))
    gain, table, corr, _ = trials[best]
    head.gain.fill_(gain)
    model.depth_head_views = best
    logger.info("depth head: validation correlation %.2f; acts where agreement >= %.2f (%.1f%% of the validation "
                "samples); %d view(s) (%s); gain %.2f; ADD(-S)@0.1d at gain 0 -> %.2f: %s", corr,
                float(head.min_agreement), 100 * float(acts.double().mean()), best,
                ", ".join(f"{v}: mean {t[3]:.2%} at gain {t[0]:.2f}" for v, t in trials.items()), gain, gain,
                ", ".join(f"{o} {table[0.0][o]:.1%} -> {table[gain][o]:.1%}" for o in table[0.0]))
    return {"gain": gain, "views": best, "min_agreement": threshold, "agreement_quantile": quantile,
            "validation_acts": round(float(acts.double().mean()), 4), "validation_correlation": round(corr, 4),
            "validation_add_0.1d": {str(k): {o: round(a, 4) for o, a in v.items()} for k, v in table.items()},
            "validation_views": {str(v): {"gain": t[0], "mean": round(t[3], 4), "correlation": round(t[2], 4)}
                                 for v, t in trials.items()}}


def train_depth_head(model, objects=None, samples: int = 6400, validation_samples: int = 256, epochs: int = 10,
                     seed: int = 7000, preset: str = "lm", batch_size: int = 64, lr: float = 2e-3,
                     progress: bool = True, background: str = "", window: int | None = None,
                     agreement_quantile: float = AGREEMENT_QUANTILE, jitter: int = 0,
                     jitter_percent: float = JITTER_PERCENT, views: int | None = None) -> dict:
    """Give ``model`` (a :class:`~repose_warp.models.RePOSE`) a new depth head trained on ``samples`` samples of
    each of ``objects`` (default: all the model's), with its gain chosen on ``validation_samples`` each (seed
    :data:`VALIDATION_SEED`); ``background``: an image file whose crops go behind the objects (as in the model's
    training); ``window``: the side of the part of each crop the head reads (0: the whole crop; None: the model's
    ``depth_head_window``); ``agreement_quantile``: see :func:`choose_min_agreement`; ``jitter`` /
    ``jitter_percent``: moved copies of each training sample (:func:`collect`; the validation samples are never
    moved); ``views``: the head's views (1 or 8; None: chosen on the validation samples, :func:`validate_gain`).
    The rest of the model is not changed; it is left in eval mode. Returns the record
    of the run (losses, the validation table, the chosen gain, correlations), as written into the checkpoint."""
    from .report import Progress

    if seed in RESERVED_SEEDS:
        raise ValueError(f"seed: {seed} is one of the reserved seeds {RESERVED_SEEDS} (training streams, "
                         "calibration, validation, evaluation); pick another")
    if min(samples, validation_samples, epochs, batch_size) < 1:
        raise ValueError("samples, validation_samples, epochs, batch_size: expected >= 1")
    check_jitter(jitter, jitter_percent)
    objects = list(objects or model.object_names)
    model._check_names(objects)
    if window is not None:  # the inputs are collected at the new head's window
        model.add_depth_head(window)
    model.eval()
    t0 = time.time()
    per_batch = 16
    bar = Progress(len(objects) * (-(-samples // per_batch) + -(-validation_samples // per_batch))) if progress \
        else None
    from ..images import read_image

    backgrounds = [read_image(background)] if background else []
    val = collect(model, objects, preset, VALIDATION_SEED, validation_samples, per_batch, bar, backgrounds)
    train = collect(model, objects, preset, seed, samples, per_batch, bar, backgrounds, jitter, jitter_percent)
    if bar:
        bar.close()
    collect_s = time.time() - t0
    head = model.add_depth_head()
    n = len(train["y"])
    bar = Progress(epochs * max(1, n // batch_size)) if progress else None
    losses = fit_head(head, train.pop("x"), train["y"], epochs, batch_size, lr, seed, bar)
    if bar:
        bar.close()
    fit_s = time.time() - t0 - collect_s
    record = {"objects": objects, "preset": preset, "background": background, "samples_per_object": samples,
              "jitter": jitter, "jitter_percent": jitter_percent if jitter else 0.0,
              "window": model.depth_head_window,
              "seed": seed, "validation_samples_per_object": validation_samples, "validation_seed": VALIDATION_SEED,
              "epochs": epochs, "batch_size": batch_size, "lr": lr,
              **validate_gain(model, val, agreement_quantile, views),
              "collect_s": round(collect_s, 1), "fit_s": round(fit_s, 1), "losses": [round(v, 5) for v in losses]}
    return record


def main(argv=None) -> int:
    from ..cli import HelpFormatter, check_device_arg

    ap = argparse.ArgumentParser(
        prog="repose-warp train-depth", formatter_class=HelpFormatter,
        description="Train a depth head for a trained model (a shipped model's name or a repose-warp train "
                    "checkpoint): the model refines synthetic samples, a small CNN learns the depth still wrong "
                    "at its refined poses, and its gain is chosen on validation samples. Writes OUT/depth.pt (the "
                    "whole model with its head: repose-warp eval --model OUT/depth.pt, python -m "
                    "repose_warp.pretrained export), OUT/depth.json and OUT/depth_loss.png.",
        epilog="example: repose-warp train-depth --model linemod4_cpu96 --samples 6400 --epochs 10 --out runs/depth")
    ap.add_argument("--model", required=True, help="shipped model name or repose-warp train checkpoint")
    ap.add_argument("--objects", nargs="+", help="objects to train on (default: all the model's)")
    ap.add_argument("--samples", type=int, default=6400, help="training samples per object")
    ap.add_argument("--validation-samples", type=int, default=256, help="per object, for choosing the gain")
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--lr", type=float, default=2e-3, help="peak learning rate of the one-cycle schedule")
    ap.add_argument("--seed", type=int, default=7000, help=f"training samples' seed (not one of {RESERVED_SEEDS})")
    ap.add_argument("--preset", default="", choices=["", "lm", "lmo"],
                    help="error preset of the samples (default: the one the model was trained on)")
    ap.add_argument("--background", default="", help="an image whose crops go behind the objects, as in the "
                                                     "model's training (e.g. a real frame; default: none)")
    ap.add_argument("--window", type=int, default=None,
                    help="side in pixels of the part of each crop the head reads, centred on the refined pose "
                         "(0: the whole crop; default: the model's, 0 for a model without a head); e.g. 160 for "
                         "the 256 px crops of linemod4_h100, whose objects span up to about 180 px")
    ap.add_argument("--jitter", type=int, default=0,
                    help="moved copies of each training sample: the refined pose shifted along its ray and the "
                         "render made again there, so one refinement gives 1 + JITTER samples (memory and training "
                         "time grow with them; the refinement, the costly part on a CPU, does not)")
    ap.add_argument("--jitter-percent", type=float, default=JITTER_PERCENT,
                    help="standard deviation of the copies' depth shifts, percent of the distance")
    ap.add_argument("--agreement-quantile", type=float, default=AGREEMENT_QUANTILE,
                    help="the head abstains for inputs whose agreement of predicted mask and render is below this "
                         "quantile of the validation samples' (0: it acts on every input)")
    ap.add_argument("--views", type=int, choices=list(VIEWS), default=None,
                    help="predict from the inputs as they are (1) or average the predictions of their 8 flips and "
                         "quarter turns (8: the head's network runs 8 times); default: whichever scores better on "
                         "the validation samples, 1 on a tie")
    ap.add_argument("--gain-only", action="store_true",
                    help="keep the model's trained depth head and only choose its least agreement, views and gain "
                         "again on the validation samples (e.g. after the rules for them changed)")
    ap.add_argument("--data", default="", help="LineMOD models folder (default: the data folder)")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--out", required=True, help="folder for depth.pt, depth.json, depth_loss.png (created; "
                                                 "existing files there are not replaced)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    check_device_arg(ap, args.device)
    if args.seed in RESERVED_SEEDS:
        ap.error(f"--seed {args.seed}: reserved for other sample streams {RESERVED_SEEDS}")
    if min(args.samples, args.validation_samples, args.epochs, args.batch_size) < 1:
        ap.error("--samples, --validation-samples, --epochs and --batch-size: expected >= 1")
    try:
        check_jitter(args.jitter, args.jitter_percent)
    except ValueError as exc:
        ap.error(f"--jitter / --jitter-percent: {exc}")
    if args.jitter and args.gain_only:
        ap.error("--jitter: --gain-only trains nothing")
    try:
        check_agreement_quantile(args.agreement_quantile)
    except ValueError as exc:
        ap.error(f"--agreement-quantile: {exc}")
    if args.window is not None:
        from ..models.repose import _check_window

        try:
            _check_window(args.window)
        except ValueError as exc:
            ap.error(f"--window {args.window}: {exc}")
    if args.window is not None and args.gain_only:
        ap.error("--window: --gain-only keeps the trained head, which reads the window it was trained on")
    paths = {k: os.path.join(args.out, f) for k, f in
             (("ckpt", "depth.pt"), ("json", "depth.json"), ("png", "depth_loss.png"))}
    existing = [p for p in paths.values() if os.path.exists(p)]
    if existing:
        raise FileExistsError(f"{', '.join(existing)} already exist(s); choose another --out")
    from .. import pretrained

    if os.path.isfile(args.model):
        source = load_checkpoint(args.model, map_location="cpu")
        config, steps, training = source.get("config", {}), int(source.get("step", 0)), source.get("training", {})
        earlier = source.get("depth_head", training.get("depth_head", {}))
    else:
        entry = pretrained.info(args.model)
        config, steps, training = entry.get("config", {}), int(entry.get("steps", 0)), entry.get("training", {})
        earlier = training.get("depth_head", {})
    model = pretrained.load(args.model, args.device, args.data or None)
    objects = args.objects or model.object_names
    unknown = [o for o in objects if o not in model.meshes]
    if unknown:
        ap.error(f"--objects: {args.model} does not know {unknown} (it refines {sorted(model.meshes)})")
    preset = args.preset or config.get("preset", "lm")
    if args.background and not os.path.isfile(args.background):
        raise FileNotFoundError(f"--background: no such file {args.background}")
    if args.gain_only:
        if model.depth_head is None:
            ap.error(f"--gain-only: {args.model} has no depth head to choose a gain for; train one first")
        from ..images import read_image
        from .report import Progress

        bar = Progress(len(objects) * -(-args.validation_samples // 16))
        val = collect(model, objects, preset, VALIDATION_SEED, args.validation_samples, 16, bar,
                      [read_image(args.background)] if args.background else [])
        bar.close()
        record = {**earlier, "gain_before": earlier.get("gain", float(model.depth_head.gain)),
                  "views_before": earlier.get("views", model.depth_head_views),
                  "validation_samples_per_object": args.validation_samples,
                  **validate_gain(model, val, args.agreement_quantile, args.views)}
    else:
        record = train_depth_head(model, objects, args.samples, args.validation_samples, args.epochs, args.seed,
                                  preset, args.batch_size, args.lr, background=args.background,
                                  window=args.window, agreement_quantile=args.agreement_quantile,
                                  jitter=args.jitter, jitter_percent=args.jitter_percent, views=args.views)
        record["source"] = args.model
    os.makedirs(args.out, exist_ok=True)
    save_checkpoint({"model": {k: v.cpu() for k, v in model.state_dict().items()},
                     "architecture": model.architecture(), "step": steps, "config": config, "stage": "depth",
                     "training": {**training, "depth_head": {k: v for k, v in record.items() if k != "losses"}},
                     "depth_head": record}, paths["ckpt"])
    atomic_write_bytes(paths["json"], json.dumps({k: v for k, v in record.items() if k != "losses"},
                                                 indent=1).encode())
    from ..plots import plot_loss_curve

    written = [paths["ckpt"], paths["json"]]
    if record.get("losses"):
        written.append(plot_loss_curve(record["losses"], paths["png"], overwrite=False,
                                       title=f"depth head loss ({len(record['losses'])} batches)"))
    logger.info("wrote %s", ", ".join(written))
    return 0
