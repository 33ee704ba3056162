"""Where a learned refiner loses on the ``lmo`` preset: its gross initial errors, or its heavier occlusion?

The ``lmo`` error preset (``repose_warp.data.synthetic.PRESETS``) differs from ``lm`` in three ways at once: a
larger error core (median 2.6 deg and 0.07 d against 1.3 deg and 0.05 d), 44% gross errors (8-40 deg, 0.25-0.8 d)
and heavier occlusion (20-60% of the object's box against 0-20%). This script separates them. A model refines
synthetic samples (``--samples`` per object and case, seed ``--seed``: by default the validation seed 6000, which
held-out figures never use) with 5 iterations, and ADD(-S)@0.1d is reported before and after refining for:

* ``lmo``: the preset as it is, split by the initial error into *core* samples (rotation < 8 deg and translation <
  0.25 d: the log-normal core; few core draws reach either bound) and *gross* ones;
* ``lmo core, lm occlusion``: the preset's core errors without gross errors, occluded as ``lm`` (0-20%);
* ``lmo core, lmo occlusion``: the same errors, occluded as ``lmo`` (20-60%);
* ``lm errors, lmo occlusion``: the ``lm`` preset's errors with ``lmo``'s occlusion.

The generator's own backgrounds, the model's crop and camera scale; the model as shipped (step gains and depth
head included) unless ``--no-depth-head``.

    python benchmarks/lmo_breakdown.py --model linemod4_cpu96 --samples 128
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys

import torch

from repose_warp.files import atomic_write_bytes

logger = logging.getLogger("repose_warp.lmo_breakdown")

GROSS_ROT_DEG, GROSS_TRANS_D = 8.0, 0.25  # the lower bounds of the preset's gross errors


def cases():
    """``{case name: PerturbationPreset}``, in report order."""
    from repose_warp.data.synthetic import PRESETS

    lm, lmo = PRESETS["lm"], PRESETS["lmo"]
    core = dataclasses.replace(lmo, outliers=0.0)
    return {"lmo": lmo,
            "lmo core, lm occlusion": dataclasses.replace(core, occlusion=lm.occlusion),
            "lmo core, lmo occlusion": core,
            "lm errors, lmo occlusion": dataclasses.replace(lm, occlusion=lmo.occlusion)}


@torch.no_grad()
def breakdown(model, objects, samples: int, seed: int, crop: int, image_scale: float, batch_size: int = 16,
              mask: str = "soft") -> dict:
    """``{case: {"initial": acc, "refined": acc, "samples": n}}`` (ADD(-S)@0.1d as fractions); the ``lmo`` case
    also as ``"lmo, core"`` and ``"lmo, gross"`` (split by the initial error)."""
    from repose_warp.evaluation import _TRUTH_MASKS, _errors, _generator
    from repose_warp.training.report import Progress

    device = next(model.parameters()).device
    out = {}
    bar = Progress(len(cases()) * len(objects) * -(-samples // batch_size))
    for case, preset in cases().items():
        e0s, e1s, core = [], [], []
        for name in objects:
            gen = _generator(model.meshes, name, preset, seed, crop, "", device, image_scale)
            done, index = 0, 0
            while done < samples:
                n = min(batch_size, samples - done)
                b = gen.batch(index, n)
                res = model(b.images, b.names, b.poses_init, b.K, iterations=5,
                            target_mask=b.masks if mask in _TRUTH_MASKS else None, mask=_TRUTH_MASKS.get(mask, mask))
                d = b.diameters.cpu()
                e0, r0, t0 = _errors(model.meshes, b, b.poses_init)
                e0s.append(e0 / d)
                e1s.append(_errors(model.meshes, b, res.poses)[0] / d)
                core.append((r0 < GROSS_ROT_DEG) & (t0 / d < GROSS_TRANS_D))
                index, done = index + 1, done + n
                bar.update(case=case, object=name)
        e0, e1, core = torch.cat(e0s), torch.cat(e1s), torch.cat(core)
        parts = {case: torch.ones_like(core)}
        if preset.outliers > 0:
            parts.update({f"{case}, core": core, f"{case}, gross": ~core})
        for key, sel in parts.items():  # an empty part (few samples) has no accuracy: None
            n = int(sel.sum())
            out[key] = {"samples": n, "initial": float((e0[sel] < 0.1).double().mean()) if n else None,
                        "refined": float((e1[sel] < 0.1).double().mean()) if n else None}
    bar.close()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--model", default="linemod4_cpu96", help="shipped model name or repose-warp train checkpoint")
    ap.add_argument("--objects", nargs="+", default=["ape", "cat", "duck", "eggbox"])
    ap.add_argument("--samples", type=int, default=128, help="samples per object and case")
    ap.add_argument("--seed", type=int, default=6000, help="sample stream seed (6000: validation)")
    ap.add_argument("--mask", default="soft", choices=["soft", "hard", "none", "truth", "truth_hard"],
                    help="how the mask enters the LM (as repose-warp eval --mask)")
    ap.add_argument("--no-depth-head", action="store_true", help="leave a model's depth head out")
    ap.add_argument("--data", default=None, help="LineMOD models folder (None: the data folder)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", default="lmo_breakdown.json", help="where to write the results (atomically)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.samples < 1:
        ap.error("--samples must be at least 1")
    from repose_warp import pretrained

    model = pretrained.load(args.model, device=args.device, models_dir=args.data)
    unknown = [o for o in args.objects if o not in model.meshes]
    if unknown:
        ap.error(f"--objects: {unknown} not known to {args.model} (it refines {sorted(model.meshes)})")
    if args.no_depth_head:
        model.depth_head_enabled = False
    results = breakdown(model, args.objects, args.samples, args.seed, model.input_crop, model.input_image_scale,
                        mask=args.mask)
    lines = ["| case | samples | initial ADD(-S)@0.1d | refined |", "| --- | --- | --- | --- |"]
    pct = lambda a: "-" if a is None else f"{100 * a:.1f}%"  # noqa: E731
    lines += [f"| {k} | {v['samples']} | {pct(v['initial'])} | {pct(v['refined'])} |" for k, v in results.items()]
    print("\n".join(lines))
    meta = {"model": args.model, "objects": args.objects, "samples": args.samples, "seed": args.seed,
            "mask": args.mask, "depth_head": not args.no_depth_head, "command": " ".join(sys.argv)}
    atomic_write_bytes(args.json, json.dumps({"meta": meta, "results": results}, indent=1).encode())
    logger.info("wrote %s", args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
