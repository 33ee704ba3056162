"""``repose-warp refine``: refine the pose estimates of a BOP scene or a USD stage with a learned RePOSE model.

USD stages (:func:`refine_usd_stage`): the camera's ``repose:image`` names the image it saw (time-sampled for a
sequence), ``repose:object`` on each mesh names the model's object; the refined poses go into a new layer over
the stage. The rest of this docstring is about BOP scenes (:func:`refine_bop_scene`).

Inputs: a BOP scene folder (``scene_camera.json``, ``rgb/``), a BOP results CSV of initial estimates
(``scene_id,im_id,obj_id,score,R,t,time``), the objects' meshes (a BOP ``models/`` folder) and a model (a shipped
name from :mod:`repose_warp.pretrained` or a ``repose-warp train`` checkpoint). Images are refined in groups of
``--batch-images``: the U-Net runs once per image and every object of the image is refined against a window of
its features (:meth:`repose_warp.models.RePOSE.refine_frames`).

Outputs, in a new or empty-of-them ``--out`` folder, each written atomically (an existing one is never
replaced, and the inputs are only read): ``refined.csv`` (BOP results of the refined poses, ``time`` = measured
seconds per image), ``refined.json`` (per object: initial and refined pose, step status, convergence, cost),
and with ``--overlays`` one PNG per image (initial contours red, refined green). Estimates of objects the model
does not know are passed through unrefined (status ``unknown-object``). ``--track`` treats the images as a
sequence (each object starts from its previous refined pose unless it was lost). Under ``torchrun
--nproc_per_node N`` the images are sharded over the processes (gloo on the CPU, NCCL with one GPU each) and
rank 0 gathers the results and writes the same outputs a single process writes.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time

import numpy as np
import torch

logger = logging.getLogger("repose_warp.refine")

__all__ = ["refine_bop_scene", "refine_usd_stage", "local_mask_iou", "main"]

STATUS_NAMES = {0: "ok", 1: "empty", 2: "singular", 3: "clipped"}


def _frame_tensor(path: str, device) -> torch.Tensor:
    """(3, H8, W8) float in [0, 1], padded at the bottom and right to multiples of 8 (K unchanged)."""
    from .images import read_image

    img = torch.from_numpy(np.ascontiguousarray(read_image(path))).permute(2, 0, 1).float() / 255
    H, W = img.shape[1:]
    pad = (0, (-W) % 8, 0, (-H) % 8)
    if any(pad):
        img = torch.nn.functional.pad(img[None], pad, mode="replicate")[0]
    return img.to(device)


def refine_bop_scene(scene_dir: str, estimates_csv: str, model, models_dir: str, out_dir: str, crop: int = 256,
                     batch_images: int = 4, iterations: int | None = None, overlays: bool = False,
                     progress: bool = True, track: bool = False, lost_iou: float = 0.5,
                     lost_cost: float | None = None) -> dict:
    """Refine every estimate of ``estimates_csv`` that belongs to the scene in ``scene_dir``; write the outputs
    into ``out_dir``; returns the summary written to ``refined.json``. ``model``: a :class:`RePOSE` (eval mode).

    ``track``: the images form a sequence (in image-id order): each object starts from its refined pose of the
    previous image (one instance per object id), unless that result was lost: the intersection over union of
    its rendered silhouette and the mask head's mask around it (:func:`local_mask_iou`) is below ``lost_iou``,
    its final LM cost (``cost_final``) is above ``lost_cost`` when that is given (the residual's say), or the
    pose is not finite), and then it starts again from the image's own estimate (``start`` in the JSON says
    which).

    Everything is checked before the first output is written: a scene without ``scene_camera.json``, an
    estimate whose image or camera entry is missing, a CSV with bad rotations, an object id absent from
    ``models_dir`` raise FileNotFoundError / ValueError, and nothing is left in ``out_dir``."""
    from . import bop
    from .data.linemod import linemod_objects
    from .files import atomic_write_bytes
    from .training.report import Progress

    scene = bop.read_scene(scene_dir)
    estimates = bop.read_results(estimates_csv)
    if scene.scene_id >= 0:
        other = sorted({e.scene_id for e in estimates if e.scene_id != scene.scene_id})
        estimates = [e for e in estimates if e.scene_id == scene.scene_id]
        if other:
            logger.info("ignoring estimates of scene(s) %s (the folder is scene %d)", other, scene.scene_id)
    if not estimates:
        raise ValueError(f"{estimates_csv}: no estimates for scene {scene.scene_id} ({scene_dir})")
    names = {obj_id: name for name, (obj_id, _) in linemod_objects(models_dir).items()}
    for e in estimates:
        if e.im_id not in scene.cameras:
            raise ValueError(f"{estimates_csv}: image {e.im_id} has no entry in {scene_dir}/scene_camera.json")
        if e.im_id not in scene.images:
            raise FileNotFoundError(f"{scene_dir}/rgb: no image {e.im_id:06d}.png or .jpg (estimate of object "
                                    f"{e.obj_id})")
        if e.obj_id not in names:
            raise ValueError(f"{estimates_csv}: object id {e.obj_id} is not in {models_dir} (obj_{e.obj_id:06d}.ply "
                             f"and models_info.yml)")
        if e.pose[2, 3] <= 0:
            raise ValueError(f"{estimates_csv}: image {e.im_id}, object {e.obj_id}: t_z = {e.pose[2, 3]:.4f} m is not "
                             "in front of the camera")
    outputs = [os.path.join(out_dir, f) for f in ("refined.csv", "refined.json")]
    if overlays:
        outputs += [os.path.join(out_dir, "overlays", f"{max(scene.scene_id, 0):06d}_{i:06d}.png")
                    for i in sorted({e.im_id for e in estimates})]
    taken = [p for p in outputs if os.path.exists(p)]
    if taken:
        raise FileExistsError(f"{taken[0]} exists; choose another --out folder (nothing was overwritten)")

    device = next(model.parameters()).device
    by_image = {}
    for k, e in enumerate(estimates):
        by_image.setdefault(e.im_id, []).append(k)
    image_ids = sorted(by_image)
    all_image_ids = image_ids
    ctx = _dist_context(device)
    if ctx.active:  # torchrun: each rank refines every world_size-th image; rank 0 gathers and writes
        if track:
            raise ValueError("--track: a sequence is refined in order, by one process (run it without torchrun)")
        image_ids = image_ids[ctx.rank :: ctx.world_size]
    refined = [None] * len(estimates)
    records = [None] * len(estimates)
    overlay_images = {}
    bar = Progress(len(image_ids)) if progress and ctx.is_main else None
    tracked = {}  # obj_id -> refined pose of the previous image (tracking)
    if track:
        batch_images = 1  # each image starts from the previous one's result
    for start in range(0, len(image_ids), batch_images):
        group = image_ids[start : start + batch_images]
        frames = [_frame_tensor(scene.images[i], device) for i in group]
        subgroups = {}  # images of one size go together
        for i, f in zip(group, frames):
            subgroups.setdefault(tuple(f.shape), []).append((i, f))
        for shape, members in subgroups.items():
            ids = [i for i, _ in members]
            rows = [k for i in ids for k in by_image[i] if names[estimates[k].obj_id] in model.meshes]
            for i in ids:
                for k in by_image[i]:
                    if names[estimates[k].obj_id] not in model.meshes:
                        refined[k] = estimates[k].pose
                        records[k] = {"status": "unknown-object", "converged": False}
            if not rows:
                continue
            frame_of = {i: n for n, i in enumerate(ids)}
            K = torch.tensor(np.stack([scene.cameras[i] for i in ids]), dtype=torch.float32, device=device)
            starts = []
            for k in rows:  # tracking: an object starts from its previous refined pose, where it has one
                previous = tracked.get(estimates[k].obj_id) if track else None
                starts.append(("previous", previous) if previous is not None else ("estimate", estimates[k].pose))
            poses = torch.tensor(np.stack([p for _, p in starts]), dtype=torch.float32, device=device)
            side = min(crop, shape[1] // 8 * 8, shape[2] // 8 * 8)
            stacked = torch.stack([f for _, f in members])
            row_frames = [frame_of[estimates[k].im_id] for k in rows]
            row_names = [names[estimates[k].obj_id] for k in rows]
            t0 = _now(device)
            out, run = _refine_rows(model, stacked, row_frames, row_names, poses, K, side, iterations)
            if track:  # lost objects start again from this frame's estimate
                _restart_lost(model, out, run, starts, stacked, row_frames, row_names, K, side, iterations,
                              (lost_iou, lost_cost),
                              [estimates[k].pose for k in rows], "estimate (lost)")
            per_image = (_now(device) - t0) / len(ids)
            for j, k in enumerate(rows):
                refined[k] = run["poses"][j]
                records[k] = {"status": STATUS_NAMES.get(int(run["status"][j]), str(run["status"][j])),
                              "converged": bool(run["converged"][j]), "cost_initial": float(run["cost_initial"][j]),
                              "cost_final": float(run["cost_final"][j]), "start": starts[j][0]}
                if track:
                    records[k]["mask_agreement"] = float(run["agreement"][j])
                    tracked[estimates[k].obj_id] = run["poses"][j]
            for i in ids:
                for k in by_image[i]:
                    estimates[k].time = per_image
            if overlays:
                _collect_overlays(overlay_images, [model.meshes[n] for n in row_names], members, row_frames,
                                  torch.tensor(np.stack([estimates[k].pose for k in rows])),
                                  torch.tensor(np.stack(run["poses"])), K)
            if bar:
                for _ in ids:
                    bar.update(objects=len(rows))
    if bar:
        bar.close()
    if ctx.active:
        mine = {k: (refined[k], records[k], estimates[k].time) for k in range(len(estimates)) if records[k] is not None}
        parts = [None] * ctx.world_size if ctx.is_main else None
        torch.distributed.gather_object((mine, overlay_images), parts, dst=0)
        if not ctx.is_main:
            return {}
        for part, images in parts:
            for k, (pose, record, seconds) in part.items():
                refined[k], records[k], estimates[k].time = pose, record, seconds
            overlay_images.update(images)
        image_ids = all_image_ids

    from dataclasses import replace

    results = [replace(e, pose=refined[k]) for k, e in enumerate(estimates)]
    entries = []
    for k, e in enumerate(estimates):
        entries.append({"scene_id": e.scene_id, "im_id": e.im_id, "obj_id": e.obj_id, "name": names[e.obj_id],
                        "score": e.score, **records[k], "time_per_image_s": e.time,
                        "pose_initial": e.pose.tolist(), "pose_refined": np.asarray(refined[k]).tolist()})
    summary = {"scene": scene_dir, "estimates": estimates_csv, "images": len(image_ids), "objects": len(estimates),
               "tracking": bool(track),
               "device": str(device), "iterations": iterations or model.iterations, "crop": crop,
               "mean_time_per_image_s": float(np.mean([e.time for e in estimates])), "results": entries}
    os.makedirs(out_dir, exist_ok=True)
    bop.write_results(outputs[0], results)
    atomic_write_bytes(outputs[1], (json.dumps(summary, indent=1) + "\n").encode())
    if overlays:
        from .images import write_png

        for i, img in overlay_images.items():
            write_png(os.path.join(out_dir, "overlays", f"{max(scene.scene_id, 0):06d}_{i:06d}.png"), img)
    return summary


def refine_usd_stage(stage_path: str, model, out_dir: str, camera: str | None = None, width: int = 640,
                     crop: int = 256, iterations: int | None = None, overlays: bool = False, track: bool = False,
                     lost_iou: float = 0.5, progress: bool = True, layer_name: str | None = None,
                     lost_cost: float | None = None) -> dict:
    """Refine the objects of a USD stage from the image(s) its camera saw; write a layer over the stage.

    The stage carries repose-warp's attributes (:data:`repose_warp.usd.IMAGE_ATTRIBUTE` on the camera: the
    image; :data:`repose_warp.usd.OBJECT_ATTRIBUTE` on each Mesh to refine: the model's object name); each such
    mesh must be the model's mesh (same vertex count) in the model's object frame. Where ``repose:image`` has
    time samples the stage is a sequence: every sampled time is refined (camera, intrinsics and initial poses
    read at that time) and the refined poses are written as time samples. ``track`` (a sequence only): each
    object starts from its refined pose of the previous time unless that result was lost (IoU of its rendered
    silhouette and the mask head's mask around it below ``lost_iou``, see :func:`local_mask_iou`; a final LM
    cost above ``lost_cost`` when given; or a non-finite pose); then from the stage's pose at the time
    (``start`` in the JSON says which).

    Writes ``<stage name>_refined.usda`` (or ``layer_name``, a ``.usda`` file name: a text layer that sublayers
    the input and overrides the refined objects' transforms; the input is not modified), ``refined.json`` (per
    object and time: status, convergence, cost, initial and refined pose) and with ``overlays`` ``overlay.png`` (a sequence: ``overlays/<frame>.png``) into
    ``out_dir``; nothing existing is replaced and nothing is written when an input is bad."""
    from . import usd
    from .files import atomic_write_bytes
    from .images import image_size
    from .training.report import Progress

    times = usd.sequence_times(stage_path, camera)
    if track and len(times) < 2:
        raise ValueError(f"{stage_path}: --track needs a sequence: the camera's {usd.IMAGE_ATTRIBUTE} has "
                         f"{len(times)} time samples (one image per time)")
    sequence = bool(times)
    frames = []  # (scene, image, names, prims) per time, all checked before anything is refined or written
    for t in times or [None]:
        scene = usd.load_scene(stage_path, camera=camera, width=width, time=t)
        image, names = usd.repose_attributes(stage_path, scene)
        index = {p: k for k, p in enumerate(scene.objects)}
        at = "" if t is None else f" at time {t:g}"
        for prim_path, name in names.items():
            if name not in model.meshes:
                raise ValueError(f"{stage_path}: {prim_path}.{usd.OBJECT_ATTRIBUTE} = {name!r}: the model refines "
                                 f"{sorted(model.meshes)}")
            got, want = scene.meshes[index[prim_path]].num_vertices, model.meshes[name].num_vertices
            if got != want:
                raise ValueError(f"{stage_path}: {prim_path} has {got} vertices, the model's {name} has {want}: the "
                                 "stage must hold the mesh the model was trained on")
            if float(scene.poses[index[prim_path], 2, 3]) <= 0:
                raise ValueError(f"{stage_path}: {prim_path} is behind the camera{at}")
        H, W = scene.image_size
        h, w = image_size(image)
        if (h, w) != (H, W):
            raise ValueError(f"{image} is {w}x{h} pixels, the camera's image{at} is {W}x{H} (--width and its "
                             "apertures)")
        frames.append((scene, image, names, sorted(names, key=index.get)))
    stem = os.path.splitext(os.path.basename(stage_path))[0]
    if layer_name is not None and (os.path.basename(layer_name) != layer_name or not layer_name.endswith(".usda")):
        raise ValueError(f"layer_name {layer_name!r}: expected a file name ending in .usda (the layer is text)")
    outputs = [os.path.join(out_dir, layer_name or f"{stem}_refined.usda"), os.path.join(out_dir, "refined.json")]
    if overlays:
        outputs.append(os.path.join(out_dir, "overlays" if sequence else "overlay.png"))
    taken = [p for p in outputs if os.path.exists(p)]
    if taken:
        raise FileExistsError(f"{taken[0]} exists; choose another --out folder (nothing was overwritten)")
    device = next(model.parameters()).device
    tracked = {}  # prim path -> refined pose of the previous time (tracking)
    samples, entries, frame_records, overlay_images = [], [], [], {}
    bar = Progress(len(frames)) if progress and sequence else None
    for n, (scene, image, names, prims) in enumerate(frames):
        frame = _frame_tensor(image, device)
        index = {p: k for k, p in enumerate(scene.objects)}
        rows = [index[p] for p in prims]
        row_names = [names[p] for p in prims]
        starts = [("previous", tracked[p]) if track and p in tracked else ("stage", scene.poses[index[p]].numpy())
                  for p in prims]
        poses = torch.tensor(np.stack([s for _, s in starts]), dtype=torch.float32, device=device)
        K = scene.K.float().to(device)[None]
        side = min(crop, frame.shape[1] // 8 * 8, frame.shape[2] // 8 * 8)
        t0 = _now(device)
        out, run = _refine_rows(model, frame[None], [0] * len(rows), row_names, poses, K, side, iterations)
        if track:  # lost objects start again from the stage's pose at this time
            _restart_lost(model, out, run, starts, frame[None], [0] * len(rows), row_names, K, side, iterations,
                          (lost_iou, lost_cost), [scene.poses[r].numpy() for r in rows], "stage (lost)")
        seconds = _now(device) - t0
        refined = {p: run["poses"][j] for j, p in enumerate(prims)}
        samples.append((scene, refined))
        for j, p in enumerate(prims):
            entry = {"prim": p, "name": names[p], "time": scene.time,
                     "status": STATUS_NAMES.get(int(run["status"][j]), str(run["status"][j])),
                     "converged": bool(run["converged"][j]), "cost_initial": float(run["cost_initial"][j]),
                     "cost_final": float(run["cost_final"][j]), "start": starts[j][0],
                     "pose_initial": scene.poses[index[p]].tolist(), "pose_refined": run["poses"][j].tolist()}
            if track:
                entry["mask_agreement"] = float(run["agreement"][j])
                tracked[p] = run["poses"][j]
            entries.append(entry)
        frame_records.append({"time": scene.time, "image": image, "seconds": seconds})
        if overlays:
            _collect_overlays(overlay_images, [model.meshes[r] for r in row_names], [(n, frame)], [0] * len(rows),
                              torch.tensor(np.stack([scene.poses[r].numpy() for r in rows])),
                              torch.tensor(np.stack(run["poses"])), K)
        if bar:
            bar.update(objects=len(rows))
    if bar:
        bar.close()
    os.makedirs(out_dir, exist_ok=True)
    usd.write_pose_samples(samples, outputs[0])
    summary = {"stage": stage_path, "layer": outputs[0], "device": str(device), "tracking": bool(track),
               "times": times, "frames": frame_records, "seconds": float(sum(f["seconds"] for f in frame_records)),
               "results": entries}
    if not sequence:
        summary["image"] = frame_records[0]["image"]
    atomic_write_bytes(outputs[1], (json.dumps(summary, indent=1) + "\n").encode())
    if overlays:
        from .images import write_png

        for n, img in overlay_images.items():
            write_png(os.path.join(outputs[2], f"{n:06d}.png") if sequence else outputs[2], img)
    return summary


def _dist_context(device):
    """The torchrun process group if this process is one of several (joined on first use), else a
    single-process context."""
    from .training.distributed import setup

    return setup(str(device))


def _now(device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter()


def _refine_rows(model, frames, row_frames, row_names, poses, K, side, iterations):
    """One frame-level call; returns (output, per-row lists: poses (4,4) float64, status, converged, costs)."""
    with torch.no_grad():
        out = model.refine_frames(frames, row_frames, row_names, poses, K, crop=side, iterations=iterations)
    res, n = out.refine, len(row_names)
    run = {"poses": list(out.poses.detach().double().cpu().numpy()),
           "status": res.status[-1].cpu().tolist() if res is not None else [0] * n,
           "converged": res.converged.cpu().tolist() if res is not None else [False] * n,
           "cost_initial": res.costs[0].cpu().tolist() if res is not None else [0.0] * n,
           "cost_final": res.costs[-1].cpu().tolist() if res is not None else [0.0] * n}
    return out, run


def _restart_lost(model, out, run, starts, frames, row_frames, row_names, K, side, iterations, lost_rule, fallbacks,
                  label):
    """Tracking: the objects that started from their previous pose (``starts[j][0] == "previous"``) and were
    lost (``lost_rule = (lost_iou, lost_cost)``: mask agreement below ``lost_iou``, a final cost above
    ``lost_cost`` unless it is None, or a non-finite pose) are refined again from ``fallbacks[j]``; their
    entries of ``run`` and ``starts`` (now ``(label, fallback)``) are replaced in place, and
    ``run["agreement"]`` gets every object's agreement of the first attempt."""
    lost_iou, lost_cost = lost_rule
    agreement = _mask_agreement(model, out, row_names, side)
    lost = [j for j, (kind, _) in enumerate(starts) if kind == "previous"
            and not (agreement[j] >= lost_iou and np.isfinite(run["poses"][j]).all()
                     and (lost_cost is None or run["cost_final"][j] <= lost_cost))]
    if lost:
        poses = torch.tensor(np.stack([fallbacks[j] for j in lost]), dtype=torch.float32, device=out.poses.device)
        _, again = _refine_rows(model, frames, [row_frames[j] for j in lost], [row_names[j] for j in lost], poses, K,
                                side, iterations)
        for m, j in enumerate(lost):
            for key in again:
                run[key][j] = again[key][m]
            starts[j] = (label, fallbacks[j])
    run["agreement"] = agreement


