"""Showcase: refine the object poses of a USD scene in one batch and write the refined poses back to USD.

    python examples/refine_scene.py                      # a scene built at run time (see --mode)
    python examples/refine_scene.py --stage scene.usda   # your stage, exact features (its poses are the truth)

Two modes (``--mode auto``, the default, takes ``learned`` when the shipped model and the LineMOD meshes it was
trained on are found, else ``exact``):

- ``learned``: the shipped pretrained RePOSE model (:mod:`repose_warp.pretrained`) and its objects (ape, cat,
  duck, eggbox from the LineMOD meshes of the data folder, ``$REPOSE_WARP_DATA``) stand on a table in a Z-up
  stage, seen by a camera like the one the model was trained with. The image the camera sees is rendered
  (shaded vertex colours over a textured background; ``<out>/scene_image.png``) and written into the stage as
  ``repose:image``; each mesh names its object in ``repose:object``. Initial poses are drawn from the ``lm``
  error preset (``<out>/scene_initial.usda``), and ``repose_warp.scene_refine.refine_usd_stage`` (the code of
  ``repose-warp refine --usd``) refines all objects from that image: the U-Net once, then the LM loop on each
  object's window of features. No exact features are used.
- ``exact``: warp-lang's bunnies (or ``--stage``); the "observed" feature image is the texture (normalised
  object coordinates) rendered at the true poses, which is what a perfect U-Net would output.

Both write ``<out>/scene_true.usda`` (built scenes only), ``scene_initial.usda``, ``scene_refined.usda`` (a new
stage; inputs are never modified, existing outputs never replaced) and ``overlay.png`` (initial contours red,
refined green), and log ADD(-S) (and the rotation and translation errors) of each object before and after.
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


def build_table_stage(path: str, meshes: dict, focal_mm: float, seed: int = 0) -> str:
    """A Z-up stage in metres: ``meshes`` (``{object name: Mesh}``, model frames) standing on a table on a grid
    16 cm apart, each turned about the vertical, each tagged with ``repose:object``; and a camera 0.8 m away,
    40 deg above the table (36 x 27 mm apertures, ``focal_mm``), whose ``repose:image`` is ``scene_image.png``
    next to the stage. Models are seen from the upper hemisphere of their frames, as in training."""
    from pxr import Gf, Sdf, Usd, UsdGeom

    from repose_warp import usd

    stage = Usd.Stage.CreateNew(path)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.Xform.Define(stage, "/World")
    rng = np.random.default_rng(seed)
    names = sorted(meshes)
    cols = int(np.ceil(np.sqrt(len(names))))
    rows = int(np.ceil(len(names) / cols))
    for k, name in enumerate(names):
        mesh = meshes[name]
        m = UsdGeom.Mesh.Define(stage, f"/World/{name}")
        m.CreatePointsAttr([Gf.Vec3f(*map(float, v)) for v in mesh.vertices])
        m.CreateFaceVertexCountsAttr([3] * mesh.num_faces)
        m.CreateFaceVertexIndicesAttr(mesh.faces.ravel().tolist())
        r, c = divmod(k, cols)
        x, y = 0.16 * (c - (cols - 1) / 2), 0.16 * (r - (rows - 1) / 2)
        m.AddTranslateOp().Set(Gf.Vec3d(x, y, float(-mesh.vertices[:, 2].min())))  # resting on the table
        m.AddRotateZOp().Set(float(rng.uniform(0, 360)))
        m.GetPrim().CreateAttribute(usd.OBJECT_ATTRIBUTE, Sdf.ValueTypeNames.String).Set(name)
    cam = UsdGeom.Camera.Define(stage, "/World/camera")
    cam.CreateFocalLengthAttr(focal_mm)
    cam.CreateHorizontalApertureAttr(36.0)
    cam.CreateVerticalApertureAttr(27.0)
    view = Gf.Matrix4d().SetLookAt(Gf.Vec3d(0.0, -0.61, 0.55), Gf.Vec3d(0, 0, 0.04), Gf.Vec3d(0, 0, 1))
    cam.AddTransformOp().Set(view.GetInverse())
    cam.GetPrim().CreateAttribute(usd.IMAGE_ATTRIBUTE, Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath("scene_image.png"))
    stage.GetRootLayer().Save()
    return path


def render_camera_image(meshes: list, poses: torch.Tensor, K: torch.Tensor, size, seed: int = 0,
                        device="cpu") -> np.ndarray:
    """(H, W, 3) uint8: the objects' vertex colours shaded as in training (one directional light), the
    nearest surface in front where they overlap, over smooth colour noise; rendered on ``device``."""
    from repose_warp.data.synthetic import render_shaded, shading_attributes

    H, W = size
    B, dev = len(meshes), torch.device(device)
    light = torch.nn.functional.normalize(torch.tensor([[0.35, -0.45, -1.0]]), dim=1).expand(B, 3).to(dev)
    shaded, mask, depth = render_shaded(meshes, [shading_attributes(m).to(dev) for m in meshes],
                                        poses.float().to(dev), K.float().to(dev), (H, W), light,
                                        torch.full((B,), 0.5, device=dev), torch.full((B,), 0.7, device=dev))
    front = torch.where(mask, depth, torch.inf).argmin(0)  # (H, W) nearest object
    obj = torch.gather(shaded, 0, front[None, ..., None].expand(1, H, W, 3))[0].cpu()
    gen = torch.Generator().manual_seed(seed)
    noise = torch.nn.functional.interpolate(torch.rand(1, 3, 6, 8, generator=gen), size=(H, W), mode="bicubic",
                                            align_corners=False)[0].permute(1, 2, 0).clamp(0, 1)
    img = torch.where(mask.any(0)[..., None].cpu(), obj, 0.3 + 0.35 * noise)
    return (img.clamp(0, 1).numpy() * 255).round().astype(np.uint8)


def log_errors(names, meshes, truth, before, after, symmetric=()) -> dict:
    """Log ADD(-S) (mm and diameters), rotation and translation errors per object; returns the ADD(-S) lists
    in metres."""
    from repose_warp.training import add_errors

    by_name, sym = dict(zip(names, meshes)), torch.tensor([n in symmetric for n in names])
    adds = {k: add_errors(by_name, names, p.float().cpu(), truth.float().cpu(), sym).tolist()
            for k, p in (("before", before), ("after", after))}
    for b, name in enumerate(names):
        d = meshes[b].diameter
        r = [float(G.rotation_error_deg(p[b, :3, :3].double(), truth[b, :3, :3].double())) for p in (before, after)]
        t = [float(G.translation_error(p[b].double(), truth[b].double())) * 1e3 for p in (before, after)]
        a0, a1 = adds["before"][b], adds["after"][b]
        logger.info("%-8s %-5s %6.2f -> %6.2f mm (%.3f -> %.3f d)   rotation %5.2f -> %5.2f deg   translation "
                    "%6.2f -> %6.2f mm", name, "ADD-S" if name in symmetric else "ADD", 1e3 * a0, 1e3 * a1,
                    a0 / d, a1 / d, r[0], r[1], t[0], t[1])
    logger.info("mean ADD(-S) %.2f -> %.2f mm", 1e3 * np.mean(adds["before"]), 1e3 * np.mean(adds["after"]))
    return adds


def run_learned(args, model, paths: dict) -> dict:
    """The learned mode (module docstring); returns the ADD(-S) lists (metres) of :func:`log_errors`."""
    from repose_warp.data.linemod import LINEMOD_K, LINEMOD_SYMMETRIC
    from repose_warp.data.synthetic import perturb_with_preset
    from repose_warp.images import write_png
    from repose_warp.scene_refine import refine_usd_stage

    scale = model.input_image_scale
    width = args.width or int(round(640 * scale / 8)) * 8
    focal = float(LINEMOD_K[0, 0]) * scale * 36.0 / (640 * scale)  # the trained camera's focal length, in mm
    build_table_stage(paths["true"], model.meshes, focal, args.seed)
    truth = usd.load_scene(paths["true"], width=width)
    H, W = truth.image_size
    names = [p.rsplit("/", 1)[-1] for p in truth.objects]  # /World/<object name>
    meshes = [model.meshes[n] for n in names]
    logger.info("%s: %s on a table, camera %s, %dx%d px; model %s (%d px windows)", paths["true"], ", ".join(names),
                truth.camera, W, H, args.model or "shipped", model.input_crop)
    write_png(paths["image"], render_camera_image(meshes, truth.poses, truth.K, (H, W), args.seed, args.device))
    gen = torch.Generator().manual_seed(args.seed)
    initial = perturb_with_preset(truth.poses, [m.diameter for m in meshes], args.preset, gen)
    usd.write_refined_poses(truth, initial, paths["initial"])  # what a coarse estimator would hand over
    summary = refine_usd_stage(paths["initial"], model, args.out, width=width, crop=model.input_crop,
                               iterations=args.iterations, overlays=True, progress=False,
                               layer_name=os.path.basename(paths["refined"]))
    by_prim = {r["prim"]: r for r in summary["results"]}
    refined = torch.tensor(np.stack([by_prim[p]["pose_refined"] for p in truth.objects]), dtype=torch.float64)
    logger.info("refined %d objects from the image in %.0f ms on %s (U-Net once, %d LM iterations)", len(names),
                1e3 * summary["seconds"], summary["device"], args.iterations or model.iterations)
    return log_errors(names, meshes, truth.poses, initial, refined, LINEMOD_SYMMETRIC)


def run_exact(args, paths: dict, true_path: str) -> dict:
    """The exact-features mode (module docstring)."""
    K_user = None
    if args.intrinsics:
        fx, fy, cx, cy = args.intrinsics
        K_user = [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
    width = args.width or 640
    truth = usd.load_scene(true_path, camera=args.camera, objects=args.objects, width=width,
                           height=args.height, K=K_user)
    B, (H, W) = len(truth.objects), truth.image_size
    logger.info("%s: %d objects, camera %s, %dx%d px; exact features", true_path, B, truth.camera, W, H)
    gen = torch.Generator().manual_seed(args.seed)
    initial = G.perturb_poses(truth.poses, args.rotation, args.translation, generator=gen)
    usd.write_refined_poses(truth, initial, paths["initial"])  # what a coarse estimator would hand over

    scene = usd.load_scene(paths["initial"], camera=truth.camera or None, objects=truth.objects, width=width,
                           height=args.height, K=K_user, camera_to_world=truth.camera_to_world)
    dev = torch.device(args.device)
    feats = [torch.from_numpy(m.normalized_coordinates()).to(dev) for m in scene.meshes]
    K = scene.K.float().to(dev)
    observed = rw.render(truth.meshes, feats, truth.poses.float().to(dev), K, (H, W))
    result = rw.refine(observed.features, scene.meshes, feats, scene.poses.float().to(dev), K,
                       iterations=args.iterations or 10, target_mask=observed.mask)
    usd.write_refined_poses(scene, result.poses.double().cpu(), paths["refined"])
    from repose_warp.images import OVERLAY_COLORS, overlay_panels, write_png

    img = (observed.features.sum(0).clamp(0, 1).cpu().numpy() * 200 + 30).astype(np.uint8)
    outlines = [(label, rw.render(scene.meshes, feats, poses, K, (H, W)).mask.any(0, keepdim=True).cpu().numpy(),
                 OVERLAY_COLORS[label]) for label, poses in (("initial", scene.poses.float().to(dev)),
                                                             ("refined", result.poses))]
    write_png(paths["overlay"], overlay_panels(img[None], outlines))
    names = [p.rsplit("/", 1)[-1] for p in scene.objects]
    return log_errors(names, truth.meshes, truth.poses, scene.poses, result.poses.double().cpu())


def load_shipped_model(spec: str, device: str):
    """The learned mode's model, or ``(None, reason)`` when it cannot be had."""
    from repose_warp import pretrained

    if not spec and not pretrained.available():
        return None, "this installation ships no pretrained model"
    try:
        return pretrained.load(spec or pretrained.default(device), device), ""
    except (FileNotFoundError, ValueError) as exc:
        return None, str(exc).splitlines()[0]


