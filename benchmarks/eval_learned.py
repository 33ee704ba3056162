"""Held-out evaluation of a learned RePOSE model: ADD(-S)@0.1d of the initial and refined poses per object and
preset, mean and median ADD(-S), and accuracy and time against the number of LM iterations (the paper's Table 6).

Samples come from :class:`repose_warp.data.synthetic.SyntheticGenerator` with a seed that training never uses
(training streams: ``--seed`` 0, evaluation after training: 1000; here 5000 by default). Times: ``RePOSE.forward``
(U-Net + iterations) per batch, CUDA events on a GPU, medians over the batches.

Example: ``python benchmarks/eval_learned.py --model linemod4 --presets lm lmo --samples 500 --json eval.json``
(``--model`` takes a shipped model name or a training checkpoint).
"""

import argparse
import json
import logging
import os
import statistics
import sys
import time

import torch

logger = logging.getLogger("eval_learned")


def load_model(spec: str, device, data: str):
    from repose_warp import pretrained

    if os.path.isfile(spec):
        return pretrained.from_checkpoint(spec, device, data or None)
    return pretrained.load(spec, device, data or None)


@torch.no_grad()
def evaluate_object(model, name, preset, samples, batch_size, iterations, seed, crop, background, data, mask,
                    image_scale=1.0):
    from repose_warp import metrics as M
    from repose_warp.data.linemod import LINEMOD_SYMMETRIC
    from repose_warp.data.synthetic import SyntheticGenerator
    from repose_warp.images import read_image
    from repose_warp.training import add_errors

    dev = next(model.parameters()).device
    gen = SyntheticGenerator({name: model.meshes[name]}, preset, [read_image(background)] if background else [],
                             LINEMOD_SYMMETRIC, crop, seed, dev, image_scale)
    errors = {k: [] for k in iterations}
    times = {k: [] for k in iterations}
    diam = []
    done, index = 0, 0
    while done < samples:
        n = min(batch_size, samples - done)
        batch = gen.batch(index, n)
        index += 1
        gt_mask = batch.masks if mask == "truth" else None
        for k in iterations:
            if dev.type == "cuda":
                start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                start.record()
            t0 = time.perf_counter()
            out = model(batch.images, batch.names, batch.poses_init, batch.K, iterations=k, target_mask=gt_mask,
                        mask="soft" if mask == "truth" else mask)
            if dev.type == "cuda":
                end.record()
                torch.cuda.synchronize()
                times[k].append(start.elapsed_time(end))
            else:
                times[k].append(1e3 * (time.perf_counter() - t0))
            e = add_errors(model.meshes, batch.names, out.poses, batch.poses_gt, batch.symmetric)
            errors[k].append(torch.where(torch.isfinite(e), e, torch.full_like(e, 1.0)).cpu())
        diam.append(batch.diameters.cpu())
        done += n
    d = torch.cat(diam)
    rows = {}
    for k in iterations:
        e = torch.cat(errors[k])
        rows[k] = {"acc": float(M.accuracy(e, d)), "mean_mm": float(e.mean()) * 1e3,
                   "median_mm": float(e.median()) * 1e3, "ms_per_batch": statistics.median(times[k][1:] or times[k])}
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, help="shipped model name (repose_warp.pretrained) or checkpoint path")
    ap.add_argument("--objects", nargs="+", help="objects to evaluate (default: all the model knows)")
    ap.add_argument("--presets", nargs="+", default=["lm", "lmo"])
    ap.add_argument("--samples", type=int, default=500, help="held-out samples per object and preset")
    ap.add_argument("--seed", type=int, default=5000, help="held-out stream seed (training uses 0 and 1000)")
    ap.add_argument("--iterations", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5])
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--crop", type=int, default=256)
    ap.add_argument("--image-scale", type=float, default=1.0, help="camera scale, as the model was trained with")
    ap.add_argument("--mask", default="soft", choices=["soft", "hard", "none", "truth"],
                    help="how the mask enters the LM: the mask head as soft weights (default) or hard target mask, none, or the ground truth as weights (ablation)")
    ap.add_argument("--data", default="", help="LineMOD models folder (default: the shared data)")
    ap.add_argument("--background", default="", help="a real frame for background crops (as in training)")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--lm", nargs="*", default=[], metavar="FIELD=VALUE",
                    help="override LMOptions fields of the model's loop, e.g. pyramid=1,  robust=huber (ablations)")
    ap.add_argument("--json", help="write the results to this file")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    model = load_model(args.model, args.device, args.data)
    if args.lm:
        import ast

        changes = {}
        for item in args.lm:
            key, _, text = item.partition("=")
            try:
                changes[key] = ast.literal_eval(text)
            except (ValueError, SyntaxError):
                changes[key] = text
        model.lm_options = model.lm_options.replace(**changes)
        model.refine_options.update(changes)
        model._refiners.clear()
    names = args.objects or sorted(model.meshes)
    card = torch.cuda.get_device_name() if torch.device(args.device).type == "cuda" else "cpu"
    results = {"card": card, "args": vars(args), "results": {}}
    final = max(args.iterations)
    for preset in args.presets:
        for name in names:
            rows = evaluate_object(model, name, preset, args.samples, args.batch_size, args.iterations, args.seed,
                                   args.crop, args.background, args.data, args.mask, args.image_scale)
            results["results"][f"{preset}/{name}"] = rows
            logger.info("%s %-8s ADD(-S)@0.1d %5.1f%% -> %5.1f%%  mean %6.2f -> %6.2f mm  median %6.2f -> %6.2f mm",
                        preset, name, 100 * rows[0]["acc"] if 0 in rows else float("nan"), 100 * rows[final]["acc"],
                        rows.get(0, rows[final])["mean_mm"], rows[final]["mean_mm"],
                        rows.get(0, rows[final])["median_mm"], rows[final]["median_mm"])
        logger.info("%s, iterations: %s", preset, "  ".join(
            f"{k}: {100 * statistics.mean(results['results'][f'{preset}/{n}'][k]['acc'] for n in names):.1f}% "
            f"({statistics.mean(results['results'][f'{preset}/{n}'][k]['ms_per_batch'] for n in names):.1f} ms)"
            for k in args.iterations))
    if args.json:
        from repose_warp.files import atomic_write_bytes

        atomic_write_bytes(args.json, json.dumps(results, indent=1).encode(), overwrite=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
