"""Where a training step's time goes: synthetic batch, forward (U-Net + 5 LM iterations + loss), backward and
optimiser step, each timed with a device synchronisation around it; medians over ``--repeats`` steps after
``--warmup`` steps. Example: ``python benchmarks/bench_train_step.py --device cuda --batch-size 16``.

The synchronisations serialise host and device, so the sum is an upper bound of a training step's time; the
split is what this script is for (the training loop itself runs without them)."""

import argparse
import json
import logging
import statistics
import sys
import time

import torch

from repose_warp import training as T


def sync(device):
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", nargs="+", default=["ape"])
    ap.add_argument("--data", default="", help="LineMOD models folder (default: the shared data)")
    ap.add_argument("--background", default="", help="a real frame for background crops")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--crop", type=int, default=256)
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--region", default="mask_ring")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--json", help="write the medians (seconds) to this file")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    cfg = T.TrainConfig(objects=args.objects, data=args.data, background=args.background, device=args.device,
                        batch_size=args.batch_size, crop=args.crop, width=args.width, region=args.region,
                        eval_samples=0, alpha=1.0)
    model, gen, _ = T.build(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    rows = {"data": [], "forward": [], "backward": [], "step": []}
    for i in range(args.warmup + args.repeats):
        sync(args.device)
        t0 = time.perf_counter()
        batch = gen.batch(i, args.batch_size)
        sync(args.device)
        t1 = time.perf_counter()
        loss, _, _ = T.compute_loss(model, batch, cfg.alpha, cfg.iterations)
        sync(args.device)
        t2 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sync(args.device)
        t3 = time.perf_counter()
        if i >= args.warmup:
            for key, value in zip(rows, (t1 - t0, t2 - t1, t3 - t2, t3 - t0)):
                rows[key].append(value)
    medians = {k: statistics.median(v) for k, v in rows.items()}
    logging.info("batch %d, crop %d, %s: %s -> %.2f steps/s", args.batch_size, args.crop, args.device,
                 ", ".join(f"{k} {1e3 * v:.1f} ms" for k, v in medians.items()), 1 / medians["step"])
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "median_s": medians}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
