"""Which part of a learned refiner's pose error costs ADD(-S)@0.1d: depth, the image-plane position, or rotation?

A model refines held-out synthetic samples (the evaluation's samples: seed 5000, the model's crop and camera scale,
the generator's own backgrounds). For each object and preset this reports ADD(-S)@0.1d of the initial and the
refined poses, then of the refined poses with one part replaced by the truth:

* ``true depth``: the refined translation moved along its own ray to the true depth (the image position kept);
* ``true position``: the true image-plane position at the refined depth;
* ``true rotation``: the true rotation, the refined translation.

A part whose replacement brings the share near 100% is the one to improve. It also reports how the LM's own depth
step (``out.lm_poses``, before the step gains) follows the depth correction the sample needed: their correlation
and the least-squares slope (1: the step is right on average; 0: it carries no depth information).

``--depth-scan``: whether the learned cost itself locates depth, whatever the optimiser. The refined pose is moved
along its ray to depths ``z (1 + s)``, ``s`` from -4.8% to +4.8% in steps of 0.3%, and the finest level's image
cost (its pixel rule and M-estimator, the model's LM target) is evaluated at each; the scan's minimum is compared
with the relative correction the sample needed, ``z_true / z - 1``. A cost that locates depth puts its minimum
near that correction; where the minimum lies farther from it than the refined pose does, no search along depth
(a line search, a finer step) on this cost can help, and the features are what limits depth.

``--from-truth``: whether the true pose is a fixed point of the learned LM. The same features are refined once
more, started at the ground truth; the LM's own poses (before the step gains) and the refined ones are scored
against it. On exact features they stay there; a learned cost whose minimum is not the truth lets them drift,
and the drift's depth part shows how far the cost's own optimum lies from the true depth.

    python benchmarks/error_decomposition.py --model linemod4_cpu96 --objects ape cat duck --samples 256
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

import torch

from repose_warp import metrics as M
from repose_warp.files import atomic_write_bytes

logger = logging.getLogger("repose_warp.error_decomposition")


def with_depth(poses: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """``poses`` (B,4,4) with each translation scaled along its ray so that its z is ``depth`` (B,)."""
    out = poses.clone()
    out[:, :3, 3] = poses[:, :3, 3] * (depth / poses[:, 2, 3])[:, None]
    return out


def with_position(poses: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """``poses`` with the true image-plane position (the true translation's ray) at their own depth."""
    out = poses.clone()
    out[:, :3, 3] = with_depth(truth, poses[:, 2, 3])[:, :3, 3]
    return out


def with_rotation(poses: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    out = poses.clone()
    out[:, :3, :3] = truth[:, :3, :3]
    return out


DEPTH_SCAN = torch.linspace(-0.048, 0.048, 33, dtype=torch.float64)  # relative depth changes of --depth-scan


def depth_scan_minima(model, out, names: list[str], K: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
    """(B,) float64: the relative depth change of :data:`DEPTH_SCAN` at which the finest level's image cost of
    ``model``'s LM target (from ``out``, a :class:`~repose_warp.models.RePOSEOutput`) is lowest along the ray of
    each pose of ``poses`` (B,4,4)."""
    from repose_warp.models.repose import OBJECT_LEVEL
    from repose_warp.refine import linearize

    target, lm_mask = model.lm_target(out.feature_map, out.mask_logits)
    rule = model.lm_options.level_rule(lm_mask is not None,
                                       "finest" if len(model.lm_options.pyramid) > 1 else "single")
    feats = [f + OBJECT_LEVEL for f in out.vertex_features]
    meshes = [model.meshes[n] for n in names]
    costs = []
    for s in DEPTH_SCAN:
        moved = with_depth(poses, poses[:, 2, 3] * (1 + float(s)))
        lin = linearize(target.contiguous(), meshes, feats, moved.float(), K, region=rule.region,
                        target_mask=lm_mask, robust=rule.robust, robust_scale=rule.robust_scale,
                        max_stencil_gap=model.lm_options.max_stencil_gap, near=model.lm_options.near)
        costs.append(lin.image_cost.double())
    return DEPTH_SCAN.to(poses.device)[torch.stack(costs, 1).argmin(1)]


def truth_drift(model, out, names: list[str], K: torch.Tensor, truth: torch.Tensor):
    """``(lm_poses, poses)`` (B,4,4): ``model``'s refinement of the features of ``out`` (a
    :class:`~repose_warp.models.RePOSEOutput`) started at ``truth`` (B,4,4), the LM's own poses and those after the
    step gains."""
    again = model.refine_features(out.feature_map, out.mask_logits, names, truth.float(), K)
    return again.lm_poses, again.poses


def decompose(model, name: str, preset: str, samples: int, seed: int = 5000, batch_size: int = 16,
              depth_scan: bool = False, from_truth: bool = False) -> dict:
    """The table's row of one object and preset (see the module docstring)."""
    from repose_warp.data.linemod import LINEMOD_SYMMETRIC
    from repose_warp.data.synthetic import SyntheticGenerator

    device = next(model.parameters()).device
    mesh = model.meshes[name]
    gen = SyntheticGenerator({name: mesh}, preset, [], LINEMOD_SYMMETRIC, model.input_crop, seed, device,
                             model.input_image_scale)
    parts = {k: [] for k in ("init", "truth", "refined", "lm", "diameter", "scan", "drift_lm", "drift")}
    done, index = 0, 0
    while done < samples:
        n = min(batch_size, samples - done)
        batch = gen.batch(index, n)
        with torch.no_grad():
            out = model(batch.images, batch.names, batch.poses_init, batch.K)
            if depth_scan:
                parts["scan"].append(depth_scan_minima(model, out, batch.names, batch.K, out.poses.double()))
            if from_truth:
                lm_poses, poses = truth_drift(model, out, batch.names, batch.K, batch.poses_gt)
                parts["drift_lm"].append(lm_poses.double())
                parts["drift"].append(poses.double())
        for key, value in (("init", batch.poses_init), ("truth", batch.poses_gt), ("refined", out.poses),
                           ("lm", out.lm_poses), ("diameter", batch.diameters)):
            parts[key].append(value.double())
        done, index = done + n, index + 1
    p = {k: torch.cat(v) for k, v in parts.items() if v}
    truth, refined, d = p["truth"], p["refined"], p["diameter"]
    points = mesh.vertices_on(device).double()
    symmetric = name in LINEMOD_SYMMETRIC

    def accuracy(poses):
        return float((M.add_or_add_s(poses, truth, points, symmetric) < 0.1 * d).float().mean())

    need = p["truth"][:, 2, 3] - p["init"][:, 2, 3]
    step = p["lm"][:, 2, 3] - p["init"][:, 2, 3]
    slope = float((need * step).sum() / (step * step).sum().clamp(min=1e-30))
    row = {"object": name, "preset": preset, "samples": samples,
            "initial": accuracy(p["init"]), "refined": accuracy(refined),
            "true_depth": accuracy(with_depth(refined, truth[:, 2, 3])),
            "true_position": accuracy(with_position(refined, truth)),
            "true_rotation": accuracy(with_rotation(refined, truth)),
            "depth_error_mm": {"initial": float((p["init"][:, 2, 3] - truth[:, 2, 3]).abs().median() * 1e3),
                               "refined": float((refined[:, 2, 3] - truth[:, 2, 3]).abs().median() * 1e3)},
            "lm_depth_step": {"correlation": float(torch.corrcoef(torch.stack([need, step]))[0, 1]),
                              "slope": slope}}
    if depth_scan:  # the relative depth correction needed at the refined pose, and the scan's minimum
        rel, found = truth[:, 2, 3] / refined[:, 2, 3] - 1, p["scan"]
        row["depth_scan"] = {"needed_median_pct": float(rel.abs().median() * 100),
                             "minimum_off_median_pct": float((rel - found).abs().median() * 100),
                             "correlation": float(torch.corrcoef(torch.stack([rel, found]))[0, 1])}
    if from_truth:  # how far the learned LM moves a pose started at the truth
        def drift(poses):
            add = M.add_or_add_s(poses, truth, points, symmetric) / d
            return {"median_depth_change_pct": float((poses[:, 2, 3] / truth[:, 2, 3] - 1).abs().median() * 100),
                    "median_add_d": float(add.median()), "within_0.1d": float((add < 0.1).float().mean())}
        row["from_truth"] = {"lm": drift(p["drift_lm"]), "refined": drift(p["drift"])}
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="linemod4_cpu96", help="a shipped model's name or a checkpoint")
    ap.add_argument("--objects", nargs="+", help="default: every object of the model")
    ap.add_argument("--presets", nargs="+", default=["lm"])
    ap.add_argument("--samples", type=int, default=256)
    ap.add_argument("--data", default="", help="LineMOD models folder (default: the shared data)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", help="write the rows to this file")
    ap.add_argument("--depth-scan", action="store_true",
                    help="also scan the learned cost along each refined pose's ray (see above; 33 renders a sample)")
    ap.add_argument("--from-truth", action="store_true",
                    help="also refine the same features started at the ground truth and report the drift (see above)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from repose_warp import pretrained

    if args.samples < 1:
        ap.error("--samples: expected >= 1")
    model = pretrained.load(args.model, device=args.device, models_dir=args.data or None)
    rows = [decompose(model, name, preset, args.samples, depth_scan=args.depth_scan, from_truth=args.from_truth)
            for preset in args.presets
            for name in (args.objects or model.object_names)]
    lines = ["| preset | object | initial | refined | true depth | true position | true rotation | median depth "
             "error mm (initial -> refined) | LM depth step: correlation, slope |", "|" + " --- |" * 9]
    for r in rows:
        lines.append(f"| `{r['preset']}` | {r['object']} | {r['initial']:.1%} | {r['refined']:.1%} | "
                     f"{r['true_depth']:.1%} | {r['true_position']:.1%} | {r['true_rotation']:.1%} | "
                     f"{r['depth_error_mm']['initial']:.2f} -> {r['depth_error_mm']['refined']:.2f} | "
                     f"{r['lm_depth_step']['correlation']:.2f}, {r['lm_depth_step']['slope']:.2f} |")
    if args.depth_scan:
        lines += ["", "| preset | object | depth correction needed at the refined pose (median) | the cost's minimum "
                  "along the ray, off by (median) | correlation of the two |", "|" + " --- |" * 5]
        for r in rows:
            ds = r["depth_scan"]
            lines.append(f"| `{r['preset']}` | {r['object']} | {ds['needed_median_pct']:.2f}% | "
                         f"{ds['minimum_off_median_pct']:.2f}% | {ds['correlation']:.2f} |")
    if args.from_truth:
        lines += ["", "| preset | object | started at the truth: LM's own poses, median depth change, median ADD(-S)/d, "
                  "within 0.1 d | after the step gains, the same |", "|" + " --- |" * 4]
        for r in rows:
            a, b = r["from_truth"]["lm"], r["from_truth"]["refined"]
            lines.append(f"| `{r['preset']}` | {r['object']} | {a['median_depth_change_pct']:.2f}%, "
                         f"{a['median_add_d']:.3f}, {a['within_0.1d']:.1%} | {b['median_depth_change_pct']:.2f}%, "
                         f"{b['median_add_d']:.3f}, {b['within_0.1d']:.1%} |")
    logger.info("%s: ADD(-S)@0.1d of %d samples per row\n%s", args.model, args.samples, "\n".join(lines))
    if args.json:
        atomic_write_bytes(args.json, json.dumps(rows, indent=1).encode(), overwrite=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
