"""Showcase: refine the object poses of a USD scene in one batch and write the refined poses back to USD.

    python examples/refine_scene.py                      # builds a scene of warp-lang bunnies at run time
    python examples/refine_scene.py --stage scene.usda   # your stage (its poses are taken as the truth)

The true stage provides meshes, camera and poses; a perturbed copy stands in for a coarse pose estimator
(``<out>/scene_initial.usda``). The "observed" feature image is the texture (normalised object coordinates)
rendered at the true poses; in a trained RePOSE it is the U-Net's output for the camera image. The initial
stage is read back, all objects are refined together, and ``<out>/scene_refined.usda`` is written next to
it (inputs are never modified). An overlay PNG shows the initial (red) and refined (green) silhouettes.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

import numpy as np
import torch

import repose_warp as rw
from repose_warp import geometry as G
from repose_warp import usd
from repose_warp.cli import HelpFormatter, run_command

logger = logging.getLogger("refine_scene")


def build_bunny_stage(path: str, count: int = 3, seed: int = 0) -> str:
    """A Z-up stage in metres: ``count`` 15 cm bunnies on the ground plane and a camera looking at them."""
    from pxr import Gf, Usd, UsdGeom

    from repose_warp.demo import default_mesh

    bunny = default_mesh()
    stage = Usd.Stage.CreateNew(path)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.Xform.Define(stage, "/World")
    rng = np.random.default_rng(seed)
    for k in range(count):
        m = UsdGeom.Mesh.Define(stage, f"/World/bunny_{k}")
        m.CreatePointsAttr([Gf.Vec3f(*map(float, v)) for v in bunny.vertices])
        m.CreateFaceVertexCountsAttr([3] * bunny.num_faces)
        m.CreateFaceVertexIndicesAttr(bunny.faces.ravel().tolist())
        m.AddTranslateOp().Set(Gf.Vec3d(0.22 * (k - (count - 1) / 2), float(rng.uniform(-0.05, 0.05)), 0.07))
        m.AddRotateXYZOp().Set(Gf.Vec3f(90.0, 0.0, float(rng.uniform(0, 360))))  # the bunny's up is +Y
    cam = UsdGeom.Camera.Define(stage, "/World/camera")
    cam.CreateFocalLengthAttr(30.0)
    cam.CreateHorizontalApertureAttr(36.0)
    cam.CreateVerticalApertureAttr(27.0)
    view = Gf.Matrix4d().SetLookAt(Gf.Vec3d(0.0, -0.75, 0.45), Gf.Vec3d(0, 0, 0.05), Gf.Vec3d(0, 0, 1))
    cam.AddTransformOp().Set(view.GetInverse())
    stage.GetRootLayer().Save()
    return path


class _Help(HelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Option defaults in --help, the module docstring kept as written."""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=_Help)
    ap.add_argument("--stage", help="USD stage with meshes and a camera (default: a bunny scene built now)")
    ap.add_argument("--camera", help="camera prim path (default: the first camera)")
    ap.add_argument("--objects", nargs="+", help="mesh prim paths (default: every mesh)")
    ap.add_argument("--width", type=int, default=640, help="image width in pixels")
    ap.add_argument("--height", type=int, help="image height in pixels (default: from the camera's apertures)")
    ap.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"),
                    help="pinhole intrinsics in pixels, for a stage without a camera (needs --height)")
    ap.add_argument("--rotation", type=float, default=6.0, help="max initial rotation error, degrees")
    ap.add_argument("--translation", type=float, default=0.01, help="max initial translation error, metres")
    ap.add_argument("--iterations", type=int, default=10, help="LM iterations")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="cpu or cuda[:N]")
    ap.add_argument("--out", default="out/scene", help="folder for the initial/refined stages and the overlay")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from repose_warp.cli import check_device_arg

    check_device_arg(ap, args.device)
    os.makedirs(args.out, exist_ok=True)
    paths = {k: os.path.join(args.out, f"scene_{k}.usda") for k in ("true", "initial", "refined")}
    for k in ("initial", "refined") + (() if args.stage else ("true",)):
        if os.path.exists(paths[k]):
            ap.error(f"{paths[k]} exists; choose another --out (nothing is overwritten)")
    true_path = args.stage or build_bunny_stage(paths["true"])

    K_user = None
    if args.intrinsics:
        fx, fy, cx, cy = args.intrinsics
        K_user = [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
    truth = usd.load_scene(true_path, camera=args.camera, objects=args.objects, width=args.width,
                           height=args.height, K=K_user)
    B, (H, W) = len(truth.objects), truth.image_size
    logger.info("%s: %d objects, camera %s, %dx%d px", true_path, B, truth.camera, W, H)
    gen = torch.Generator().manual_seed(0)
    initial = G.perturb_poses(truth.poses, args.rotation, args.translation, generator=gen)
    usd.write_refined_poses(truth, initial, paths["initial"])  # what a coarse estimator would hand over

    scene = usd.load_scene(paths["initial"], camera=truth.camera or None, objects=truth.objects, width=args.width,
                           height=args.height, K=K_user, camera_to_world=truth.camera_to_world)
    dev = torch.device(args.device)
    feats = [torch.from_numpy(m.normalized_coordinates()).to(dev) for m in scene.meshes]
    K = scene.K.float().to(dev)
    observed = rw.render(truth.meshes, feats, truth.poses.float().to(dev), K, (H, W))
    result = rw.refine(observed.features, scene.meshes, feats, scene.poses.float().to(dev), K,
                       iterations=args.iterations, target_mask=observed.mask)
    usd.write_refined_poses(scene, result.poses.double().cpu(), paths["refined"])

    for b, name in enumerate(scene.objects):
        r0 = G.rotation_error_deg(scene.poses[b, :3, :3], truth.poses[b, :3, :3])
        r1 = G.rotation_error_deg(result.poses[b, :3, :3].cpu(), truth.poses[b, :3, :3])
        t0 = G.translation_error(scene.poses[b], truth.poses[b]) * 1e3
        t1 = G.translation_error(result.poses[b].cpu(), truth.poses[b]) * 1e3
        logger.info("%-18s rotation %6.3f -> %6.3f deg   translation %6.2f -> %6.2f mm", name, r0, r1, t0, t1)
    from repose_warp.images import OVERLAY_COLORS, overlay_panels, write_png

    img = (observed.features.sum(0).clamp(0, 1).cpu().numpy() * 200 + 30).astype(np.uint8)
    outlines = [(label, rw.render(scene.meshes, feats, poses, K, (H, W)).mask.any(0, keepdim=True).cpu().numpy(),
                 OVERLAY_COLORS[label]) for label, poses in (("initial", scene.poses.float().to(dev)),
                                                             ("refined", result.poses))]
    write_png(os.path.join(args.out, "overlay.png"), overlay_panels(img[None], outlines))
    logger.info("wrote %s, %s and overlay.png in %s", paths["initial"], paths["refined"], args.out)
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main, sys.argv[1:], "refine_scene.py"))
