"""Convergence of the geometric case under each region rule (which pixels enter the normal equations).

Features = normalised object coordinates; F_inp rendered at the true pose (zero background); 20 random
initial poses up to 8 deg and 1.5 cm at 0.5-1.0 m; 10 iterations. Runs on the CPU in about a minute:

    python benchmarks/region_rules.py --mesh ../shared/data/linemod/models/obj_000009.ply
"""

import argparse
import sys

import torch

import repose_warp as rw
from repose_warp import geometry as G


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mesh", required=True, help="mesh file (LineMOD PLY, millimetres)")
    ap.add_argument("--scale", type=float, default=0.001)
    ap.add_argument("--poses", type=int, default=20)
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)
    mesh = rw.load_mesh(args.mesh, scale=args.scale)
    size, dev = (96, 128), torch.device(args.device)
    K = G.pinhole_intrinsics(*size, 560.0).to(dev)
    gen = torch.Generator().manual_seed(0)
    gt = G.sample_look_at_poses(args.poses, gen).to(dev)
    feats = torch.from_numpy(mesh.normalized_coordinates()).to(dev)
    target = rw.render(mesh, feats, gt, K, size)
    init = G.perturb_poses(gt, 8.0, 0.015, generator=gen)
    print("| region | target_mask | rot median / max (deg) | trans median / max (mm) | diverged |")
    print("|---|---|---|---|---|")
    r0 = G.rotation_error_deg(init[:, :3, :3].cpu(), gt[:, :3, :3].cpu())
    t0 = G.translation_error(init.cpu(), gt.cpu())
    print(f"| initial | | {r0.median():.3f} / {r0.max():.3f} | {t0.median() * 1e3:.2f} / {t0.max() * 1e3:.2f} | |")
    for region in rw.REGIONS:
        for use_mask in (True, False):
            res = rw.refine(target.features, mesh, feats, init, K, iterations=args.iterations, region=region,
                            target_mask=target.mask if use_mask else None)
            r = G.rotation_error_deg(res.poses[:, :3, :3].cpu(), gt[:, :3, :3].cpu())
            t = G.translation_error(res.poses.cpu(), gt.cpu())
            diverged = int(((r > r0) | (t > t0)).sum())
            print(f"| {region} | {'yes' if use_mask else 'no'} | {r.median():.3f} / {r.max():.3f} | "
                  f"{t.median() * 1e3:.2f} / {t.max() * 1e3:.2f} | {diverged} of {len(r)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
