"""Is the depth a learned model leaves wrong recoverable from what the model sees? A trained probe answers.

Every remaining `lm` failure of the shipped models is a depth error (``benchmarks/error_decomposition.py``), and
the learned LM's own depth step carries little of the needed correction. This probe asks whether a small CNN,
trained for that alone, can read the correction from the model's outputs at its refined pose:

* inputs (``C`` = 2 d + 5 channels at the crop's size): F_inp, the textures rendered at the refined pose, the mask
  head's probability, the render's silhouette and the RGB crop, each channel standardised;
* target: ``100 log(z_true / z_refined)``, the relative depth correction in percent;
* training samples from ``--train-seed``, held-out ones from seed 5000 (the evaluation's samples), both of the
  `lm` preset with the model's crop and camera scale and the generator's own backgrounds; flips and quarter
  turns of every channel together as augmentation (they keep the scale the target measures).

It reports the probe's correlation with the needed correction on the held-out samples and ADD(-S)@0.1d of the
refined poses moved along their rays by ``k`` times the prediction, ``k`` in 0, 0.5, 1 (0: the model's poses).
The probe is not part of the model: this measures whether building such a depth head is worth a GPU's training.

    python benchmarks/depth_probe.py --model linemod4_cpu96 --object ape --train-samples 25600 --epochs 10

Memory: the training inputs are held in float16, ``train_samples x C x crop^2 x 2`` bytes (25600 samples of
the CPU model: 5.2 GB; the whole run held about 16 GB).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time

import torch
from torch import nn

from repose_warp import metrics as M
from repose_warp.files import atomic_write_bytes

logger = logging.getLogger("repose_warp.depth_probe")


def depth_target(refined: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """(B,) float32: ``100 log(z_true / z_refined)`` of (B,4,4) poses, the relative depth correction in percent."""
    return (100 * torch.log(truth[:, 2, 3].double() / refined[:, 2, 3].double())).float()


def moved_along_ray(poses: torch.Tensor, percent: torch.Tensor) -> torch.Tensor:
    """(B,4,4) ``poses`` with each translation scaled by ``exp(percent / 100)``: the depth changed by that
    relative amount, the image position kept."""
    out = poses.clone()
    out[:, :3, 3] = poses[:, :3, 3] * torch.exp(percent.to(poses.dtype) / 100)[:, None]
    return out


def collect(model, name: str, seed: int, samples: int, batch_size: int = 16) -> dict:
    """Refine ``samples`` `lm` samples of object ``name`` (seed ``seed``) with ``model``; return the probe's inputs
    ``x`` (N, C, H, W) float16 (unstandardised), ``y`` (N,) its target, and the ``refined`` and ``truth`` poses."""
    from repose_warp.data.linemod import LINEMOD_SYMMETRIC
    from repose_warp.data.synthetic import SyntheticGenerator
    from repose_warp.render import render

    mesh = model.meshes[name]
    gen = SyntheticGenerator({name: mesh}, "lm", [], LINEMOD_SYMMETRIC, model.input_crop, seed, "cpu",
                             model.input_image_scale)
    xs, refined, truth = [], [], []
    done, index = 0, 0
    while done < samples:
        n = min(batch_size, samples - done)
        b = gen.batch(index, n)
        with torch.no_grad():
            out = model(b.images, b.names, b.poses_init, b.K)
            size = tuple(out.mask_logits.shape[1:])
            rr = render([mesh] * n, out.vertex_features, out.poses.float(), b.K, size)
        xs.append(torch.cat([out.feature_map.permute(0, 3, 1, 2), rr.features.permute(0, 3, 1, 2),
                             torch.sigmoid(out.mask_logits)[:, None], rr.mask[:, None].float(), b.images], 1).half())
        refined.append(out.poses.double())
        truth.append(b.poses_gt.double())
        done, index = done + n, index + 1
        if index % 100 == 0:
            logger.info("seed %d: %d / %d samples", seed, done, samples)
    refined, truth = torch.cat(refined), torch.cat(truth)
    return {"x": torch.cat(xs), "y": depth_target(refined, truth), "refined": refined, "truth": truth}


def probe_net(channels: int) -> nn.Module:
    """Four stride-2 blocks (32-128 channels), global average pooling, one linear output."""
    def block(i, o):
        return nn.Sequential(nn.Conv2d(i, o, 3, 2, 1), nn.BatchNorm2d(o), nn.ReLU(),
                             nn.Conv2d(o, o, 3, 1, 1), nn.BatchNorm2d(o), nn.ReLU())
    return nn.Sequential(block(channels, 32), block(32, 64), block(64, 96), block(96, 128),
                         nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(128, 1))


def train_probe(x: torch.Tensor, y: torch.Tensor, epochs: int, batch_size: int = 64, lr: float = 2e-3,
                seed: int = 0):
    """Train :func:`probe_net` on standardised ``x`` (N,C,H,W) float16 and ``y`` (N,) with a smooth L1 loss and
    a one-cycle schedule; returns the network in eval mode."""
    torch.manual_seed(seed)
    net = probe_net(x.shape[1])
    opt = torch.optim.AdamW(net.parameters(), lr, weight_decay=1e-4)
    per_epoch = max(1, len(x) // batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, lr, total_steps=epochs * per_epoch)
    t0 = time.time()
    for epoch in range(epochs):
        perm = torch.randperm(len(x))
        for i in range(per_epoch):
            idx = perm[i * batch_size:(i + 1) * batch_size]
            xb = x[idx].float()
            if torch.rand(()) < 0.5:
                xb = xb.flip(3)
            xb = torch.rot90(xb, int(torch.randint(4, ())), (2, 3))
            loss = nn.functional.smooth_l1_loss(net(xb).squeeze(1), y[idx], beta=0.3)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        logger.info("epoch %d / %d: last batch loss %.3f (%.0f s)", epoch + 1, epochs, loss.item(), time.time() - t0)
    return net.eval()


def standardise(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, chunk: int = 2000) -> torch.Tensor:
    return torch.cat([((x[a:a + chunk].float() - mean) / std).half() for a in range(0, len(x), chunk)])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="linemod4_cpu96", help="a shipped model's name or a checkpoint")
    ap.add_argument("--object", default="ape")
    ap.add_argument("--train-samples", type=int, default=25600)
    ap.add_argument("--test-samples", type=int, default=512)
    ap.add_argument("--train-seed", type=int, default=7000, help="never the evaluation's 5000")
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--data", default="", help="LineMOD models folder (default: the shared data)")
    ap.add_argument("--json", help="write the results to this file")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.train_seed == 5000:
        ap.error("--train-seed: 5000 is the held-out seed")
    if min(args.train_samples, args.test_samples, args.epochs) < 1:
        ap.error("--train-samples, --test-samples and --epochs: expected >= 1")
    from repose_warp import pretrained

    model = pretrained.load(args.model, device="cpu", models_dir=args.data or None)
    if args.object not in model.object_names:
        ap.error(f"--object: {args.model} knows {sorted(model.object_names)}")
    test = collect(model, args.object, 5000, args.test_samples)
    train = collect(model, args.object, args.train_seed, args.train_samples)
    mean = train["x"][:2000].float().mean((0, 2, 3), keepdim=True)
    std = train["x"][:2000].float().std((0, 2, 3), keepdim=True) + 1e-3
    net = train_probe(standardise(train["x"], mean, std), train["y"], args.epochs)
    del train
    with torch.no_grad():
        x = standardise(test["x"], mean, std)
        pred = torch.cat([net(x[a:a + 256].float()).squeeze(1) for a in range(0, len(x), 256)])
    mesh = model.meshes[args.object]
    points, d = mesh.vertices_on("cpu").double(), mesh.diameter
    from repose_warp.data.linemod import LINEMOD_SYMMETRIC

    def accuracy(poses):
        return float((M.add_or_add_s(poses, test["truth"], points, args.object in LINEMOD_SYMMETRIC)
                      < 0.1 * d).float().mean())

    y = test["y"]
    result = {"model": args.model, "object": args.object, "train_samples": args.train_samples,
              "test_samples": args.test_samples, "epochs": args.epochs,
              "correlation": float(torch.corrcoef(torch.stack([pred, y]))[0, 1]),
              "needed_median_pct": float(y.abs().median()), "residual_median_pct": float((y - pred).abs().median()),
              "add_0.1d": {str(k): accuracy(moved_along_ray(test["refined"], k * pred)) for k in (0.0, 0.5, 1.0)},
              "add_0.1d_true_depth": accuracy(moved_along_ray(test["refined"], y))}
    logger.info("%s, %s, %d training samples, %d epochs: correlation %.2f; |correction needed| median %.3f%%, "
                "after the probe %.3f%%; ADD(-S)@0.1d %s (k: 0 / 0.5 / 1), with the true depth %.1f%%",
                args.model, args.object, args.train_samples, args.epochs, result["correlation"],
                result["needed_median_pct"], result["residual_median_pct"],
                " / ".join(f"{v:.1%}" for v in result["add_0.1d"].values()), 100 * result["add_0.1d_true_depth"])
    if args.json:
        atomic_write_bytes(args.json, json.dumps(result, indent=1).encode(), overwrite=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
