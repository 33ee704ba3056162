"""Does the refiner converge by default? Exact features, no target mask, LineMOD-like and harder initial errors.

For every LineMOD mesh in ``--data`` (and the YCB-Video can): ``--poses`` random ground-truth poses 0.6-1.0 m
from the LineMOD camera, features = normalised object coordinates rendered at the true pose into a 128x128 crop
centred on the initial pose's projection (zero background), initial poses off by exactly ``ROT`` degrees and
``TRANS`` x diameter in random directions, ``--iterations`` iterations of ``repose_warp.refine``. Reports per
mesh and in all: the share ending with ADD(-S) < 0.1 d, the median final ADD(-S) / d, and how many ended worse
than they started, in ADD(-S) and in the 2D error (mean distance in pixels of the model points projected with
the estimate and with the truth; the nearest projected point for symmetric objects: what the image shows, unlike
depth); then the same with the target mask, and a constant (featureless) texture.

    python benchmarks/robustness.py                          # default options (the CPU takes a few minutes)
    python benchmarks/robustness.py --options published      # the published loop (plain GN, mask_ring)
    python benchmarks/robustness.py --set robust=none --set pyramid=1   # any LMOptions field
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time

import torch

import repose_warp as rw
from repose_warp import geometry as G
from repose_warp import metrics as M
from repose_warp.data.linemod import LINEMOD_K, LINEMOD_SYMMETRIC, default_models_dir, linemod_objects

SETTINGS = {"lm": (2.0, 0.05), "lmo": (5.0, 0.15)}  # degrees, fraction of the diameter
CROP = 128


def load_meshes(models_dir: str, ycbv_can: str | None):
    objects = linemod_objects(models_dir)
    meshes = {name: (rw.load_mesh(os.path.join(models_dir, f"obj_{k:06d}.ply"), scale=0.001), sym)
              for name, (k, sym) in objects.items()}
    if ycbv_can and os.path.isfile(ycbv_can):
        meshes["ycbv_can"] = (rw.load_mesh(ycbv_can, scale=0.001), False)
    return meshes


def make_case(mesh, count: int, rot_deg: float, trans_frac: float, seed: int):
    gen = torch.Generator().manual_seed(seed)
    gt = G.sample_look_at_poses(count, gen, distance=(0.6, 1.0), up="random", lateral=0.2, dtype=torch.float64)
    init = G.perturb_poses(gt, rot_deg, trans_frac * mesh.diameter, generator=gen, exact=True)
    centre = G.project_points(torch.zeros(1, 3, dtype=torch.float64), init, LINEMOD_K.double())[:, 0]
    K = G.crop_intrinsics(LINEMOD_K.double().expand(count, 3, 3), (centre - CROP / 2).round())
    return gt.float(), init.float(), K.float()


def run_mesh(mesh, symmetric: bool, count: int, setting, options: rw.LMOptions, use_mask: bool, seed: int,
             texture: str = "coordinates"):
    rot, frac = setting
    gt, init, K = make_case(mesh, count, rot, frac, seed)
    feats = torch.from_numpy(mesh.normalized_coordinates())
    if texture == "constant":
        feats = torch.full_like(feats, 0.5)
    target = rw.render(mesh, feats, gt, K, (CROP, CROP))
    res = rw.refine(target.features, mesh, feats, init, K, options=options,
                    target_mask=target.mask if use_mask else None)
    pts = torch.tensor(mesh.vertices)
    err0 = M.add_or_add_s(init.double(), gt.double(), pts.double(), symmetric)
    err1 = M.add_or_add_s(res.poses.double(), gt.double(), pts.double(), symmetric)
    px0 = M.projection_error(init.double(), gt.double(), pts.double(), K.double(), symmetric)
    px1 = M.projection_error(res.poses.double(), gt.double(), pts.double(), K.double(), symmetric)
    d = mesh.diameter
    return {"count": count, "ok": int((err1 < 0.1 * d).sum()), "ok_init": int((err0 < 0.1 * d).sum()),
            "worse": int((err1 > err0).sum()), "worse_2d": int((px1 > px0).sum()),
            "median_px": float(px1.median()), "median_px0": float(px0.median()), "median_add_d": float((err1 / d).median()),
            "median_add0_d": float((err0 / d).median()), "singular_all": int((res.status == rw.STEP_SINGULAR).all(0).sum()),
            "moved_max_mm": float((res.poses[:, :3, 3] - init[:, :3, 3]).norm(dim=-1).max()) * 1e3,
            "converged": int(res.converged.sum()), "rejected": int((~res.accepted).sum())}


def parse_options(args) -> rw.LMOptions:
    base = rw.LMOptions.published() if args.options == "published" else rw.LMOptions()
    changes = {"iterations": args.iterations, **base.parse_overrides(args.set)}
    return base.replace(**changes)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=default_models_dir(), help="BOP/LineMOD models folder")
    ap.add_argument("--ycbv-can", default=os.path.join(os.path.dirname(os.path.dirname(default_models_dir())),
                                                       "ycbv", "models", "obj_000001.ply"), help="YCB-V can PLY (mm)")
    ap.add_argument("--poses", type=int, default=50, help="random poses per mesh")
    ap.add_argument("--seed", type=int, default=0,
                    help="another draw of poses: each mesh's seed is its index plus this (0: the tables' draw)")
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--options", choices=["default", "published"], default="default")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override an LMOptions field")
    ap.add_argument("--objects", nargs="+", help="only these meshes")
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    ap.add_argument("--no-mask-only", action="store_true", help="skip the runs with the target mask")
    ap.add_argument("--mask-only", action="store_true", help="skip the runs without the target mask")
    ap.add_argument("--skip-constant", action="store_true", help="skip the constant-texture run")
    ap.add_argument("--json", help="write the rows here")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    options = parse_options(args)
    meshes = load_meshes(args.data, args.ycbv_can)
    if args.objects:
        meshes = {k: v for k, v in meshes.items() if k in args.objects}
    print(f"# {options}")
    rows, t0 = [], time.time()
    for setting in args.settings:
        for use_mask in ([False] if args.no_mask_only else [True] if args.mask_only else [False, True]):
            total = {"count": 0, "ok": 0, "ok_init": 0, "worse": 0, "worse_2d": 0, "converged": 0}
            medians = []
            print(f"\n## {setting} ({SETTINGS[setting][0]} deg, {SETTINGS[setting][1]} d), "
                  f"{'with' if use_mask else 'no'} target mask, {args.iterations} iterations")
            print("| mesh | ADD(-S) < 0.1 d (initial) | median ADD(-S) / d (initial) | ended worse | "
                  "median 2D error px (initial) | ended worse in 2D | converged |")
            print("|---|---|---|---|---|---|---|")
            for k, (name, (mesh, sym)) in enumerate(meshes.items()):
                row = run_mesh(mesh, sym, args.poses, SETTINGS[setting], options, use_mask, seed=k + args.seed)
                row.update(mesh=name, setting=setting, mask=use_mask)
                rows.append(row)
                for key in total:
                    total[key] += row[key]
                medians.append(row["median_add_d"])
                print(f"| {name} | {100 * row['ok'] / row['count']:.0f}% ({100 * row['ok_init'] / row['count']:.0f}%) | "
                      f"{row['median_add_d']:.4f} ({row['median_add0_d']:.3f}) | {row['worse']} | "
                      f"{row['median_px']:.2f} ({row['median_px0']:.2f}) | {row['worse_2d']} | {row['converged']} |",
                      flush=True)
            print(f"| **all** | **{100 * total['ok'] / total['count']:.1f}%** ({100 * total['ok_init'] / total['count']:.0f}%) | "
                  f"max of medians {max(medians):.4f} | **{total['worse']}** of {total['count']} | | "
                  f"**{total['worse_2d']}** | {total['converged']} |")
    if not args.skip_constant:
        print("\n## constant texture (0.5 everywhere), lm setting, no target mask")
        singular, moved, count = 0, 0.0, 0
        for k, (name, (mesh, sym)) in enumerate(meshes.items()):
            row = run_mesh(mesh, sym, args.poses, SETTINGS["lm"], options, False, seed=k + args.seed, texture="constant")
            row.update(mesh=name, setting="constant", mask=False)
            rows.append(row)
            singular += row["singular_all"]
            count += row["count"]
            moved = max(moved, row["moved_max_mm"])
        print(f"STEP_SINGULAR at every iteration: {singular} of {count}; largest pose change {moved:.3f} mm")
    print(f"\n({time.time() - t0:.0f} s)")
    if args.json:
        from repose_warp.files import atomic_write_bytes

        atomic_write_bytes(args.json, json.dumps({"options": repr(options), "rows": rows}, indent=1).encode(),
                           overwrite=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
