"""Benchmark: render, one LM iteration and the whole refinement on LineMOD meshes.

Times on CUDA with CUDA events after warm-up (median of ``--repeats``), on CPU with the host clock; with and
without CUDA-graph capture. Prints a table and writes JSON. Run ``python -m repose_warp.bench --help``.
"""

from __future__ import annotations

import argparse
import io
import json
import logging
import os
import platform
import statistics
import sys
import time
from datetime import date

import torch

from .data.linemod import LINEMOD_K, default_models_dir

logger = logging.getLogger("repose_warp.bench")

# ape, can, cat, driller, duck: the five LineMOD objects cycled through the batch
DEFAULT_OBJECTS = (1, 5, 6, 8, 9)
WINDOW = 384  # refine()'s window on full frames: holds the driller at 0.5 m (about 290 px) with its initial error


def make_case(meshes, batch: int, size: tuple[int, int], seed: int = 0, device="cpu"):
    """B objects at 0.5-1.0 m with features rendered at the true pose and perturbed initial poses.

    A square ``size`` (e.g. 256x256): a crop of that side centred on each object's projection (K shifted, no
    zoom); otherwise full frames with the LineMOD intrinsics (640x480 for (480, 640)).
    """
    import repose_warp as rw
    from repose_warp import geometry as G

    gen = torch.Generator().manual_seed(seed)
    objs = [meshes[k % len(meshes)] for k in range(batch)]
    poses = G.sample_look_at_poses(batch, gen, lateral=0.2)  # off the optical axis by up to 10% of the distance
    K = LINEMOD_K.expand(batch, 3, 3).clone()
    if size[0] == size[1]:
        centre = G.project_points(torch.zeros(1, 3), poses, LINEMOD_K)[:, 0]
        K = G.crop_intrinsics(K, (centre - size[0] / 2).round())
    feats = [torch.from_numpy(m.normalized_coordinates()).to(device) for m in objs]
    target = rw.render(objs, feats, poses.to(device), K.to(device), size)
    init = G.perturb_poses(poses, 5.0, 0.01, generator=gen)
    return objs, feats, poses, K, target, init


def case_inputs(target, feats, init, K, device):
    """A :func:`make_case` case's refinement inputs on ``device``: (feature map, mask, textures, initial poses,
    K)."""
    return (target.features.to(device), target.mask.to(device), [f.to(device) for f in feats], init.to(device),
            K.to(device))


class Timer:
    def __init__(self, device: torch.device):
        self.device = device

    def __call__(self, fn, warmup: int, repeats: int) -> float:
        """Median milliseconds of ``fn()``."""
        for _ in range(warmup):
            fn()
        times = []
        if self.device.type == "cuda":
            torch.cuda.synchronize()
            for _ in range(repeats):
                start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                start.record()
                fn()
                end.record()
                end.synchronize()
                times.append(start.elapsed_time(end))
        else:
            for _ in range(repeats):
                t0 = time.perf_counter()
                fn()
                times.append((time.perf_counter() - t0) * 1e3)
        return statistics.median(times)