AGREEMENT_MARGIN = 0.25  # the box of local_mask_iou: the silhouette's bounding box grown by this on each side


def local_mask_iou(rendered: torch.Tensor, predicted: torch.Tensor, margin: float = AGREEMENT_MARGIN) -> torch.Tensor:
    """(B,) IoU of ``rendered`` and ``predicted`` ((B,H,W) bool masks), counted only inside the bounding box of
    the rendered mask grown by ``margin`` times its height and width on each side (clipped to the image).
    The mask head's false positives elsewhere in the window (other objects, clutter) then do not count, while
    a silhouette that has slid off the object still does. An empty rendered mask gives 0."""
    B, H, W = rendered.shape
    rows, cols = rendered.any(2), rendered.any(1)  # (B,H), (B,W)
    ys = torch.arange(H, device=rendered.device)
    xs = torch.arange(W, device=rendered.device)
    y0, y1 = torch.where(rows, ys, H).amin(1), torch.where(rows, ys, -1).amax(1) + 1
    x0, x1 = torch.where(cols, xs, W).amin(1), torch.where(cols, xs, -1).amax(1) + 1
    dy, dx = ((y1 - y0) * margin).long(), ((x1 - x0) * margin).long()
    inside_y = (ys[None] >= (y0 - dy)[:, None]) & (ys[None] < (y1 + dy)[:, None])
    inside_x = (xs[None] >= (x0 - dx)[:, None]) & (xs[None] < (x1 + dx)[:, None])
    box = inside_y[:, :, None] & inside_x[:, None, :]
    inter = (rendered & predicted & box).sum((1, 2)).float()
    union = ((rendered | predicted) & box).sum((1, 2)).float()
    return torch.where(rows.any(1), inter / union.clamp(min=1), torch.zeros_like(inter))


