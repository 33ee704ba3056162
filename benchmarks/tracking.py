"""Tracking on a rendered sequence: how far does ``repose-warp refine --track`` drift over N frames?

    python benchmarks/tracking.py --model RUN/last.pt --object cat --frames 100 --out /tmp/tracking

Renders a sequence of one LineMOD object moving smoothly in front of the LineMOD camera (1.4 deg and 3.4 mm
of motion per frame on average, at most 1.5 deg and 4.6 mm; shaded with a fixed light over a real frame or a
grey background), writes it as a BOP scene with per-frame initial estimates drawn from an error preset (a
detector run on every frame), and refines it three ways through
:func:`repose_warp.scene_refine.refine_bop_scene`: every frame from its own estimate, tracked (each frame from the previous refined pose unless the mask head says it was lost), and tracked with
no restarts (``no restarts``: every frame from the previous result, the drift of tracking alone). Reports per
setting ADD(-S)@0.1d over the frames, the mean ADD(-S), the ADD(-S) of the last frame (the drift), the number
of restarts of the tracker and the time per frame; writes ``tracking.json`` and ``tracking.png`` (ADD(-S) / d
against the frame) into ``--out`` (a new folder).

The camera is the LineMOD camera scaled by ``--image-scale`` (default: the model's training scale), so a
model trained on small CPU crops sees objects at the size it learned.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys

import numpy as np
import torch

logger = logging.getLogger("tracking")


def trajectory(frames: int, distance: float = 0.8) -> torch.Tensor:
    """(frames, 4, 4) float64 object-to-camera poses: a slow turn about the object's vertical axis and a swing
    of the view elevation, with the object drifting across the image and in depth."""
    from repose_warp import geometry as G

    poses = []
    for n in range(frames):
        s = n / max(frames - 1, 1)
        az = math.radians(30 + 120 * s)
        el = math.radians(35 + 15 * math.sin(2 * math.pi * s))
        z = distance + 0.08 * math.sin(math.pi * s)
        eye = [z * math.cos(el) * math.cos(az), z * math.cos(el) * math.sin(az), z * math.sin(el)]
        T = G.look_at_pose(eye, up=(0.0, 0.0, 1.0), dtype=torch.float64)
        T[0, 3] += 0.06 * math.sin(2 * math.pi * s)
        T[1, 3] += 0.03 * math.cos(2 * math.pi * s)
        poses.append(T)
    return torch.stack(poses)


def render_frames(mesh, poses, K, size, background) -> list:
    """(H, W, 3) uint8 images of ``mesh`` at ``poses``: vertex colours, ambient + Lambertian shading (one light
    above the camera), over ``background`` ((H, W, 3) float in [0, 1])."""
    from repose_warp.data.synthetic import vertex_normals
    from repose_warp.render import render

    colors = mesh.colors if mesh.colors is not None else np.full((mesh.num_vertices, 3), 0.6, np.float32)
    attrs = torch.from_numpy(np.concatenate([colors, vertex_normals(mesh)], 1))
    light = torch.nn.functional.normalize(torch.tensor([0.3, -0.6, -1.0]), dim=0)
    images = []
    for T in poses:
        r = render([mesh], [attrs], T[None].float(), K[None].float(), size)
        albedo, normal = r.features[0, ..., :3], torch.nn.functional.normalize(r.features[0, ..., 3:], dim=-1)
        n_cam = normal @ T[:3, :3].float().T
        lambert = (-(n_cam * light).sum(-1, keepdim=True)).clamp(min=0)
        img = torch.where(r.mask[0, ..., None], (albedo * (0.45 + 0.6 * lambert)).clamp(0, 1), background)
        images.append((img.numpy() * 255).round().astype(np.uint8))
    return images


def main(argv=None) -> int:
    from repose_warp import bop, metrics, pretrained, scene_refine
    from repose_warp.cli import HelpFormatter
    from repose_warp.data.linemod import LINEMOD_K, LINEMOD_SYMMETRIC, default_models_dir, linemod_objects
    from repose_warp.data.synthetic import perturb_with_preset
    from repose_warp.images import read_image, write_png
    from repose_warp.plots import plot_lines

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    ap.add_argument("--model", required=True, help="a repose-warp train checkpoint or a shipped model name")
    ap.add_argument("--object", default="cat", help="LineMOD object the model knows")
    ap.add_argument("--frames", type=int, default=100, help="length of the sequence")
    ap.add_argument("--preset", default="lm", help="error preset of the per-frame initial estimates")
    ap.add_argument("--image-scale", type=float, default=None,
                    help="LineMOD camera scale (default: the model's training image scale)")
    ap.add_argument("--crop", type=int, default=None, help="refinement window (default: the model's training crop)")
    ap.add_argument("--background", default="", help="image file for the background (resized); default grey")
    ap.add_argument("--lost-iou", type=float, default=0.5, help="tracker: restart below this mask IoU")
    ap.add_argument("--models", default="", help="BOP LineMOD models folder (default: the data folder's)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the initial estimates")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--out", required=True, help="new output folder")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if os.path.exists(args.out):
        ap.error(f"--out {args.out} exists; choose a new folder (nothing is overwritten)")
    models_dir = args.models or default_models_dir()
    device = torch.device(args.device)
    model = pretrained.load(args.model, device, models_dir)
    scale = args.image_scale or model.input_image_scale  # the training camera of a checkpoint or shipped model
    crop = args.crop or model.input_crop
    if args.object not in model.meshes:
        ap.error(f"--object {args.object}: the model knows {sorted(model.meshes)}")
    mesh = model.meshes[args.object]
    obj_id = linemod_objects(models_dir)[args.object][0]
    symmetric = args.object in LINEMOD_SYMMETRIC

    H, W = int(round(480 * scale / 8)) * 8, int(round(640 * scale / 8)) * 8
    K = LINEMOD_K.double().clone()
    K[:2] *= scale
    if args.background:
        from PIL import Image

        bg = np.asarray(Image.fromarray(read_image(args.background)).resize((W, H), Image.BILINEAR))
        background = torch.from_numpy(bg.astype(np.float32) / 255)
    else:
        background = torch.full((H, W, 3), 0.45)
    truth = trajectory(args.frames)
    logger.info("rendering %d frames of %s at %dx%d px", args.frames, args.object, W, H)
    images = render_frames(mesh, truth, K, (H, W), background)
    scene_dir = os.path.join(args.out, "scene", "000001")
    for n, img in enumerate(images):
        write_png(os.path.join(scene_dir, "rgb", f"{n:06d}.png"), img)
    cameras = {str(n): {"cam_K": K.flatten().tolist(), "depth_scale": 1.0} for n in range(args.frames)}
    from repose_warp.files import atomic_write_bytes

    atomic_write_bytes(os.path.join(scene_dir, "scene_camera.json"), json.dumps(cameras).encode())
    gen = torch.Generator().manual_seed(args.seed)
    initial = perturb_with_preset(truth, torch.tensor([mesh.diameter]), args.preset, gen)
    estimates = os.path.join(args.out, "scene", "estimates.csv")
    bop.write_results(estimates, [bop.Estimate(1, n, obj_id, 1.0, initial[n].numpy(), -1.0)
                                  for n in range(args.frames)])

    points = torch.from_numpy(np.asarray(mesh.vertices, np.float64))

    def errors(poses) -> np.ndarray:
        poses = torch.as_tensor(np.asarray(poses), dtype=torch.float64)
        sym = torch.full((len(poses),), symmetric)
        return (metrics.add_or_add_s(poses, truth, points, sym) / mesh.diameter).numpy()

    rows = {"initial": {"add_over_d": errors(initial).tolist(), "restarts": 0, "seconds_per_frame": 0.0}}
    settings = (("per frame", False, args.lost_iou), ("tracked", True, args.lost_iou),
                ("no restarts", True, 0.0))  # the last: never judged lost, the drift of pure tracking
    for label, track, lost_iou in settings:
        summary = scene_refine.refine_bop_scene(scene_dir, estimates, model, models_dir,
                                                os.path.join(args.out, label.replace(" ", "_")), crop=crop,
                                                batch_images=1, progress=True, track=track, lost_iou=lost_iou)
        results = sorted(summary["results"], key=lambda r: r["im_id"])
        rows[label] = {"add_over_d": errors([r["pose_refined"] for r in results]).tolist(),
                       "restarts": sum(r.get("start") == "estimate (lost)" for r in results),
                       "seconds_per_frame": summary["mean_time_per_image_s"]}
    for row in rows.values():
        e = np.asarray(row["add_over_d"])
        row.update(accuracy=float((e < 0.1).mean()), mean_add_mm=float(e.mean() * mesh.diameter * 1e3),
                   last_add_over_d=float(e[-1]), max_add_over_d=float(e.max()))
    logger.info("%-11s %8s %14s %16s %9s %10s", "setting", "<0.1d", "mean ADD mm", "last frame ADD/d", "restarts",
                "ms/frame")
    for label, row in rows.items():
        logger.info("%-11s %7.1f%% %14.2f %16.4f %9d %10.1f", label, 100 * row["accuracy"], row["mean_add_mm"],
                    row["last_add_over_d"], row["restarts"], 1e3 * row["seconds_per_frame"])
    meta = {"model": args.model, "object": args.object, "frames": args.frames, "preset": args.preset,
            "image_scale": scale, "crop": crop, "size": [H, W], "device": str(device), "lost_iou": args.lost_iou,
            "background": args.background, "seed": args.seed, "diameter_m": mesh.diameter}
    atomic_write_bytes(os.path.join(args.out, "tracking.json"),
                       (json.dumps({"meta": meta, "rows": rows}, indent=1) + "\n").encode())
    frames = np.arange(args.frames)
    plot_lines({label: (frames, row["add_over_d"]) for label, row in rows.items()},
               os.path.join(args.out, "tracking.png"), "frame", "ADD(-S) / diameter",
               f"{args.object}: {args.frames} rendered frames", hline=0.1, hline_label="0.1 d", log_y=True)
    logger.info("wrote tracking.json and tracking.png in %s", args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