def bench_case(meshes, batch, size, iterations, device, warmup, repeats):
    import warp as wp

    import repose_warp as rw
    from repose_warp import geometry as G
    from repose_warp._warp import on_stream, warp_session, wp_view
    from repose_warp.render import RenderBuffers

    objs, feats, poses, K, target, init = make_case(meshes, batch, size, device=device)
    dev = device
    fmap, mask, feats_d, init_d, K_d = case_inputs(target, feats, init, K, dev)
    timer = Timer(dev)
    row = {"batch": batch, "height": size[0], "width": size[1], "iterations": iterations,
           "pixels_per_object": int(target.mask.sum()) // batch}
    mesh_batch = rw.MeshBatch(objs, dev)

    # render only: the kernel sequence on persistent buffers (no allocation, no validation)
    buf = RenderBuffers(mesh_batch, size[0], size[1], 3)
    poses_w = wp_view(init_d.contiguous(), wp.mat44)
    K_w = wp_view(K_d.contiguous(), wp.mat33)
    vf_w = wp_view(torch.cat(feats_d).contiguous())

    def render_launch():
        with warp_session(), on_stream(dev):
            buf.launch(poses_w, K_w, vf_w, rw.LMOptions.near, 0.0)

    row["render_ms"] = timer(render_launch, warmup, repeats)
    options = rw.LMOptions(iterations=iterations)  # the defaults of refine()
    for graph in ([False, True] if dev.type == "cuda" else [False]):
        tag = "graph" if graph else "nograph"
        for name, opts in (("loop", options), ("iteration", options.replace(iterations=1))):
            refiner = rw.Refiner(mesh_batch, size, 3, opts, use_graph=graph)
            refiner(fmap, feats_d, init_d, K_d, target_mask=mask)  # inputs in place (and the graph captured)
            row[f"{name}_{tag}_ms"] = timer(lambda r=refiner: r.run(use_mask=True), warmup, repeats)

        def refine_call():
            return rw.refine(fmap, objs, feats_d, init_d, K_d, options=options, target_mask=mask, use_graph=graph)

        row[f"refine_call_{tag}_ms"] = timer(refine_call, warmup, repeats)
        # a Refiner called on trusted inputs: validate=False, no host synchronisation
        call = rw.Refiner(mesh_batch, size, 3, options, use_graph=graph)
        row[f"refiner_novalidate_{tag}_ms"] = timer(
            lambda c=call: c(fmap, feats_d, init_d, K_d, target_mask=mask, validate=False), warmup, repeats)
        # the same with the value checks inside the loop (validate="device"): per-object flags, no host sync
        checked = rw.Refiner(mesh_batch, size, 3, options, use_graph=graph)
        row[f"refiner_device_validate_{tag}_ms"] = timer(
            lambda c=checked: c(fmap, feats_d, init_d, K_d, target_mask=mask, validate="device"), warmup, repeats)
    if size[0] != size[1]:  # full frames: refine() on a 384 x 384 window per object (refine's window=)
        row["refine_window_ms"] = timer(lambda: rw.refine(fmap, objs, feats_d, init_d, K_d, options=options,
                                                          target_mask=mask, window=WINDOW), warmup, repeats)
        res_w = rw.refine(fmap, objs, feats_d, init_d, K_d, options=options, target_mask=mask, window=WINDOW)
        row["rot_err_window_deg"] = float(G.rotation_error_deg(res_w.poses.cpu()[:, :3, :3], poses[:, :3, :3]).median())
    res = rw.refine(fmap, objs, feats_d, init_d, K_d, options=options, target_mask=mask)
    rot = G.rotation_error_deg(res.poses.cpu()[:, :3, :3], poses[:, :3, :3])
    rot0 = G.rotation_error_deg(init[:, :3, :3], poses[:, :3, :3])
    row["rot_err_init_deg"] = float(rot0.median())
    row["rot_err_final_deg"] = float(rot.median())
    return row


def _trace_events(prof) -> list:
    """The events of a finished ``torch.profiler`` run, from its Chrome trace (every CUDA kernel is there, those
    that Warp launches through the driver API included)."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "trace.json")
        prof.export_chrome_trace(path)
        with open(path) as f:
            return [e for e in json.load(f).get("traceEvents", []) if e.get("ph") == "X"]


def _summarise_trace(events: list, top: int) -> dict:
    """Kernels (GPU time), host API calls (launches, copies, synchronisations) and the torch operators with the
    most host time of a trace, each ``[(name, calls, total us), ...]`` sorted by total time."""
    def table(cats, key=lambda e: e["name"]):
        acc = {}
        for e in events:
            if e.get("cat") in cats:
                n, t = acc.get(key(e), (0, 0.0))
                acc[key(e)] = (n + 1, t + float(e.get("dur", 0.0)))
        return sorted(([k, n, round(t, 1)] for k, (n, t) in acc.items()), key=lambda r: -r[2])

    kernels = table(("kernel", "gpu_memset", "gpu_memcpy"),
                    key=lambda e: e["name"].split("_cuda_kernel_forward")[0].split("(")[0][:60])
    api = table(("cuda_runtime", "cuda_driver"))
    ops = table(("cpu_op",))
    return {"gpu": kernels[:top], "gpu_total_us": round(sum(r[2] for r in kernels), 1),
            "gpu_launches": sum(r[1] for r in kernels), "api": api[:top],
            "launch_calls": sum(r[1] for r in api if "Launch" in r[0]), "torch_ops": ops[:top],
            "torch_op_calls": sum(r[1] for r in ops)}


def profile_case(meshes, batch, size, iterations, device, top: int = 15) -> dict:
    """Where one call's time goes: the loop launched without a graph (each kernel's GPU time), one ``refine()``
    call and ``Refiner`` calls with ``validate=False`` and ``validate="device"`` (host API calls, torch operators,
    wall time)."""
    import repose_warp as rw

    objs, feats, poses, K, target, init = make_case(meshes, batch, size, device=device)
    fmap, mask, feats_d, init_d, K_d = case_inputs(target, feats, init, K, device)
    options = rw.LMOptions(iterations=iterations)
    mesh_batch = rw.MeshBatch(objs, device)
    cuda = device.type == "cuda"
    eager = rw.Refiner(mesh_batch, size, 3, options, use_graph=False)
    graph = rw.Refiner(mesh_batch, size, 3, options)
    calls = {
        "loop_eager": lambda: eager.run(use_mask=True),
        "refine_call": lambda: rw.refine(fmap, objs, feats_d, init_d, K_d, options=options, target_mask=mask),
        "refiner_novalidate": lambda: graph(fmap, feats_d, init_d, K_d, target_mask=mask, validate=False),
        "refiner_device_validate": lambda: graph(fmap, feats_d, init_d, K_d, target_mask=mask,
                                                 validate="device"),
    }
    eager(fmap, feats_d, init_d, K_d, target_mask=mask)
    out = {"batch": batch, "height": size[0], "width": size[1], "iterations": iterations}
    for name, fn in calls.items():
        for _ in range(5):  # warm-up: modules loaded, graphs captured, caches filled
            fn()
        out[name] = profile_window(fn, cuda, top)
    return out


def profile_window(fn, cuda: bool, top: int = 15) -> dict:
    """Run ``fn()`` once under ``torch.profiler`` between two synchronisations: its wall time (ms) and
    :func:`_summarise_trace` of what it ran (GPU kernels and copies, host API calls, torch operators)."""
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    if cuda:
        torch.cuda.synchronize()
    with profile(activities=activities) as prof:
        t0 = time.perf_counter()
        fn()
        if cuda:
            torch.cuda.synchronize()
        wall = (time.perf_counter() - t0) * 1e3
    return {"wall_ms": round(wall, 3), **_summarise_trace(_trace_events(prof), top)}


def print_profile(prof: dict) -> None:
    """Markdown tables of :func:`profile_case`'s result."""
    print(f"# profile: {prof['batch']} objects, {prof['height']}x{prof['width']}, {prof['iterations']} iterations")
    for name in ("loop_eager", "refine_call", "refiner_novalidate", "refiner_device_validate"):
        p = prof[name]
        print(f"\n## {name}: wall {p['wall_ms']:.3f} ms (profiled), GPU busy {p['gpu_total_us']:.1f} us in "
              f"{p['gpu_launches']} kernels/copies, {p['launch_calls']} launch calls, {p['torch_op_calls']} torch ops")
        for title, rows in (("GPU", p["gpu"]), ("host API", p["api"]), ("torch ops (host)", p["torch_ops"])):
            if rows:
                print(f"\n| {title} | calls | total us |\n|---|---|---|")
                for r in rows:
                    print(f"| {r[0]} | {r[1]} | {r[2]:.1f} |")


