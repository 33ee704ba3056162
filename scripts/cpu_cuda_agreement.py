"""Check that the CPU and CUDA kernels agree on a render and on one LM step (to 1e-4).

The GPU machine's Warp has no CPU compiler, so the check runs in two steps:

    python scripts/cpu_cuda_agreement.py save ref.pt --mesh obj_000009.ply     # on a CPU machine
    python scripts/cpu_cuda_agreement.py check ref.pt --mesh obj_000009.ply    # on the GPU machine
"""

import argparse
import sys

import torch

import repose_warp as rw
from repose_warp import geometry as G

SIZE = (96, 128)


def run(mesh, device):
    K = G.pinhole_intrinsics(*SIZE, 560.0)
    gen = torch.Generator().manual_seed(0)
    poses_gt = torch.stack([G.look_at_pose([0.3 * k - 0.4, 0.5, 0.45 + 0.05 * k], up=(0, 0, 1)) for k in range(4)])
    init = G.perturb_poses(poses_gt, 5.0, 0.01, generator=gen)
    feats = torch.from_numpy(mesh.normalized_coordinates())
    d = torch.device(device)
    r = rw.render(mesh, feats.to(d), poses_gt.to(d), K.to(d), SIZE)
    step = rw.refine(r.features, mesh, feats.to(d), init.to(d), K.to(d), iterations=1, target_mask=r.mask)
    lin = rw.linearize(r.features, mesh, feats.to(d), init.to(d), K.to(d), target_mask=r.mask)
    return {"features": r.features.cpu(), "depth": r.depth.cpu(), "face_id": r.face_id.cpu(),
            "pose": step.poses.cpu(), "H": lin.H.cpu(), "g": lin.g.cpu()}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mode", choices=["save", "check"])
    ap.add_argument("path")
    ap.add_argument("--mesh", required=True, help="a LineMOD PLY (millimetres)")
    args = ap.parse_args()
    mesh = rw.load_mesh(args.mesh, scale=0.001)
    if args.mode == "save":
        torch.save(run(mesh, "cpu"), args.path)
        return 0
    ref, got = torch.load(args.path), run(mesh, "cuda")
    same = ref["face_id"] == got["face_id"]
    report = {
        "face ids equal (fraction)": same.float().mean().item(),
        "features max |diff|": (ref["features"] - got["features"])[same].abs().max().item(),
        "depth max |diff| (m)": (ref["depth"] - got["depth"])[same].abs().max().item(),
        "one LM step: pose max |diff|": (ref["pose"] - got["pose"]).abs().max().item(),
        "H max rel diff": ((ref["H"] - got["H"]).abs().amax((1, 2)) / ref["H"].abs().amax((1, 2))).max().item(),
        "g max rel diff": ((ref["g"] - got["g"]).abs().amax(1) / ref["g"].abs().amax(1)).max().item(),
    }
    for k, v in report.items():
        print(f"{k:32s} {v:.3e}")
    ok = report["face ids equal (fraction)"] > 0.999 and all(
        v < 1e-4 for k, v in report.items() if not k.startswith("face"))
    print("CPU/CUDA agreement:", "PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
