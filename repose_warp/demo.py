"""Geometric refinement demo: refine perturbed poses of a mesh against features rendered at the true pose.

The texture is the mesh's normalised object coordinates (no learning): this exercises rendering, Jacobians
and the batched LM solver end to end. Default mesh: the Stanford bunny that ships with warp-lang.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

import numpy as np
import torch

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
    """Panels of the target features with the initial (red) and refined (green) silhouettes."""
    from .imageio import contour_panels

    images = (np.clip(target, 0, 1) * 200 + 30 * (target.sum(-1, keepdims=True) == 0)).astype(np.uint8)
    return contour_panels(images, ((masks_init, (255, 40, 40)), (masks_final, (40, 255, 40))))


def run(mesh=None, batch: int = 5, iterations: int = 10, rotation_deg: float = 8.0, translation: float = 0.015,
        size=(192, 256), device: str = "cpu", seed: int = 0, region: str = "interior"):
    """Run the demo; returns a dict with the per-iteration median errors and the images for the overlay."""
    import repose_warp as rw
    from repose_warp import geometry as G

    mesh = mesh or default_mesh()
    dev = torch.device(device)
    gen = torch.Generator().manual_seed(seed)
    poses = []
    for _ in range(batch):
        z = 0.5 + 0.5 * torch.rand(1, generator=gen).item()
        eye = torch.nn.functional.normalize(torch.randn(3, generator=gen, dtype=torch.float64), dim=0) * z
        poses.append(G.look_at_pose(eye.tolist(), up=(0.0, 1.0, 0.0)))
    poses_gt = torch.stack(poses).to(dev)
    K = G.intrinsics_from_fov(*size, 500.0).to(dev)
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
    ap.add_argument("--region", default="interior", choices=["interior", "mask", "mask_ring"],
                    help="pixels of the LM normal equations (see repose_warp.refine)")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="cpu or cuda[:N]")
    ap.add_argument("--seed", type=int, default=0, help="seed of the initial pose errors")
    ap.add_argument("--out", default="out/repose_demo.png", help="overlay PNG (red: initial, green: refined)")
    ap.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    import repose_warp as rw

    if os.path.exists(args.out) and not args.overwrite:
        ap.error(f"--out {args.out} exists; pass --overwrite or another path")
    mesh = rw.load_mesh(args.mesh, scale=args.scale) if args.mesh else None
    out = run(mesh, args.batch, args.iterations, args.rotation, args.translation, device=args.device,
              seed=args.seed, region=args.region)
    logger.info("iteration | rotation error median / max (deg) | translation error median / max (mm)")
    for i, rmed, rmax, tmed, tmax in out["rows"]:
        logger.info("%9d | %8.3f / %7.3f | %8.3f / %7.3f", i, rmed, rmax, tmed, tmax)
    from .imageio import write_png

    write_png(args.out, out["image"], overwrite=args.overwrite)
    logger.info("wrote %s (red: initial silhouette, green: refined)", args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
