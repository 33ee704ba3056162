"""Refinement demos.

Geometric (default): refine perturbed poses of a mesh against features rendered at the true pose. The texture
is the mesh's normalised object coordinates (no learning): this exercises rendering, Jacobians and the batched
LM solver end to end. Default mesh: the Stanford bunny that ships with warp-lang.

Learned (``--learned``): a shipped pretrained RePOSE model (:mod:`repose_warp.pretrained`) refines initial poses
of its object in synthetic shaded crops (held-out seed), from the images alone; needs the LineMOD meshes.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

import numpy as np
import torch

from .lm import REGIONS, region_help

logger = logging.getLogger("repose_warp.demo")


def default_mesh():
    """The Stanford bunny of warp-lang's assets, centred and scaled to a 15 cm object."""
    import warp.examples

    import repose_warp as rw

    mesh = rw.load_usd_mesh(os.path.join(warp.examples.get_asset_directory(), "bunny.usd"), "/root/bunny")
    centre = (mesh.vertices.min(0) + mesh.vertices.max(0)) / 2
    scale = 0.15 / mesh.diameter
    return rw.make_mesh((mesh.vertices - centre) * scale, mesh.faces, name="bunny")


def overlay(target, masks_init, masks_final) -> np.ndarray:
    """Panels of the target features with the initial and refined silhouettes, and a legend."""
    from .images import OVERLAY_COLORS, overlay_panels

    images = (np.clip(target, 0, 1) * 200 + 30 * (target.sum(-1, keepdims=True) == 0)).astype(np.uint8)
    return overlay_panels(images, (("initial", masks_init, OVERLAY_COLORS["initial"]),
                                   ("refined", masks_final, OVERLAY_COLORS["refined"])))


def run(mesh=None, batch: int = 5, iterations: int = 10, rotation_deg: float = 8.0, translation: float = 0.015,
        size=(192, 256), device: str = "cpu", seed: int = 0, region: str = "auto"):
    """Run the demo; returns a dict with the per-iteration median errors and the images for the overlay."""
    import repose_warp as rw
    from repose_warp import geometry as G

    mesh = mesh or default_mesh()
    dev = torch.device(device)
    gen = torch.Generator().manual_seed(seed)
    poses_gt = G.sample_look_at_poses(batch, gen, up=(0.0, 1.0, 0.0)).to(dev)
    K = G.pinhole_intrinsics(*size, 500.0).to(dev)
    feats = torch.from_numpy(mesh.normalized_coordinates()).to(dev)
    target = rw.render(mesh, feats, poses_gt, K, size)
    init = G.perturb_poses(poses_gt, rotation_deg, translation, generator=gen)
    result = rw.refine(target.features, mesh, feats, init, K, iterations=iterations, region=region,
                       target_mask=target.mask)
    rows = []
    for i in range(iterations + 1):
        rot = G.rotation_error_deg(result.history[i, :, :3, :3].cpu(), poses_gt[:, :3, :3].cpu())
        trans = G.translation_error(result.history[i].cpu(), poses_gt.cpu())
        rows.append((i, float(rot.median()), float(rot.max()), float(trans.median()) * 1e3, float(trans.max()) * 1e3))
    masks_init = rw.render(mesh, feats, init, K, size).mask.cpu().numpy()
    masks_final = rw.render(mesh, feats, result.poses, K, size).mask.cpu().numpy()
    return {"rows": rows, "image": overlay(target.features.cpu().numpy(), masks_init, masks_final),
            "result": result}


def run_learned(model_spec: str = "", obj: str = "", count: int = 6, preset: str = "lm", device: str = "cpu",
                seed: int = 4242, models_dir: str | None = None, out: str = "out/repose_demo_learned.png") -> dict:
    """Refine ``count`` synthetic crops of ``obj`` with a pretrained model (name or checkpoint path; default:
    the shipped one meant for ``device``, see :func:`repose_warp.pretrained.default`) and write an overlay;
    returns per-sample ADD(-S) before and after (metres)."""
    from . import pretrained
    from .data.linemod import LINEMOD_SYMMETRIC
    from .data.synthetic import SyntheticGenerator
    from .training import add_errors, save_overlays

    if not model_spec:
        if not pretrained.available():
            raise ValueError("--learned: this installation ships no pretrained model (see repose_warp.pretrained)")
        model_spec = pretrained.default(device)
    model = pretrained.load(model_spec, device, models_dir)
    obj = obj or sorted(model.meshes)[0]
    if obj not in model.meshes:
        raise ValueError(f"--object {obj}: the model refines {sorted(model.meshes)}")
    gen = SyntheticGenerator({obj: model.meshes[obj]}, preset, (), LINEMOD_SYMMETRIC, model.input_crop, seed, device,
                             model.input_image_scale)
    batch = gen.batch(0, count)
    with torch.no_grad():
        result = model(batch.images, batch.names, batch.poses_init, batch.K)
    before = add_errors(model.meshes, batch.names, batch.poses_init, batch.poses_gt, batch.symmetric).cpu()
    after = add_errors(model.meshes, batch.names, result.poses, batch.poses_gt, batch.symmetric).cpu()
    save_overlays(model, gen, out, count, model.iterations)
    return {"object": obj, "before": before, "after": after, "diameter": float(model.meshes[obj].diameter),
            "out": out}