def sphere_mesh(faces: int, radius: float = 0.05):
    """A UV sphere of about ``faces`` triangles (radius in metres; for the mesh-size sweep)."""
    import numpy as np

    from .mesh import make_mesh

    rings = max(4, int(round((faces / 4) ** 0.5)))
    segments = max(8, int(round(faces / (2 * rings))))
    theta = np.linspace(0, np.pi, rings + 1)[1:-1]
    phi = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    ring = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    verts = np.concatenate([[[0, 0, 1]], ring, [[0, 0, -1]]]) * radius
    idx = (np.arange(rings - 1)[:, None] * segments + np.arange(segments)[None] + 1)
    nxt = np.roll(idx, -1, axis=1)
    tris = [np.stack([np.zeros(segments, int), nxt[0], idx[0]], 1)]
    for r in range(rings - 2):
        a, b, c, d = idx[r], nxt[r], idx[r + 1], nxt[r + 1]
        tris += [np.stack([a, b, d], 1), np.stack([a, d, c], 1)]
    last = len(verts) - 1
    tris.append(np.stack([np.full(segments, last), idx[-1], nxt[-1]], 1))
    return make_mesh(verts.astype(np.float32), np.concatenate(tris).astype(np.int32), name=f"sphere{faces}")


def _loop_and_call(meshes, batch, size, iterations, device, warmup, repeats, pixels_per_thread=None) -> dict:
    """The captured loop alone and a ``Refiner`` call with ``validate=False`` (graph on CUDA), median ms."""
    import repose_warp as rw

    objs, feats, poses, K, target, init = make_case(meshes, batch, size, device=device)
    fmap, mask, feats_d, init_d, K_d = case_inputs(target, feats, init, K, device)
    refiner = rw.Refiner(rw.MeshBatch(objs, device), size, 3, rw.LMOptions(iterations=iterations),
                         pixels_per_thread=pixels_per_thread)
    refiner(fmap, feats_d, init_d, K_d, target_mask=mask)
    timer = Timer(device)
    return {"loop_ms": timer(lambda: refiner.run(use_mask=True), warmup, repeats),
            "call_ms": timer(lambda: refiner(fmap, feats_d, init_d, K_d, target_mask=mask, validate=False),
                             warmup, repeats),
            "faces_per_object": int(sum(m.num_faces for m in objs) / batch)}


