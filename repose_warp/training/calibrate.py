"""Fitting a model's step gains (:mod:`repose_warp.models.step_gain`) on synthetic samples, and
``repose-warp calibrate`` for an existing checkpoint.

Per object: ``samples`` synthetic samples of an error preset on a seed of their own (neither training's nor the
held-out evaluation's), refined by the model with its gains at 1 (the LM's poses) for each iteration count, then
six gains per count fitted by :func:`~repose_warp.models.step_gain.fit_step_gain` and written into the model's
``step_gain``.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

import torch

logger = logging.getLogger("repose_warp.train")

__all__ = ["CALIBRATION_SEED", "calibrate", "main"]

CALIBRATION_SEED = 3000  # training streams use 0 (+ rank strides) and 1000 (held-out); evaluation 5000
FIT_POINTS = 500  # model points scoring a candidate gain


def fit_points(points: torch.Tensor, count: int = FIT_POINTS) -> torch.Tensor:
    """Every k-th row of ``points`` (N,3), about ``count`` of them: the model points that score a candidate gain
    (ADD-S compares all pairs of points, so all of a large mesh's would be slow)."""
    return points[:: max(1, points.shape[0] // count)]


@torch.no_grad()
def calibrate(model, objects=None, preset: str = "lm", samples: int = 256, seed: int = CALIBRATION_SEED,
              crop: int = 256, background: str = "", image_scale: float = 1.0, batch_size: int = 16,
              progress: bool = True) -> dict:
    """Fit and set the step gains of ``objects`` (default: all the model's) of a
    :class:`~repose_warp.models.RePOSE`, for every iteration count 1 .. ``model.iterations`` (the same samples
    refined with each); returns ``{name: [[6 gains] per count]}``. ``crop`` and ``image_scale`` must be
    those the model was trained with; ``background`` as in training. The model's mode is restored."""
    from ..data.linemod import LINEMOD_SYMMETRIC
    from ..data.synthetic import SyntheticGenerator
    from ..images import read_image
    from ..models.step_gain import fit_step_gain
    from .report import Progress

    objects = list(objects or model.object_names)
    if samples < 1:
        raise ValueError(f"samples: expected >= 1, got {samples}")
    device = next(model.parameters()).device
    backgrounds = [read_image(background)] if background else []
    was_training, head_enabled = model.training, model.depth_head_enabled
    model.eval()
    model.depth_head_enabled = False  # the gains are fitted on the LM's poses; a depth head would be wasted work
    bar = Progress(len(objects) * -(-samples // batch_size)) if progress else None
    fitted = {}
    try:
        counts = list(range(1, model.step_gain.shape[1] + 1))
        for name in objects:
            model.set_step_gain(name, [1.0] * 6)  # the LM's own poses are the measurements
            gen = SyntheticGenerator({name: model.meshes[name]}, preset, backgrounds, LINEMOD_SYMMETRIC, crop, seed,
                                     device, image_scale)
            init, truth, diameters = [], [], []
            refined = {k: [] for k in counts}
            done, index = 0, 0
            while done < samples:
                n = min(batch_size, samples - done)
                batch = gen.batch(index, n)
                for k in counts:
                    refined[k].append(model(batch.images, batch.names, batch.poses_init, batch.K,
                                            iterations=k).lm_poses.double())
                init.append(batch.poses_init.double())
                truth.append(batch.poses_gt.double())
                diameters.append(batch.diameters.double())
                index, done = index + 1, done + n
                if bar:
                    bar.update(calibrate=name)
            points = fit_points(model.meshes[name].vertices_on(device))
            fitted[name] = []
            for k in counts:
                gain = fit_step_gain(torch.cat(init), torch.cat(refined[k]), torch.cat(truth), points,
                                     name in LINEMOD_SYMMETRIC, float(torch.cat(diameters)[0]))
                model.set_step_gain(name, gain, k)
                fitted[name].append([round(float(v), 4) for v in gain])
            logger.info("step gains of %s at %d iterations (rotation x y z, translation x y z): %s", name,
                        counts[-1], fitted[name][-1])
    finally:
        if bar:
            bar.close()
        model.train(was_training)
        model.depth_head_enabled = head_enabled
    return fitted


def main(argv=None) -> int:
    from ..cli import HelpFormatter, check_device_arg
    from ..data.linemod import default_models_dir
    from .checkpoint import load_checkpoint, save_checkpoint

    ap = argparse.ArgumentParser(
        prog="repose-warp calibrate", formatter_class=HelpFormatter,
        description="Fit the step gains of a training checkpoint (how far the LM's step is followed, per object and "
                    "axis) on synthetic samples of an error preset, and write the checkpoint with them to a new "
                    "file (the input is left as it is).")
    ap.add_argument("checkpoint", help="repose-warp train checkpoint (last.pt)")
    ap.add_argument("--out", required=True, help="new checkpoint file to write (must not exist)")
    ap.add_argument("--objects", nargs="+", help="objects to fit (default: all the model's)")
    ap.add_argument("--preset", default="lm", choices=["lm", "lmo"], help="error preset of the initial poses")
    ap.add_argument("--samples", type=int, default=256, help="calibration samples per object")
    ap.add_argument("--seed", type=int, default=CALIBRATION_SEED, help="calibration stream seed")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="change a field of the model's loop options (repose_warp.LMOptions) before fitting, e.g. "
                         "region=auto; the new checkpoint keeps it (gains hold for the loop they were fitted on)")
    ap.add_argument("--background", default="", help="a real frame for background crops (as in training)")
    ap.add_argument("--data", default="", help="LineMOD models folder (default: the data folder)")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    check_device_arg(ap, args.device)
    if os.path.exists(args.out):
        ap.error(f"--out {args.out} exists; calibrate writes a new file")
    if os.path.abspath(args.out) == os.path.abspath(args.checkpoint):
        ap.error("--out must differ from the checkpoint")
    from ..pretrained import from_checkpoint

    state = load_checkpoint(args.checkpoint, map_location="cpu")
    model = from_checkpoint(args.checkpoint, args.device, args.data or default_models_dir())
    config = state.get("config", {})
    try:
        model.set_refine_options_from(args.set)
    except (TypeError, ValueError) as exc:
        ap.error(str(exc))
    unknown = [o for o in (args.objects or []) if o not in model.meshes]
    if unknown:
        ap.error(f"--objects: the model does not know {unknown} (it refines {model.object_names})")
    background = args.background or config.get("background", "")
    if background and not os.path.isfile(background):
        logger.warning("the training background %s is not here: procedural backgrounds only (pass --background)",
                       background)
        background = ""
    gains = calibrate(model, args.objects, args.preset, args.samples, args.seed, model.input_crop, background,
                      model.input_image_scale, args.batch_size)
    state["model"] = {k: v.cpu() for k, v in model.state_dict().items()}
    state["architecture"] = model.architecture()
    state["step_gain"] = {"preset": args.preset, "samples": args.samples, "seed": args.seed, "gains": gains}
    save_checkpoint(state, args.out)
    logger.info("wrote %s", args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
