"""The evaluation protocol: held-out synthetic LineMOD samples, ADD(-S)@0.1d of the initial and refined poses,
median rotation / translation errors, AUC of ADD(-S), accuracy and time against the number of LM iterations,
and the RGB ablation (the same LM on the meshes' vertex colours against the raw image, no learning).

Samples: :class:`repose_warp.data.synthetic.SyntheticGenerator` per object and preset, seeded with ``seed``
(default 5000; training streams use 0 and 1000), so every run of the protocol sees the same samples. Times:
the refinement call per batch (U-Net + iterations for a learned model), CUDA events on a GPU, host clock on the
CPU, medians over the batches after the first.

``repose-warp eval --model NAME|CHECKPOINT --out DIR`` runs it and writes ``eval.json``, ``eval.md`` (tables)
and ``accuracy_vs_iterations.png``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import sys
import time

import numpy as np
import torch

logger = logging.getLogger("repose_warp.eval")

__all__ = ["evaluate_model", "evaluate_rgb", "write_report", "main"]


class _Clock:
    def __init__(self, device):
        self.cuda = torch.device(device).type == "cuda"

    def __enter__(self):
        if self.cuda:
            self.start, self.end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            self.start.record()
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        if self.cuda:
            self.end.record()
            self.end.synchronize()
            self.ms = self.start.elapsed_time(self.end)
        else:
            self.ms = 1e3 * (time.perf_counter() - self.t0)


def _summarise(errors, rot, trans, diam, times) -> dict:
    from . import metrics as M

    e, d = torch.cat(errors), torch.cat(diam)
    return {"samples": int(e.numel()), "acc": float(M.accuracy(e, d)), "auc": float(M.auc(e / d)),
            "mean_add_mm": float(e.mean()) * 1e3, "median_add_mm": float(e.median()) * 1e3,
            "median_rot_deg": float(torch.cat(rot).median()), "median_trans_mm": float(torch.cat(trans).median()) * 1e3,
            "ms_per_batch": statistics.median(times[1:] or times) if times else 0.0}


def _errors(meshes, batch, poses):
    from . import geometry as G
    from .training import add_errors

    e = add_errors(meshes, batch.names, poses, batch.poses_gt, batch.symmetric)
    e = torch.where(torch.isfinite(e), e, torch.full_like(e, 1.0)).cpu()
    p, g = poses.detach().double().cpu(), batch.poses_gt.double().cpu()
    rot = G.rotation_error_deg(p[:, :3, :3], g[:, :3, :3]).float()
    trans = G.translation_error(p, g).float()
    return e, torch.nan_to_num(rot, nan=180.0), torch.nan_to_num(trans, nan=1.0)


def _generator(meshes, name, preset, seed, crop, background, device, image_scale):
    from .data.linemod import LINEMOD_SYMMETRIC
    from .data.synthetic import SyntheticGenerator
    from .images import read_image

    return SyntheticGenerator({name: meshes[name]}, preset, [read_image(background)] if background else [],
                              LINEMOD_SYMMETRIC, crop, seed, device, image_scale)


FEATURE_SOURCES = ("model", "truth")
# how the LM sees the object's mask: RePOSE.forward's modes with the mask head, or the ground-truth visible mask
# as the soft weights ("truth") or as the hard target mask ("truth_hard"), for ablations
EVAL_MASKS = ("soft", "hard", "none", "truth", "truth_hard")
_TRUTH_MASKS = {"truth": "soft", "truth_hard": "hard"}


def truth_features(model, batch) -> torch.Tensor:
    """(B,H,W,d) what a perfect U-Net would output for ``batch``: the model's textures rendered at the ground-truth
    poses (the dense stage's regression target; zero off the object, as the renderer's background)."""
    from .render import render

    meshes = [model.meshes[n] for n in batch.names]
    feats = [f.detach() for f in model.vertex_features(batch.names)]
    return render(meshes, feats, batch.poses_gt, batch.K, tuple(batch.images.shape[2:])).features


@torch.no_grad()
def evaluate_model(model, objects, presets=("lm", "lmo"), samples: int = 200, iterations=(0, 1, 2, 3, 4, 5),
                   seed: int = 5000, crop: int = 256, batch_size: int = 16, background: str = "",
                   mask: str = "soft", image_scale: float = 1.0, progress: bool = True,
                   features: str = "model") -> dict:
    """``{preset: {object: {iterations k: metrics}}}`` for a :class:`~repose_warp.models.RePOSE` in eval mode.
    ``mask`` (:data:`EVAL_MASKS`): "soft" / "hard" / "none" as in ``RePOSE.forward``; "truth" gives the LM the
    ground-truth visible mask as its soft weights, "truth_hard" as its target mask (ablations).
    ``features="truth"`` replaces F_inp by :func:`truth_features` (the mask head still runs): the accuracy the
    model's loop reaches with a perfect U-Net, i.e. the ceiling that training the U-Net can approach; its times
    are then the refinement's alone (the U-Net and the render run once per batch, outside the clock), and its
    poses the LM's own (the model's step gains, fitted to the U-Net's errors, are not applied)."""
    from .training.report import Progress

    if mask not in EVAL_MASKS:
        raise ValueError(f"mask: expected one of {EVAL_MASKS}, got {mask!r}")
    if features not in FEATURE_SOURCES:
        raise ValueError(f"features: expected one of {FEATURE_SOURCES}, got {features!r}")

    device = next(model.parameters()).device
    out = {}
    total = len(presets) * len(objects) * -(-samples // batch_size)
    bar = Progress(total) if progress else None
    for preset in presets:
        out[preset] = {}
        for name in objects:
            gen = _generator(model.meshes, name, preset, seed, crop, background, device, image_scale)
            acc = {k: ([], [], [], [], []) for k in iterations}
            applied = {k: [] for k in iterations}  # where a depth head ran: whether it was followed
            done, index = 0, 0
            while done < samples:
                n = min(batch_size, samples - done)
                batch = gen.batch(index, n)
                target = dict(target_mask=batch.masks if mask in _TRUTH_MASKS else None,
                              mask=_TRUTH_MASKS.get(mask, mask))
                if features == "truth":  # once per batch: the mask head's logits and the perfect F_inp
                    logits, truth = model.features(batch.images)[1], truth_features(model, batch)
                for k in iterations:
                    with _Clock(device) as clock:
                        if features == "truth":
                            res = model.refine_features(truth, logits, batch.names, batch.poses_init, batch.K, k,
                                                        **target)
                        else:
                            res = model(batch.images, batch.names, batch.poses_init, batch.K, iterations=k, **target)
                    # with perfect features the LM's own poses: the step gains describe the U-Net's errors
                    e, r, t = _errors(model.meshes, batch, res.lm_poses if features == "truth" else res.poses)
                    for lst, v in zip(acc[k], (e, r, t, batch.diameters.cpu(), clock.ms)):
                        lst.append(v)
                    if res.depth_applied is not None:
                        applied[k].append(res.depth_applied.cpu())
                index, done = index + 1, done + n
                if bar:
                    bar.update(preset=preset, object=name)
            out[preset][name] = {k: _summarise(*acc[k]) for k in iterations}
            for k in iterations:
                if applied[k]:
                    out[preset][name][k]["depth_head_acts"] = float(torch.cat(applied[k]).double().mean())
    if bar:
        bar.close()
    return out


@torch.no_grad()
def evaluate_rgb(meshes: dict, objects, presets=("lm", "lmo"), samples: int = 200, iterations: int = 5,
                 seed: int = 5000, crop: int = 256, batch_size: int = 16, background: str = "", device="cpu",
                 image_scale: float = 1.0) -> dict:
    """The RGB ablation: :func:`repose_warp.refine` with the meshes' vertex colours as textures against the raw
    image (no learning, no mask, default options); ``{preset: {object: metrics}}`` (initial and refined)."""
    import repose_warp as rw

    out = {}
    for preset in presets:
        out[preset] = {}
        for name in objects:
            mesh = meshes[name]
            colours = torch.from_numpy(np.array(mesh.colors if mesh.colors is not None else
                                                np.full((mesh.num_vertices, 3), 0.6, np.float32))).to(device)
            gen = _generator(meshes, name, preset, seed, crop, background, device, image_scale)
            rows = {"initial": ([], [], [], [], []), "refined": ([], [], [], [], [])}
            done, index = 0, 0
            while done < samples:
                n = min(batch_size, samples - done)
                batch = gen.batch(index, n)
                image = batch.images.permute(0, 2, 3, 1).contiguous()
                with _Clock(device) as clock:
                    res = rw.refine(image, [mesh] * n, [colours] * n, batch.poses_init, batch.K, iterations=iterations)
                for key, poses, ms in (("initial", batch.poses_init, 0.0), ("refined", res.poses, clock.ms)):
                    e, r, t = _errors(meshes, batch, poses)
                    for lst, v in zip(rows[key], (e, r, t, batch.diameters.cpu(), ms)):
                        lst.append(v)
                index, done = index + 1, done + n
            out[preset][name] = {key: _summarise(*v) for key, v in rows.items()}
    return out


def _mean(rows, key):
    return float(np.mean([r[key] for r in rows]))


def _head_settings(head: dict | None) -> str:
    """`` Its gain ..., ...`` for the report line of a depth head's settings ``head`` (eval's meta), or ''."""
    if not head:
        return ""
    window = f"a {head['window']} px window" if head.get("window") else "the whole crop"
    views = head.get("views", 1)
    return (f" Its gain {head['gain']:g}, min_agreement {head['min_agreement']:.2f}, {window}, "
            f"{'8 views (the mean over its inputs flipped and turned)' if views == 8 else '1 view'}.")


def write_report(results: dict, folder: str, meta: dict) -> list[str]:
    """``eval.json``, ``eval.md`` and ``accuracy_vs_iterations.png`` of ``results`` (from :func:`main`) in
    ``folder`` (replacing earlier ones of the same run folder); returns the paths."""
    from matplotlib.figure import Figure

    from .files import atomic_write_bytes

    os.makedirs(folder, exist_ok=True)
    paths = [os.path.join(folder, f) for f in ("eval.json", "eval.md", "accuracy_vs_iterations.png")]
    atomic_write_bytes(paths[0], (json.dumps({"meta": meta, "results": results}, indent=1) + "\n").encode(),
                       overwrite=True)
    lines = [f"# repose-warp eval: {meta.get('model', '')}", "",
             f"{meta.get('card', '')}, {meta.get('date', '')}; {meta.get('samples')} held-out synthetic samples per "
             f"object and preset (seed {meta.get('seed')}), {meta.get('crop')} px crops; command: "
             f"`{meta.get('command', '')}`", ""]
    if meta.get("features") == "truth":
        lines += ["F_inp: the model's textures rendered at the ground truth (a perfect U-Net), not the U-Net's "
                  "output: what the model's loop reaches at best.", ""]
    gains = {n: g[-1] for n, g in (meta.get("step_gain") or {}).items() if any(v != 1 for row in g for v in row)}
    if gains:
        lines += [f"Step gains at {len(next(iter(meta['step_gain'].values())))} iterations (rotation x, y, z, "
                  "translation x, y, z; camera frame): " + "; ".join(f"{n} {g}" for n, g in gains.items())
                  + ". Refined poses are the initial ones moved by the gains times the LM's step, with the gains "
                  "fitted for each iteration count (eval.json has them all; `--no-step-gain`: the LM's own).", ""]
    elif meta.get("step_gain"):
        lines += ["Step gains: 1 (the LM's own poses).", ""]
    learned = results.get("learned", {})
    for preset, per_object in learned.items():
        ks = sorted(next(iter(per_object.values())).keys(), key=int)
        final, first = ks[-1], ks[0]
        lines += [f"## {preset}: initial ({first} iterations) -> refined ({final})", "",
                  "| object | ADD(-S)@0.1d | AUC | mean ADD(-S) mm | median ADD(-S) mm | median rot deg | median trans mm |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for name, rows in per_object.items():
            a, b = rows[first], rows[final]
            lines.append(f"| {name} | {100 * a['acc']:.1f}% -> {100 * b['acc']:.1f}% | {a['auc']:.3f} -> {b['auc']:.3f} "
                         f"| {a['mean_add_mm']:.2f} -> {b['mean_add_mm']:.2f} | {a['median_add_mm']:.2f} -> "
                         f"{b['median_add_mm']:.2f} | {a['median_rot_deg']:.2f} -> "
                         f"{b['median_rot_deg']:.2f} | {a['median_trans_mm']:.2f} -> {b['median_trans_mm']:.2f} |")
        rows_f, rows_0 = [r[final] for r in per_object.values()], [r[first] for r in per_object.values()]
        lines += [f"| **mean** | {100 * _mean(rows_0, 'acc'):.1f}% -> {100 * _mean(rows_f, 'acc'):.1f}% | "
                  f"{_mean(rows_0, 'auc'):.3f} -> {_mean(rows_f, 'auc'):.3f} | {_mean(rows_0, 'mean_add_mm'):.2f} -> "
                  f"{_mean(rows_f, 'mean_add_mm'):.2f} | {_mean(rows_0, 'median_add_mm'):.2f} -> "
                  f"{_mean(rows_f, 'median_add_mm'):.2f} | | |", "",
                  "| iterations | " + " | ".join(str(k) for k in ks) + " |", "|---" * (len(ks) + 1) + "|",
                  "| ADD(-S)@0.1d | " + " | ".join(f"{100 * _mean([r[k] for r in per_object.values()], 'acc'):.1f}%"
                                                   for k in ks) + " |",
                  "| ms per batch | " + " | ".join(f"{_mean([r[k] for r in per_object.values()], 'ms_per_batch'):.1f}"
                                                   for k in ks) + " |", ""]
        acts = {name: r[final]["depth_head_acts"] for name, r in per_object.items() if "depth_head_acts" in r[final]}
        if acts:
            lines += [f"Depth head at {final} iterations, followed for (agreement of predicted mask and render at "
                      "least its `min_agreement`): " + ", ".join(f"{n} {100 * a:.1f}%" for n, a in acts.items())
                      + " of the samples." + _head_settings(meta.get("depth_head")), ""]
    for preset, per_object in results.get("rgb", {}).items():
        lines += [f"## RGB ablation, {preset} (vertex colours against the raw image, no learning)", "",
                  "| object | ADD(-S)@0.1d | mean ADD(-S) mm |", "| --- | --- | --- |"]
        for name, r in per_object.items():
            lines.append(f"| {name} | {100 * r['initial']['acc']:.1f}% -> {100 * r['refined']['acc']:.1f}% | "
                         f"{r['initial']['mean_add_mm']:.2f} -> {r['refined']['mean_add_mm']:.2f} |")
        lines.append("")
    if results.get("missing"):
        lines += [f"Objects without a model (not evaluated): {', '.join(results['missing'])}", ""]
    atomic_write_bytes(paths[1], "\n".join(lines).encode(), overwrite=True)
    fig = Figure(figsize=(9, 3.6), dpi=100)
    ax_acc, ax_time = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    for preset, per_object in learned.items():
        ks = sorted(next(iter(per_object.values())).keys(), key=int)
        ax_acc.plot([int(k) for k in ks], [100 * _mean([r[k] for r in per_object.values()], "acc") for k in ks],
                    marker="o", label=preset)
        ax_time.plot([int(k) for k in ks], [_mean([r[k] for r in per_object.values()], "ms_per_batch") for k in ks],
                     marker="o", label=preset)
    ax_acc.set_xlabel("LM iterations")
    ax_acc.set_ylabel("ADD(-S)@0.1d (%)")
    ax_time.set_xlabel("LM iterations")
    ax_time.set_ylabel(f"ms per batch of {meta.get('batch_size')}")
    for ax in (ax_acc, ax_time):
        ax.grid(True, alpha=0.3)
        ax.legend()
    fig.suptitle(f"{meta.get('model', '')} on {meta.get('card', '')}")
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    atomic_write_bytes(paths[2], buf.getvalue(), overwrite=True)
    return paths


def main(argv=None) -> int:
    from datetime import date

    from .cli import HelpFormatter, check_device_arg
    from .data.linemod import default_models_dir, linemod_meshes, linemod_objects

    ap = argparse.ArgumentParser(
        prog="repose-warp eval", formatter_class=HelpFormatter,
        description="The evaluation protocol on held-out synthetic LineMOD samples (fixed seed): ADD(-S)@0.1d, AUC, "
                    "median errors of the initial and refined poses per object and preset, accuracy and time "
                    "against iterations, optionally the RGB ablation; writes eval.json, eval.md and "
                    "accuracy_vs_iterations.png into --out.")
    ap.add_argument("--model", required=True, help="shipped model name or repose-warp train checkpoint")
    ap.add_argument("--objects", nargs="+", help="objects to evaluate (default: every LineMOD object whose mesh is "
                                                 "in --data, 13 in the project's data; those the model does not "
                                                 "know are reported as missing)")
    ap.add_argument("--presets", nargs="+", default=["lm", "lmo"], choices=["lm", "lmo"])
    ap.add_argument("--samples", type=int, default=200, help="held-out samples per object and preset")
    ap.add_argument("--seed", type=int, default=5000, help="held-out stream seed (training uses 0 and 1000)")
    ap.add_argument("--iterations", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5], help="iteration counts")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--crop", type=int, default=None, help="crop side in pixels (default: the model's training crop)")
    ap.add_argument("--image-scale", type=float, default=None,
                    help="LineMOD camera scale (default: the model's training scale)")
    ap.add_argument("--mask", default="soft", choices=list(EVAL_MASKS),
                    help="how the mask enters the LM (see RePOSE.forward); truth / truth_hard: the ground-truth visible "
                         "mask as the soft weights / as the target mask (ablations)")
    ap.add_argument("--features", default="model", choices=list(FEATURE_SOURCES),
                    help="F_inp of the LM: the model's U-Net, or truth: its textures rendered at the ground truth "
                         "(a perfect U-Net; the accuracy its loop can reach at best)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a field of the model's loop options (repose_warp.LMOptions), e.g. region=auto; "
                         "repeatable")
    ap.add_argument("--no-step-gain", action="store_true",
                    help="evaluate the LM's own poses: the model's step gains set to 1 (see repose-warp calibrate)")
    ap.add_argument("--no-depth-head", action="store_true",
                    help="leave a model's depth head out (its poses before the head; repose-warp train-depth)")
    ap.add_argument("--rgb-ablation", action="store_true", help="also run the LM on vertex colours vs the raw image")
    ap.add_argument("--data", default="", help="LineMOD models folder (default: the data folder)")
    ap.add_argument("--background", default="", help="a real frame for background crops (as in training)")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--out", required=True, help="folder for eval.json, eval.md, accuracy_vs_iterations.png")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    check_device_arg(ap, args.device)
    if args.samples < 1 or args.batch_size < 1:
        ap.error("--samples and --batch-size must be at least 1")
    from . import pretrained

    data = args.data or default_models_dir()
    model = pretrained.load(args.model, args.device, data)
    try:
        model.set_refine_options_from(args.set)
    except (TypeError, ValueError) as exc:
        ap.error(str(exc))
    args.crop = model.input_crop if args.crop is None else args.crop
    args.image_scale = model.input_image_scale if args.image_scale is None else args.image_scale
    if args.no_depth_head:
        model.depth_head_enabled = False
    if args.no_step_gain:
        for name in model.object_names:
            model.set_step_gain(name, [1.0] * 6)
    present = linemod_objects(data)  # the model loaded its meshes from here, so the folder is a models folder
    wanted = args.objects or sorted(present, key=lambda n: present[n][0])
    objects = [o for o in wanted if o in model.meshes]
    results = {"missing": [o for o in wanted if o not in model.meshes]}
    if not objects:
        ap.error(f"the model knows none of {wanted} (it refines {sorted(model.meshes)})")
    results["learned"] = evaluate_model(model, objects, args.presets, args.samples, sorted(set(args.iterations)),
                                        args.seed, args.crop, args.batch_size, args.background, args.mask,
                                        args.image_scale, features=args.features)
    if args.rgb_ablation:
        meshes, _ = linemod_meshes(data, objects)
        results["rgb"] = evaluate_rgb(meshes, objects, args.presets, args.samples, max(args.iterations), args.seed,
                                      args.crop, args.batch_size, args.background, args.device, args.image_scale)
    card = torch.cuda.get_device_name() if torch.device(args.device).type == "cuda" else "cpu"
    meta = {"model": args.model, "card": card, "date": date.today().isoformat(), "samples": args.samples,
            "seed": args.seed, "crop": args.crop, "batch_size": args.batch_size, "features": args.features,
            "step_gain": model.step_gains(),
            "refine_options": {k: list(v) if isinstance(v, tuple) else v for k, v in model.refine_options.items()},
            "command": "repose-warp eval " + " ".join(argv if argv is not None else sys.argv[1:])}
    if model.depth_head is not None and model.depth_head_enabled:
        meta["depth_head"] = {"gain": round(float(model.depth_head.gain), 4),
                              "min_agreement": round(float(model.depth_head.min_agreement), 4),
                              "window": model.depth_head_window, "views": model.depth_head_views}
    paths = write_report(results, args.out, meta)
    for preset, per_object in results["learned"].items():
        ks = sorted(next(iter(per_object.values())).keys())
        logger.info("%s: ADD(-S)@0.1d %s", preset, "  ".join(
            f"{k} it: {100 * _mean([r[k] for r in per_object.values()], 'acc'):.1f}%" for k in ks))
    logger.info("wrote %s", ", ".join(paths))
    return 0


if __name__ == "__main__":
    sys.exit(main())