def bench_reduction(meshes, device, iterations, warmup, repeats, batches, sizes, pixels_per_thread) -> list:
    """The captured loop and a ``validate=False`` call for each number of pixels per thread of the
    normal-equation reduction (``Refiner(pixels_per_thread=)``): how its default was chosen."""
    rows = []
    for n in pixels_per_thread:
        for size in sizes:
            for batch in batches:
                logger.info("timing %d pixels per thread, batch %d at %dx%d ...", n, batch, size[1], size[0])
                row = _loop_and_call(meshes, batch, size, iterations, device, warmup, repeats, int(n))
                rows.append({"pixels_per_thread": int(n), "batch": batch, "height": size[0], "width": size[1],
                             **row})
    return rows


def bench_scaling(meshes, device, iterations, warmup, repeats, objects=(1, 2, 4, 8, 16, 32, 64),
                  sizes=(128, 256, 512, 1024), faces=(1000, 10000, 100000, 1000000)) -> list:
    """Rows of the three sweeps: objects per call (LineMOD meshes, 256x256), square image size (5 objects; the
    objects' crops grow with the image: the camera is the LineMOD one, so objects cover the same pixels) and
    faces per mesh (5 UV spheres, 256x256)."""
    rows = []
    for n in objects:
        logger.info("scaling: %d objects", n)
        rows.append({"sweep": "objects", "value": n, **_loop_and_call(meshes, n, (256, 256), iterations, device,
                                                                      warmup, repeats)})
    for side in sizes:
        logger.info("scaling: %dx%d", side, side)
        rows.append({"sweep": "image", "value": side, **_loop_and_call(meshes, 5, (side, side), iterations, device,
                                                                       warmup, repeats)})
    for f in faces:
        logger.info("scaling: %d faces", f)
        rows.append({"sweep": "faces", "value": f, **_loop_and_call([sphere_mesh(f)], 5, (256, 256), iterations,
                                                                    device, warmup, repeats)})
    return rows


def plot_scaling(rows: list, path: str, title: str) -> None:
    """One PNG, three panels: time against objects, image side and faces per mesh (log-log)."""
    from matplotlib.figure import Figure

    from .files import atomic_write_bytes

    fig = Figure(figsize=(12, 3.6), dpi=100)
    for k, (sweep, label) in enumerate((("objects", "objects per call (256x256)"),
                                        ("image", "image side, pixels (5 objects)"),
                                        ("faces", "faces per mesh (5 objects, 256x256)"))):
        ax = fig.add_subplot(1, 3, k + 1)
        sel = [r for r in rows if r["sweep"] == sweep]
        x = [r["value"] for r in sel]
        ax.plot(x, [r["loop_ms"] for r in sel], "o-", label="captured loop")
        ax.plot(x, [r["call_ms"] for r in sel], "s-", label="Refiner call, validate=False")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("ms (median)")
        ax.grid(True, which="both", alpha=0.3)
        if k == 0:
            ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    atomic_write_bytes(path, buf.getvalue(), overwrite=True)