def _mask_agreement(model, out, row_names, side) -> list:
    """Per object: :func:`local_mask_iou` of the silhouette rendered at its refined pose and the mask head's mask,
    in its window."""
    from .render import render

    meshes = [model.meshes[n] for n in row_names]
    ones = [torch.ones(m.num_vertices, 1, device=out.poses.device) for m in meshes]
    with torch.no_grad():
        rendered = render(meshes, ones, out.poses.detach().float(), out.crop_K.float(), (side, side)).mask
    return local_mask_iou(rendered, out.mask_logits > 0).cpu().tolist()


def _collect_overlays(store, meshes, members, row_frames, poses_init, poses_refined, K):
    """Overlay of each frame of ``members`` [(image id, (3,H,W) frame)]: the contours of its objects (``meshes``,
    ``row_frames``: index into members per object) at the initial (red) and refined (green) poses."""
    from .images import OVERLAY_COLORS, overlay_panels
    from .render import render

    H, W = members[0][1].shape[1:]
    Kb = K[row_frames]
    ones = [torch.ones(m.num_vertices, 1, device=K.device) for m in meshes]
    masks = {label: render(meshes, ones, p.detach().float().to(K.device), Kb, (H, W)).mask.cpu().numpy()
             for label, p in (("initial", poses_init), ("refined", poses_refined))}
    for n, (i, frame) in enumerate(members):
        sel = [j for j, f in enumerate(row_frames) if f == n]
        image = (frame.permute(1, 2, 0).clamp(0, 1).cpu().numpy() * 255).astype(np.uint8)[None]
        outlines = [(label, masks[label][sel].any(0)[None], OVERLAY_COLORS[label]) for label in ("initial", "refined")]
        store[i] = overlay_panels(image, outlines)


