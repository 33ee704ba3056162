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
The probe is the model's depth head (:mod:`repose_warp.models.depth_head`) trained by the same functions as
``repose-warp train-depth`` (:mod:`repose_warp.training.depth`), for one object and scored on the evaluation's
samples at fixed gains instead of a gain chosen on validation samples.

    python benchmarks/depth_probe.py --model linemod4_cpu96 --object ape --train-samples 25600 --epochs 10

Memory: the training inputs are held in float16, ``train_samples x C x crop^2 x 2`` bytes (25600 samples of
the CPU model: 5.2 GB; the whole run held about 16 GB).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

import torch

from repose_warp.files import atomic_write_bytes
from repose_warp.models.depth_head import DepthHead, move_along_ray
from repose_warp.training.depth import accuracy, collect, fit_head, predict

logger = logging.getLogger("repose_warp.depth_probe")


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
    test = collect(model, [args.object], "lm", 5000, args.test_samples)
    train = collect(model, [args.object], "lm", args.train_seed, args.train_samples)
    head = DepthHead(test["x"].shape[1])
    fit_head(head, train.pop("x"), train["y"], args.epochs)
    del train
    pred = predict(head, test["x"])

    def accuracy_of(poses):
        return accuracy(test, poses, model.meshes)[args.object]

    y = test["y"]
    result = {"model": args.model, "object": args.object, "train_samples": args.train_samples,
              "test_samples": args.test_samples, "epochs": args.epochs,
              "correlation": float(torch.corrcoef(torch.stack([pred, y]))[0, 1]),
              "needed_median_pct": float(y.abs().median()), "residual_median_pct": float((y - pred).abs().median()),
              "add_0.1d": {str(k): accuracy_of(move_along_ray(test["refined"], k * pred.double()))
                           for k in (0.0, 0.5, 1.0)},
              "add_0.1d_true_depth": accuracy_of(move_along_ray(test["refined"], y.double()))}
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