def bench_pipeline(meshes, objects: int, size, iterations: int, crop: int, device, warmup, repeats, width=64,
                   frames: int = 1, depth_window: int | None = None, depth_views: int = 1):
    """The whole RePOSE inference on ``frames`` frames in one call: the U-Net once per (H, W) frame (untrained
    weights, bf16 + channels-last on CUDA), then ``objects`` objects per frame refined against windows of its
    features (:meth:`RePOSE.refine_frames`); eager and with the U-Net replayed as a CUDA graph
    (``RePOSE.unet_graph``, CUDA only; then also without host synchronisation: frame indices on the device and
    ``validate="device"``); also the U-Net alone and the old per-object call (the U-Net once per object on its
    own crop). ``depth_window``: also time the pipeline with an (untrained) depth head reading that window of each
    crop (0: the whole crop), eager and, on CUDA, with the U-Net graph: ``pipeline_head_ms``,
    ``pipeline_head_graph_ms``; the head's input rendering and network run in full whatever its weights, so
    the difference to ``pipeline_ms`` / ``pipeline_graph_ms`` is its cost; ``depth_views``: the head's views (1, or
    8: its network on the 8 flips and quarter turns of its inputs, as ``RePOSE.depth_head_views``)."""
    from . import geometry as G
    from .models import RePOSE

    named = {f"obj{k}": m for k, m in enumerate(meshes)}
    model = RePOSE(named, channels=3, iterations=iterations, width=width, amp=device.type == "cuda").to(device).eval()
    if device.type == "cuda":
        model.unet.to(memory_format=torch.channels_last)
    gen = torch.Generator().manual_seed(1)
    count = objects * frames
    names = [f"obj{k % len(meshes)}" for k in range(count)]
    index = [k // objects for k in range(count)]
    poses = G.sample_look_at_poses(count, gen, lateral=0.2).float().to(device)
    K = LINEMOD_K.clone()
    K[:2] *= size[1] / 640  # the LineMOD camera scaled to the frame width
    K = K.to(device)
    Kf = K.expand(frames, 3, 3).contiguous()
    frame = torch.rand(frames, 3, *size, generator=gen).to(device)
    side = min(crop, size[0], size[1])
    timer = Timer(device)
    row = {"frames": frames, "objects": objects, "height": size[0], "width": size[1], "crop": side,
           "iterations": iterations}
    with torch.no_grad():
        row["unet_ms"] = timer(lambda: model.features(frame), warmup, repeats)
        row["pipeline_ms"] = timer(lambda: model.refine_frames(frame, index, names, poses, Kf, crop=side),
                                   warmup, repeats)
        if device.type == "cuda":
            model.unet_graph = True
            row["unet_graph_ms"] = timer(lambda: model.features(frame), warmup, repeats)
            row["pipeline_graph_ms"] = timer(lambda: model.refine_frames(frame, index, names, poses, Kf, crop=side),
                                             warmup, repeats)
            # no host synchronisation: the frame indices on the device, the value checks inside the loop
            index_d = torch.tensor(index, device=device)
            row["pipeline_graph_device_ms"] = timer(lambda: model.refine_frames(
                frame, index_d, names, poses, Kf, crop=side, validate="device"), warmup, repeats)
            model.unet_graph = False
        if frames == 1:
            centre = G.project_points(torch.zeros(1, 3, device=device), poses, K)[:, 0]
            Kc = G.crop_intrinsics(K.expand(objects, 3, 3), (centre - side / 2).round())
            crops = torch.rand(objects, 3, side, side, generator=gen).to(device)
            row["per_object_crops_ms"] = timer(lambda: model(crops, names, poses, Kc), warmup, repeats)
        if depth_window is not None:
            # a new head's min_agreement 0: it acts on every object
            model.add_depth_head(window=depth_window, views=depth_views).eval()
            row["depth_window"], row["depth_views"] = depth_window, depth_views
            row["pipeline_head_ms"] = timer(lambda: model.refine_frames(frame, index, names, poses, Kf, crop=side),
                                            warmup, repeats)
            if device.type == "cuda":
                model.unet_graph = True
                row["pipeline_head_graph_ms"] = timer(
                    lambda: model.refine_frames(frame, index, names, poses, Kf, crop=side), warmup, repeats)
                model.unet_graph = False
            model.depth_head = None
    best = min(row[k] for k in ("pipeline_ms", "pipeline_graph_ms", "pipeline_graph_device_ms") if k in row)
    row["frames_per_s"] = frames * 1e3 / best
    row["objects_per_s"] = count * 1e3 / best
    return row


def main(argv=None) -> int:
    from .cli import HelpFormatter

    ap = argparse.ArgumentParser(
        prog="repose-warp bench",
        description="Time rendering, one LM iteration and the whole refinement (5 LineMOD objects cycled over "
                    "the batch) at 256x256 crops and 640x480 frames. CUDA timings use CUDA events after warm-up; "
                    "the table reports medians in milliseconds.",
        formatter_class=HelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="cuda or cpu")
    ap.add_argument("--data", default=default_models_dir(), help="folder with LineMOD obj_0000NN.ply (mm)")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 5, 10], help="objects per batch")
    ap.add_argument("--sizes", nargs="+", default=["256x256", "480x640"], help="image sizes HxW")
    ap.add_argument("--iterations", type=int, default=5, help="LM iterations of the whole refinement")
    ap.add_argument("--warmup", type=int, default=10, help="untimed runs before timing")
    ap.add_argument("--repeats", type=int, default=100, help="timed runs (the median is reported)")
    ap.add_argument("--quick", action="store_true", help="smoke run: batch 1 and 5 at 256x256, 3 repeats")
    ap.add_argument("--pipeline", action="store_true",
                    help="time the whole RePOSE inference instead (U-Net once per frame + the objects' refinement, "
                         "untrained weights): --batches objects per frame, --sizes frame sizes")
    ap.add_argument("--crop", type=int, default=256, help="--pipeline: window of features per object")
    ap.add_argument("--depth-head", type=int, metavar="WINDOW", default=None,
                    help="--pipeline: also time it with a depth head reading a WINDOW px square of each crop (0: the "
                         "whole crop; linemod4_h100 uses 160), its weights untrained (its cost does not depend on "
                         "them): columns pipeline_head_ms and, on CUDA, pipeline_head_graph_ms")
    ap.add_argument("--depth-head-views", type=int, choices=[1, 8], default=1,
                    help="--depth-head: the head's views, 1 or 8 (its network on the 8 flips and quarter turns of "
                         "its inputs, as linemod4_cpu96's head)")
    ap.add_argument("--frames", type=int, nargs="+", default=[1],
                    help="--pipeline: frames per call (throughput mode: several frames in one batched call)")
    ap.add_argument("--scaling", action="store_true",
                    help="instead, the scaling sweeps: objects per call 1..64 (256x256), image side 128..1024 (5 "
                         "objects), faces per mesh 1k..1M (5 spheres); the captured loop and a Refiner call with "
                         "validate=False; writes the JSON and a PNG beside it (--quick: small sweeps)")
    ap.add_argument("--profile", action="store_true",
                    help="instead of timing, profile one call per --batches and --sizes (torch.profiler: each "
                         "kernel's GPU time of the loop launched without a graph; host API calls and torch operators "
                         "of a refine() call and of a Refiner call with validate=False); the JSON holds the tables")
    ap.add_argument("--pixels-per-thread", type=int, nargs="+", metavar="N",
                    help="instead of the tables: time the loop with each number of pixels per thread of the "
                    "normal-equation reduction (how its default was chosen)")
    ap.add_argument("--json", default="bench_results.json", help="where to write the JSON results (replaced if it "
                    "exists, atomically)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    import repose_warp as rw

    from .cli import check_device_arg

    check_device_arg(ap, args.device)
    device = torch.device(args.device)
    if args.quick:
        args.batches, args.sizes, args.warmup, args.repeats = [1, 5], ["256x256"], 1, 3
    paths = [os.path.join(args.data, f"obj_{k:06d}.ply") for k in DEFAULT_OBJECTS]
    missing = [p for p in paths if not os.path.isfile(p)]
    if missing:
        ap.error(f"LineMOD meshes not found: {missing[0]} (pass --data or set REPOSE_WARP_DATA)")
    meshes = [rw.load_mesh(p, scale=0.001) for p in paths]
    sizes = [tuple(int(v) for v in s.lower().split("x")) for s in args.sizes]
    rows = []
    if args.scaling:
        kw = dict(objects=(1, 4), sizes=(64, 128), faces=(500, 2000)) if args.quick else {}
        rows = bench_scaling(meshes, device, args.iterations, args.warmup, args.repeats, **kw)
    elif args.pixels_per_thread:
        rows = bench_reduction(meshes, device, args.iterations, args.warmup, args.repeats, args.batches, sizes,
                               args.pixels_per_thread)
    elif args.profile:
        rows = [profile_case(meshes, b, s, args.iterations, device) for s in sizes for b in args.batches]
        for r in rows:
            print_profile(r)
    special = args.profile or args.scaling or bool(args.pixels_per_thread)
    for size in sizes if not special else []:
        for batch in args.batches:
            logger.info("timing %s %d at %dx%d ...", "objects" if args.pipeline else "batch", batch, size[1], size[0])
            if args.pipeline:
                rows += [bench_pipeline(meshes, batch, size, args.iterations, args.crop, device, args.warmup,
                                        args.repeats, frames=f, depth_window=args.depth_head,
                                        depth_views=args.depth_head_views)
                         for f in args.frames]
            else:
                rows.append(bench_case(meshes, batch, size, args.iterations, device, args.warmup, args.repeats))
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu"
    meta = {"date": date.today().isoformat(), "device": card, "torch": torch.__version__,
            "warp": __import__("warp").__version__, "command": " ".join(["repose-warp bench"] + (argv or sys.argv[1:]))}
    from .files import atomic_write_bytes

    replaced = os.path.exists(args.json)
    atomic_write_bytes(args.json, json.dumps({"meta": meta, "rows": rows}, indent=1).encode(), overwrite=True)
    if args.scaling:
        png = os.path.splitext(args.json)[0] + ".png"
        plot_scaling(rows, png, f"{card}, {meta['date']}, {args.iterations} iterations")
        print(f"# {card}, {meta['date']}, torch {meta['torch']}, warp {meta['warp']}, {args.iterations} iterations")
        print("| sweep | value | faces/object | captured loop ms | Refiner call ms |\n|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['sweep']} | {r['value']} | {r['faces_per_object']} | {r['loop_ms']:.3f} | {r['call_ms']:.3f} |")
    if args.pixels_per_thread:
        print(f"# {card}, {meta['date']}, torch {meta['torch']}, warp {meta['warp']}, {args.iterations} iterations")
        print("| pixels per thread | objects | image | captured loop ms | Refiner call ms |\n|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['pixels_per_thread']} | {r['batch']} | {r['height']}x{r['width']} | {r['loop_ms']:.3f} | "
                  f"{r['call_ms']:.3f} |")
    if special:
        print(f"wrote {args.json}{' (replaced)' if replaced else ''}")
        return 0
    if args.pipeline:
        cols = ["frames", "objects", "height", "width", "crop", "unet_ms", "pipeline_ms", "frames_per_s",
                "objects_per_s"]
        if device.type == "cuda":
            cols[6:6] = ["unet_graph_ms", "pipeline_graph_ms", "pipeline_graph_device_ms"]
        cols.append("per_object_crops_ms")
        if args.depth_head is not None:
            cols += ["pipeline_head_ms"] + (["pipeline_head_graph_ms"] if device.type == "cuda" else [])
    else:
        cols = ["batch", "height", "width", "pixels_per_object", "render_ms", "iteration_nograph_ms",
                "loop_nograph_ms", "refine_call_nograph_ms"]
        if device.type == "cuda":
            cols += ["iteration_graph_ms", "loop_graph_ms", "refine_call_graph_ms", "refiner_novalidate_graph_ms",
                     "refiner_device_validate_graph_ms"]
        if any("refine_window_ms" in r for r in rows):
            cols += ["refine_window_ms", "rot_err_window_deg"]
        cols += ["rot_err_init_deg", "rot_err_final_deg"]
    print(f"# {card}, {meta['date']}, torch {meta['torch']}, warp {meta['warp']}, {args.iterations} iterations")
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(f"{r[c]:.3f}" if isinstance(r.get(c), float) else str(r.get(c, "")) for c in cols)
              + " |")
    print(f"wrote {args.json}{' (replaced)' if replaced else ''}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