def main(argv=None) -> int:
    from .cli import HelpFormatter, check_device_arg
    from .data.linemod import default_models_dir

    ap = argparse.ArgumentParser(
        prog="repose-warp refine", formatter_class=HelpFormatter,
        description="Refine the initial pose estimates of a BOP scene (a BOP results CSV) or of a USD stage (one "
                    "view, or a sequence of time-sampled views) with a learned RePOSE model. BOP: writes "
                    "refined.csv (BOP results, measured time per image), refined.json (per-object status and "
                    "cost) and, with --overlays, one PNG per image into --out. USD: writes <stage>_refined.usda "
                    "(a layer over the stage; time samples for a sequence), refined.json and overlays. Inputs "
                    "are never modified and no existing output is replaced.",
        epilog="example: repose-warp refine --bop data/lm/test/000001 --estimates pvnet_lm-test.csv "
               "--model runs/ape/last.pt --out refined/ --overlays")
    source = ap.add_mutually_exclusive_group(required=True)
    source.add_argument("--bop", help="BOP scene folder (scene_camera.json, rgb/); needs --estimates")
    source.add_argument("--usd", help="USD stage: camera with repose:image (the image it saw; time-sampled for a "
                                      "sequence, one image per time), meshes with repose:object (the model's "
                                      "object name) at their initial poses; writes <stage>_refined.usda, a layer "
                                      "over the stage (time samples for a sequence)")
    ap.add_argument("--estimates", help="with --bop: BOP results CSV of the initial estimates "
                                        "(scene_id,im_id,obj_id,score,R,t,time; t in mm)")
    ap.add_argument("--camera", help="with --usd: camera prim path (default: the first camera)")
    ap.add_argument("--width", type=int, default=640, help="with --usd: image width in pixels (height from the "
                                                           "camera's apertures)")
    ap.add_argument("--model", required=True, help="shipped model name (python -m repose_warp.pretrained list) or a "
                                                   "repose-warp train checkpoint")
    ap.add_argument("--models", default="", help="BOP models folder with the objects' meshes (obj_NNNNNN.ply, mm, "
                                                 "and models_info.yml); default: the LineMOD models of the data folder")
    ap.add_argument("--out", required=True, help="output folder (created; existing outputs are never replaced)")
    ap.add_argument("--crop", type=int, default=None, help="side of the window of features each object is refined in "
                                                       "(default: the crop the model was trained on)")
    ap.add_argument("--batch-images", type=int, default=4, help="images per U-Net call")
    ap.add_argument("--iterations", type=int, default=None, help="LM iterations (default: the model's)")
    ap.add_argument("--track", action="store_true",
                    help="the images are a sequence (--bop: in image-id order; --usd: the time samples of the "
                         "camera's repose:image): each object starts from its refined pose of the previous image "
                         "unless that was lost (see --lost-iou), then from the image's own estimate (--usd: the "
                         "stage's pose at that time); refined poses go into the layer as time samples")
    ap.add_argument("--lost-iou", type=float, default=0.5,
                    help="with --track: an object is lost when the IoU of its refined silhouette and the predicted "
                         "mask falls below this; the IoU counts the pixels in the silhouette's bounding box grown "
                         "by a quarter on each side, so that false positives elsewhere do not count")
    ap.add_argument("--lost-cost", type=float, default=None,
                    help="with --track: an object is also lost when its final LM cost (cost_final in refined.json) "
                         "is above this (default: the mask rule alone)")
    ap.add_argument("--overlays", action="store_true", help="write one PNG per image: initial (red) and refined "
                                                            "(green) contours")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="cpu or cuda[:N]")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    check_device_arg(ap, args.device)
    if args.crop is not None and (args.crop < 32 or args.crop % 8):
        ap.error(f"--crop {args.crop}: must be a multiple of 8 and at least 32")
    if args.batch_images < 1:
        ap.error("--batch-images: must be at least 1")
    if args.iterations is not None and args.iterations < 0:
        ap.error("--iterations: must be >= 0")
    if args.bop and not args.estimates:
        ap.error("--bop needs --estimates (the initial estimates as a BOP results CSV)")
    models_dir = args.models or default_models_dir()
    from . import pretrained
    from .training.distributed import setup, teardown

    ctx = setup(args.device)  # under torchrun: this rank's device (cuda:LOCAL_RANK) and the process group
    model = pretrained.load(args.model, ctx.device, models_dir)
    if args.crop is None:
        args.crop = model.input_crop
    if args.usd:
        summary = refine_usd_stage(args.usd, model, args.out, args.camera, args.width, args.crop, args.iterations,
                                   args.overlays, track=args.track, lost_iou=args.lost_iou, lost_cost=args.lost_cost)
        logger.info("refined %d objects at %d time%s of %s in %.1f ms on %s; wrote %s", len(summary["results"]),
                    len(summary["frames"]), "s" if len(summary["frames"]) > 1 else "", args.usd,
                    1e3 * summary["seconds"], summary["device"], summary["layer"])
        return 0
    summary = refine_bop_scene(args.bop, args.estimates, model, models_dir, args.out, args.crop, args.batch_images,
                               args.iterations, args.overlays, track=args.track, lost_iou=args.lost_iou,
                               lost_cost=args.lost_cost)
    teardown(ctx)
    if ctx.is_main:
        logger.info("refined %d estimates in %d images (%.1f ms per image on %s, %d process%s); wrote %s",
                    summary["objects"], summary["images"], 1e3 * summary["mean_time_per_image_s"], summary["device"],
                    ctx.world_size, "es" if ctx.world_size > 1 else "", args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