def main(argv=None) -> int:
    from .cli import HelpFormatter

    ap = argparse.ArgumentParser(
        prog="repose-warp demo",
        description="Refine perturbed poses of a mesh against features rendered at the true pose (geometric "
                    "RePOSE, no learning) and write a before/after overlay. Default: warp-lang's bunny.",
        formatter_class=HelpFormatter)
    ap.add_argument("--mesh", help="mesh file (PLY/OBJ/...); default: the bunny shipped with warp-lang")
    ap.add_argument("--scale", type=float, default=1.0, help="mesh units to metres (0.001 for LineMOD)")
    ap.add_argument("--batch", type=int, default=5, help="objects refined together")
    ap.add_argument("--iterations", type=int, default=10, help="LM iterations")
    ap.add_argument("--rotation", type=float, default=8.0, help="max initial rotation error, degrees")
    ap.add_argument("--translation", type=float, default=0.015, help="max initial translation error, metres")
    ap.add_argument("--region", default="auto", choices=list(REGIONS),
                    help="pixels of the LM normal equations: " + region_help())
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="cpu or cuda[:N]")
    ap.add_argument("--seed", type=int, default=0, help="seed of the initial pose errors")
    ap.add_argument("--out", default="",
                    help="overlay PNG (red: initial, green: refined); a rerun replaces it (default: "
                         "out/repose_demo.png, with --learned out/repose_demo_learned.png)")
    learned = ap.add_argument_group("learned refinement (--learned)")
    learned.add_argument("--learned", action="store_true",
                         help="refine synthetic shaded crops of a LineMOD object with a pretrained model, from the "
                              "image alone (needs the LineMOD meshes: --data or $REPOSE_WARP_DATA)")
    learned.add_argument("--model", default="", help="shipped model name or training checkpoint (default: the "
                                                      "shipped model meant for --device)")
    learned.add_argument("--object", default="", help="object to refine (default: the model's first)")
    learned.add_argument("--preset", default="lm", choices=["lm", "lmo"], help="initial-pose error preset")
    learned.add_argument("--data", default="", help="LineMOD models folder (default: the data folder)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    import repose_warp as rw

    from .cli import check_device_arg

    check_device_arg(ap, args.device)
    if args.learned:
        out_path = args.out or "out/repose_demo_learned.png"
        res = run_learned(args.model, args.object, max(args.batch, 1), args.preset, args.device, args.seed + 4242,
                          args.data or None, out_path)
        d = res["diameter"]
        logger.info("%s: ADD(-S) before -> after (mm; < 0.1 d = %.1f mm is correct)", res["object"], 100 * d)
        for b, a in zip(res["before"].tolist(), res["after"].tolist()):
            logger.info("  %7.2f -> %7.2f %s", 1e3 * b, 1e3 * a, "better" if a < b else "worse")
        logger.info("  mean %.2f -> %.2f mm over %d samples (a few samples decide little: BENCHMARKS.md has the "
                    "held-out evaluation)", 1e3 * float(res["before"].mean()), 1e3 * float(res["after"].mean()),
                    len(res["before"]))
        logger.info("wrote %s (blue: truth, red: initial, green: refined)", out_path)
        return 0
    args.out = args.out or "out/repose_demo.png"
    mesh = rw.load_mesh(args.mesh, scale=args.scale) if args.mesh else None
    out = run(mesh, args.batch, args.iterations, args.rotation, args.translation, device=args.device,
              seed=args.seed, region=args.region)
    logger.info("iteration | rotation error median / max (deg) | translation error median / max (mm)")
    for i, rmed, rmax, tmed, tmax in out["rows"]:
        logger.info("%9d | %8.3f / %7.3f | %8.3f / %7.3f", i, rmed, rmax, tmed, tmax)
    from .images import write_png

    replaced = os.path.exists(args.out)
    write_png(args.out, out["image"], overwrite=True)  # the demo's own output: a rerun replaces it
    logger.info("wrote %s%s (red: initial silhouette, green: refined)", args.out, " (replaced)" if replaced else "")
    return 0


if __name__ == "__main__":
    sys.exit(main())