class _Help(HelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Option defaults in --help, the module docstring kept as written."""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=_Help)
    ap.add_argument("--mode", choices=["auto", "learned", "exact"], default="auto",
                    help="learned: the shipped model refines from a rendered camera image; exact: features "
                         "rendered at the true poses; auto: learned when its model and meshes are found")
    ap.add_argument("--model", default="", help="learned: shipped model name or repose-warp train checkpoint "
                                                "(default: the shipped model meant for --device)")
    ap.add_argument("--preset", default="lm", choices=["lm", "lmo"], help="learned: initial-pose error preset")
    ap.add_argument("--stage", help="exact: USD stage with meshes and a camera (default: a bunny scene built now)")
    ap.add_argument("--camera", help="exact, --stage: camera prim path (default: the first camera)")
    ap.add_argument("--objects", nargs="+", help="exact, --stage: mesh prim paths (default: every mesh)")
    ap.add_argument("--width", type=int, help="image width in pixels (default: learned, the model's camera; "
                                              "exact, 640)")
    ap.add_argument("--height", type=int, help="exact: image height in pixels (default: from the camera's "
                                               "apertures)")
    ap.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"),
                    help="exact: pinhole intrinsics in pixels, for a stage without a camera (needs --height)")
    ap.add_argument("--rotation", type=float, default=6.0, help="exact: max initial rotation error, degrees")
    ap.add_argument("--translation", type=float, default=0.01, help="exact: max initial translation error, metres")
    ap.add_argument("--iterations", type=int, help="LM iterations (default: learned, the model's; exact, 10)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the scene layout and the initial errors")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="cpu or cuda[:N]")
    ap.add_argument("--out", default="out/scene", help="folder for the stages, the image and the overlay")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from repose_warp.cli import check_device_arg

    check_device_arg(ap, args.device)
    if args.iterations is not None and args.iterations < 0:
        ap.error("--iterations: must be >= 0")
    if args.stage and args.mode == "learned":
        ap.error("--stage with --mode learned: a stage of your own with an image is refined by "
                 "`repose-warp refine --usd STAGE --model NAME` (see its --help)")
    mode, model = args.mode, None
    if mode != "exact" and not args.stage:
        model, reason = load_shipped_model(args.model, args.device)
        if model is None and mode == "learned":
            ap.error(f"--mode learned: {reason}")
        if model is None:
            logger.info("learned mode unavailable (%s); refining exact features instead", reason)
        mode = "learned" if model is not None else "exact"
    paths = {k: os.path.join(args.out, f"scene_{k}.usda") for k in ("true", "initial", "refined")}
    paths.update(overlay=os.path.join(args.out, "overlay.png"), image=os.path.join(args.out, "scene_image.png"),
                 json=os.path.join(args.out, "refined.json"))
    mine = ["initial", "refined", "overlay"] + ([] if args.stage else ["true"]) + \
        (["image", "json"] if mode == "learned" else [])
    for k in mine:
        if os.path.exists(paths[k]):
            ap.error(f"{paths[k]} exists; choose another --out (nothing is overwritten)")
    os.makedirs(args.out, exist_ok=True)
    if mode == "learned":
        run_learned(args, model, paths)
    else:
        run_exact(args, paths, args.stage or build_bunny_stage(paths["true"], seed=args.seed))
    logger.info("wrote %s in %s", ", ".join(os.path.basename(paths[k]) for k in mine), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main, sys.argv[1:], "refine_scene.py"))
